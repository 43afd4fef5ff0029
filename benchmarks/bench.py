"""``vgbp bench [--quick] [--json FILE] [--plot FILE]``: how fast the engine is on this machine.

What is measured, and why:

* **Every shipped experiment** (each ``sweeps/*.toml`` that is a single experiment: it has an
  ``algorithm`` key and validates as one) at 20 seeds: compile seconds (trace, lower and XLA compile
  of the one batched program), run seconds and seed-steps per second (seeds x trials x steps over
  the run seconds), exactly as ``vgbp run`` measures them (``runner.run``). The store of
  compiled programs is on, as for ``vgbp run`` (``--no-cache`` turns it off; JAX's own
  persistent cache stays off, see docs/caches.md); the ``cached`` column says whether a compile
  was a hit of the store, so a warm compile time is never mistaken for a cold one.
* **The NumPy reference** (``vgbp_jax.reference``, one seed of VGBP-LSTD, one Python step at a
  time): what a straightforward single-seed implementation achieves. It runs in a subprocess with
  one BLAS thread (``OPENBLAS_NUM_THREADS=1`` and friends, read when NumPy loads): with default BLAS
  threads its tiny matrix products run ~3x slower. The speed-up is the batched VGBP-LSTD run's
  seed-steps/s over the reference's.
* **Scaling**: VGBP-LSTD seed-steps/s against the batch size (number of runs in one program), to
  show where batching stops paying; written as a log-log plot too. On one device, so that the curve
  is about batching alone; ``--quick`` on the devices ``vgbp run`` would use (its ``dev`` column),
  so that its 20-run point is the experiment table's run and not another compilation.
* **Warm cache**: the compile time a second ``vgbp run`` gets from the persistent cache. Measured
  honestly, in two fresh Python processes (``python -m vgbp_jax.cli run ...``) sharing an empty
  temporary ``VGBP_CACHE_DIR``: the first compiles cold, the second reads the cache. Both compile
  times come from the ``compile_seconds`` of the ``summary.json`` each writes. ``--quick`` saves
  the first process (10 s of its minute): the experiment table's VGBP-LSTD run, which compiled
  into the user's cache (its ``cached`` column says whether that was cold), is the first
  invocation, and one fresh process of the same shape is the second (without the cache, the two
  processes as above).

``--quick`` runs fewer trials and batch sizes (under a minute on a 2-core laptop); the full bench
takes a few minutes. Bad input (an output path in a missing directory, an unknown experiment) exits
with status 2 and one line on stderr before anything is measured.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from vgbp_jax import cli

SCALED = "pendulum-vgbp-lstd"  # the experiment of the scaling table, the reference, and the cache
SWEEP_TABLES = ("sweep", "sweeps", "axes", "grid")  # top-level tables that make a file a sweep
ONE_BLAS_THREAD = {
    k: "1"
    for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS")
}


@dataclasses.dataclass(frozen=True)
class Plan:
    """What to measure. ``trials=None``: each experiment's own (the TOML's) number of trials."""

    seeds: int = 20
    trials: int | None = None
    scaling_runs: tuple[int, ...] = (1, 2, 5, 20, 100, 500)
    scaling_trials: int = 10
    reference_trials: int = 20
    cache_seeds: int = 20
    cache_trials: int = 2
    devices: int = 0  # as ``vgbp run --devices``: 0 = every (host) device
    scaling_devices: int | None = 1  # None: as ``devices``, so the experiment table's run is reused
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)  # --set for every run


FULL = Plan()
QUICK = Plan(
    trials=5, scaling_runs=(1, 20, 100), scaling_trials=5, reference_trials=3, scaling_devices=None
)


# --- command line -------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``vgbp bench``."""
    parser.add_argument("--quick", action="store_true", help="fewer trials and batch sizes")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the figures as JSON")
    parser.add_argument(
        "--plot",
        type=Path,
        metavar="FILE",
        help="scaling plot (default: next to --json, NAME-scaling.png; none without --json)",
    )
    parser.add_argument(
        "--experiments",
        nargs="+",
        metavar="NAME",
        help="experiments to time (default: every single experiment in sweeps/)",
    )
    cli.add_devices_argument(parser)
    parser.add_argument("--no-cache", action="store_true", help="no persistent compilation cache")
    parser.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")


def main(args: argparse.Namespace, plan: Plan | None = None) -> int:
    """Run the bench for parsed ``args``; ``plan`` replaces the full/quick plan (tests)."""
    from vgbp_jax import config

    try:
        return _bench(args, plan)
    except (cli.UsageError, config.ConfigError) as exc:
        print(f"{cli.PROG}: error: {exc}", file=sys.stderr)
        return 2
    except BenchError as exc:
        print(f"{cli.PROG}: error: bench: {exc}", file=sys.stderr)
        return 1


class BenchError(RuntimeError):
    """A measurement failed (a subprocess exited non-zero)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, as the vgbp command line reports bad input
        raise cli.UsageError(message)


def standalone(argv: list[str] | None = None) -> int:
    """``python benchmarks/bench.py ...``, which ``vgbp bench ...`` runs."""
    parser = _Parser(prog=f"{cli.PROG} bench", description=__doc__.splitlines()[0])
    add_arguments(parser)
    try:
        args = parser.parse_args(argv)
    except cli.UsageError as exc:
        print(f"{cli.PROG}: error: {exc}", file=sys.stderr)
        return 2
    cli.host_devices(args.devices)
    args.devices = args.devices or 0
    return main(args)


# --- the bench ----------------------------------------------------------------------------------


def _bench(args: argparse.Namespace, plan: Plan | None) -> int:
    plan = plan or (QUICK if args.quick else FULL)
    plan = dataclasses.replace(plan, devices=args.devices)
    plot = _outputs(args)
    names = _experiment_names(args.experiments)
    _check_configs(names, plan)  # every configuration, before anything is measured
    cache = None
    if not (args.no_cache or os.environ.get("VGBP_NO_CACHE")):
        cli.enable_compilation_cache()
        cache = str(cli.cache_dir())
    say = _progress(not args.no_progress)

    load_start = _load_average()
    say(f"NumPy reference, 1 seed x {plan.reference_trials} trials")
    reference = measure_reference(plan.reference_trials)
    quick_cache = bool(args.quick and cache)  # see measure_cache
    experiments = [
        measure_experiment(name, plan, say, evaluate=quick_cache and name == SCALED)
        for name in names
    ]
    scaling = measure_scaling(plan, experiments, say)
    ref_speed = reference["seed_steps_per_second"]
    for row in scaling:
        row["speedup_vs_reference"] = row["seed_steps_per_second"] / ref_speed
    first = next((e for e in experiments if e["name"] == SCALED), None) if quick_cache else None
    cache_check = measure_cache(plan, say, first)

    report = {
        "quick": bool(args.quick),
        "machine": machine_info(cache, load_start),
        "plan": dataclasses.asdict(plan),
        "experiments": experiments,
        "reference": reference,
        "speedup_vs_reference": _speedup(experiments, scaling, ref_speed),
        "scaling": scaling,
        "cache": cache_check,
    }
    print(format_report(report))
    _write_outputs(report, args.json, plot)
    return 0


def _outputs(args: argparse.Namespace) -> Path | None:
    """Check --json and --plot can be written; return the plot path (None: no plot)."""
    _check_writable("--json", args.json)
    plot = args.plot
    if plot is None and args.json is not None:
        plot = args.json.with_name(f"{args.json.stem}-scaling.png")
    _check_writable("--plot", plot)
    return plot


def _check_writable(option: str, path: Path | None) -> None:
    from vgbp_jax import files

    # up front: matplotlib would refuse a --plot suffix only after the whole benchmark
    if path is None:
        return
    if path.is_dir():
        raise cli.UsageError(f"{option} {path} is a directory")
    problem = files.file_problem(option, path, files.FIGURE_SUFFIXES if option == "--plot" else ())
    if problem:
        raise cli.UsageError(problem)


def _progress(enabled: bool) -> Callable[[str], None]:
    def say(message: str) -> None:
        if enabled:
            print(f"bench: {message} ...", file=sys.stderr, flush=True)

    return say


# --- which experiments --------------------------------------------------------------------------


def shipped_experiments() -> list[str]:
    """Every single experiment of sweeps/ (sorted by name); sweeps and broken files are skipped."""
    from vgbp_jax import config

    stems = sorted({p.stem for d in config.sweeps_dirs() if d.is_dir() for p in d.glob("*.toml")})
    return [s for s in stems if is_single_experiment(config.resolve(s))]


def is_single_experiment(path: Path) -> bool:
    """A TOML with an ``algorithm`` key and no sweep table that validates as one experiment."""
    from vgbp_jax import config

    try:
        table = tomllib.loads(path.read_text())
        if "algorithm" not in table or any(k in table for k in SWEEP_TABLES):
            return False
        config.load(str(path))
    except (OSError, tomllib.TOMLDecodeError, config.ConfigError):
        return False
    return True


def _experiment_names(requested: list[str] | None) -> list[str]:
    if not requested:
        names = shipped_experiments()
        if not names:
            raise cli.UsageError("no single experiments found in sweeps/")
        return names
    from vgbp_jax import config

    for name in requested:
        if not is_single_experiment(config.resolve(name)):
            config.load(name)  # a ConfigError names the problem, if there is one
            raise cli.UsageError(f"{name} is not a single experiment (a sweep?)")
    return list(requested)


def _overrides(
    plan: Plan, seeds: int, trials: int | None, devices: int | None = None
) -> dict[str, Any]:
    out = {
        **plan.overrides,
        "seeds": seeds,
        "devices": plan.devices if devices is None else devices,
    }
    return out if trials is None else {**out, "trials": trials}


def _check_configs(names: list[str], plan: Plan) -> None:
    """Load every configuration the bench runs; a ConfigError (status 2) names the problem."""
    from vgbp_jax import config, runner

    cfgs = [config.load(name, _overrides(plan, plan.seeds, plan.trials)) for name in names]
    cfgs += [
        config.load(SCALED, _overrides(plan, runs, plan.scaling_trials, plan.scaling_devices))
        for runs in plan.scaling_runs
    ]
    cfgs.append(config.load(SCALED, _overrides(plan, plan.cache_seeds, plan.cache_trials)))
    for cfg in cfgs:
        runner.resolve_devices(cfg)  # more devices than there are


# --- measurements -------------------------------------------------------------------------------


@contextlib.contextmanager
def _cache_hits() -> Iterator[list[int]]:
    """Count the loads from the store of compiled programs (``executables``)."""
    import jax

    from vgbp_jax import executables

    hits = [0]

    def listener(event: str, **kwargs: Any) -> None:
        if event == executables.HIT_EVENT:
            hits[0] += 1

    jax.monitoring.register_event_listener(listener)
    try:
        yield hits
    finally:
        jax.monitoring.unregister_event_listener(listener)


def time_run(
    name: str,
    plan: Plan,
    seeds: int,
    trials: int | None,
    devices: int | None = None,
    evaluate: bool = False,
) -> dict[str, Any]:
    """One ``runner.run`` of ``name``: its timings as a JSON-ready dict. ``evaluate``: then
    evaluate the final policies, untimed, as ``vgbp run`` does (so that the store holds that
    program too)."""
    from vgbp_jax import config, runner

    cfg = config.load(name, _overrides(plan, seeds, trials, devices))
    with _cache_hits() as hits:
        res = runner.run(cfg)
    if evaluate:
        runner.evaluate(res.program, res.final_state, res.hp)
    return {
        "name": name,
        "seeds": cfg["seeds"],
        "trials": cfg["trials"],
        "devices": runner.resolve_devices(cfg),
        "compile_seconds": res.compile_seconds,
        "compile_cache_hit": hits[0] > 0,
        "run_seconds": res.run_seconds,
        "seed_steps_per_second": res.seed_steps_per_second,
    }


def measure_experiment(
    name: str, plan: Plan, say: Callable[[str], None], evaluate: bool = False
) -> dict[str, Any]:
    trials = "TOML" if plan.trials is None else plan.trials
    say(f"{name}, {plan.seeds} seeds x {trials} trials")
    return time_run(name, plan, plan.seeds, plan.trials, evaluate=evaluate)


def measure_scaling(
    plan: Plan, experiments: list[dict[str, Any]], say: Callable[[str], None]
) -> list[dict[str, Any]]:
    """VGBP-LSTD at every batch size; an experiment-table run of the same shape is reused."""
    from vgbp_jax import config, runner

    done = {(e["seeds"], e["trials"], e["devices"]): e for e in experiments if e["name"] == SCALED}
    devices = plan.scaling_devices  # None: plan.devices (see _overrides)
    rows = []
    for runs in plan.scaling_runs:
        cfg = config.load(SCALED, _overrides(plan, runs, plan.scaling_trials, devices))
        row = done.get((runs, plan.scaling_trials, runner.resolve_devices(cfg)))
        if row is None:
            say(f"scaling: {runs} runs x {plan.scaling_trials} trials")
            row = time_run(SCALED, plan, runs, plan.scaling_trials, devices)
        row = dict(row)
        rows.append({"runs": row.pop("seeds"), **{k: v for k, v in row.items() if k != "name"}})
    return rows


def measure_reference(trials: int) -> dict[str, Any]:
    """The NumPy reference's seed-steps/s, in a subprocess with one BLAS thread."""
    code = (
        "from vgbp_jax.reference import seed_steps_per_second as f; "
        f"print(f(trials={trials}, seed=0))"
    )
    out = _subprocess([sys.executable, "-c", code], {**os.environ, **ONE_BLAS_THREAD})
    return {
        "seed_steps_per_second": float(out.split()[-1]),
        "trials": trials,
        "blas_threads": 1,
        "how": "subprocess with " + ", ".join(f"{k}=1" for k in ONE_BLAS_THREAD),
    }


def measure_cache(
    plan: Plan, say: Callable[[str], None], first: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Cold and warm compile seconds of two fresh ``vgbp run`` processes sharing a new cache; or,
    given ``first`` (the experiment table's run of the same experiment, which compiled into the
    user's cache), of that run and one fresh process of its shape using that cache."""
    seeds, trials = _cache_shape(plan, first)
    processes = "1 fresh process" if first else "2 fresh processes"
    say(f"warm-cache check: {processes}, {seeds} seeds x {trials}")
    if first is not None:
        with tempfile.TemporaryDirectory(prefix="vgbp-bench-") as tmp:
            warm = _cli_run(plan, Path(tmp) / "warm", dict(os.environ), first)
        return {
            "experiment": SCALED,
            "seeds": seeds,
            "trials": trials,
            "cold_compile_seconds": first["compile_seconds"],
            "cold_compile_cache_hit": first["compile_cache_hit"],
            "warm_compile_seconds": warm["compile_seconds"],
            "cold_process_seconds": None,
            "warm_process_seconds": warm["process_seconds"],
            "cache_files": None,
            "first_invocation": "the experiment table's run, in this process",
        }
    with tempfile.TemporaryDirectory(prefix="vgbp-bench-") as tmp:
        env = {k: v for k, v in os.environ.items() if k != "VGBP_NO_CACHE"}
        env["VGBP_CACHE_DIR"] = str(Path(tmp) / "cache")
        cold = _cli_run(plan, Path(tmp) / "cold", env)
        entries = sum(1 for p in (Path(tmp) / "cache").rglob("*") if p.is_file())
        warm = _cli_run(plan, Path(tmp) / "warm", env)
    return {
        "experiment": SCALED,
        "seeds": seeds,
        "trials": trials,
        "cold_compile_seconds": cold["compile_seconds"],
        "cold_compile_cache_hit": False,
        "warm_compile_seconds": warm["compile_seconds"],
        "cold_process_seconds": cold["process_seconds"],
        "warm_process_seconds": warm["process_seconds"],
        "cache_files": entries,
        "first_invocation": "a fresh process with an empty cache",
    }


def _cache_shape(plan: Plan, row: dict[str, Any] | None) -> tuple[int, int]:
    """Seeds and trials of the cache check: an experiment-table ``row``'s, else the plan's."""
    return (row["seeds"], row["trials"]) if row else (plan.cache_seeds, plan.cache_trials)


def _cli_run(
    plan: Plan, out: Path, env: dict[str, str], shape: dict[str, Any] | None = None
) -> dict[str, float]:
    """A fresh ``vgbp run`` process of ``plan``'s cache check (or of ``shape``'s seeds, trials
    and devices, an experiment-table row)."""
    seeds, trials = _cache_shape(plan, shape)
    argv = [sys.executable, "-m", "vgbp_jax.cli", "run", SCALED, "--no-progress", "--out", str(out)]
    argv += ["--seeds", str(seeds), "--trials", str(trials)]
    argv += ["--devices", str(shape["devices"] if shape else plan.devices)]
    for key, value in plan.overrides.items():
        argv += ["--set", f"{key}={json.dumps(value)}"]
    t0 = time.perf_counter()
    _subprocess(argv, env)
    seconds = time.perf_counter() - t0
    summary = json.loads((out / "summary.json").read_text())
    return {"compile_seconds": float(summary["compile_seconds"]), "process_seconds": seconds}


def _subprocess(argv: list[str], env: dict[str, str]) -> str:
    proc = subprocess.run(argv, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise BenchError(f"{' '.join(argv[:4])} ... exited {proc.returncode}: {last}")
    return proc.stdout


def _speedup(
    experiments: list[dict[str, Any]], scaling: list[dict[str, Any]], reference: float
) -> float | None:
    """Batched VGBP-LSTD seed-steps/s over the reference's: the experiment table's 20-seed run,
    else (``--experiments`` without it) the largest batch of the scaling table."""
    batched = [e for e in experiments if e["name"] == SCALED] or scaling[-1:]
    return batched[0]["seed_steps_per_second"] / reference if batched else None


def _load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def machine_info(cache: str | None, load_start: list[float] | None) -> dict[str, Any]:
    import jax
    import jaxlib

    from vgbp_jax import native

    devices = jax.devices()
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "backend": jax.default_backend(),
        "device_count": len(devices),
        "devices": [str(d) for d in devices],
        "compilation_cache": cache,
        # the compiled k-NN kernel (vgbp_jax.native), or lax.top_k where it could not be built
        "knn_selection": "native" if native.available() else "lax.top_k",
        "load_average_start": load_start,
        "load_average_end": _load_average(),
    }


# --- output -------------------------------------------------------------------------------------


def format_report(report: dict[str, Any]) -> str:
    """The readable tables printed by ``vgbp bench``."""
    m, ref = report["machine"], report["reference"]
    lines = [
        f"machine: {m['platform']}, {m['cpu_count']} CPUs, jax {m['jax']}, "
        f"{m['device_count']} {m['backend']} device(s); load average {m['load_average_start']}"
        f" -> {m['load_average_end']}",
        f"compilation cache: {m['compilation_cache'] or 'off'}; "
        f"k-NN selection: {m.get('knn_selection', '?')}",
        "",
        f"{'experiment':<22} {'seeds':>5} {'trials':>6} {'dev':>3} {'compile s':>9} {'cached':>6} "
        f"{'run s':>7} {'seed-steps/s':>13}",
    ]
    for e in report["experiments"]:
        lines.append(
            f"{e['name']:<22} {e['seeds']:>5} {e['trials']:>6} {e['devices']:>3} "
            f"{e['compile_seconds']:>9.2f} {'yes' if e['compile_cache_hit'] else 'no':>6} "
            f"{e['run_seconds']:>7.2f} {e['seed_steps_per_second']:>13,.0f}"
        )
    speedup = report["speedup_vs_reference"]
    lines += [
        "",
        f"NumPy reference (VGBP-LSTD, 1 seed x {ref['trials']} trials, {ref['blas_threads']} BLAS "
        f"thread): {ref['seed_steps_per_second']:,.0f} seed-steps/s"
        + (f"; batched VGBP-LSTD is {speedup:,.1f}x faster" if speedup else ""),
        "",
        f"scaling ({SCALED}):",
        f"{'runs':>6} {'trials':>6} {'dev':>3} {'compile s':>9} {'cached':>6} {'run s':>7} "
        f"{'seed-steps/s':>13} {'vs ref':>8}",
    ]
    for r in report["scaling"]:
        lines.append(
            f"{r['runs']:>6} {r['trials']:>6} {r['devices']:>3} {r['compile_seconds']:>9.2f} "
            f"{'yes' if r['compile_cache_hit'] else 'no':>6} "
            f"{r['run_seconds']:>7.2f} {r['seed_steps_per_second']:>13,.0f} "
            f"{r['speedup_vs_reference']:>7,.1f}x"
        )
    c = report["cache"]
    head = f"persistent cache ({c['experiment']}, {c['seeds']} seeds x {c['trials']} trials"
    if c["cold_process_seconds"] is None:  # --quick: the experiment table's run came first
        cold = "cached already" if c["cold_compile_cache_hit"] else "cold"
        line = (
            f"{head}; first this process's run, then a fresh process): compile "
            f"{c['cold_compile_seconds']:.2f} s {cold}, {c['warm_compile_seconds']:.2f} s warm; "
            f"warm process {c['warm_process_seconds']:.1f} s"
        )
    else:
        line = (
            f"{head}, fresh processes): compile {c['cold_compile_seconds']:.2f} s cold, "
            f"{c['warm_compile_seconds']:.2f} s warm; process {c['cold_process_seconds']:.1f} s "
            f"cold, {c['warm_process_seconds']:.1f} s warm"
        )
    lines += ["", line]
    return "\n".join(lines)


def plot_scaling(report: dict[str, Any], path: Path) -> None:
    """Seed-steps/s against the number of runs, log-log, with the NumPy reference as a line."""
    from matplotlib.figure import Figure

    rows = report["scaling"]
    fig = Figure(figsize=(5.5, 4), layout="constrained")
    ax = fig.add_subplot()
    runs, speed = [r["runs"] for r in rows], [r["seed_steps_per_second"] for r in rows]
    ax.loglog(runs, speed, "o-", label=f"{SCALED} (batched)")
    ref = report["reference"]["seed_steps_per_second"]
    ax.axhline(ref, color="grey", linestyle="--", label="NumPy reference, 1 seed")
    ax.set_xlabel("runs in one program (batch size)")
    ax.set_ylabel("seed-steps per second")
    m, devices = report["machine"], sorted({r["devices"] for r in rows})
    ax.set_title(f"{m['cpu_count']} CPUs, {'/'.join(map(str, devices))} device(s), jax {m['jax']}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.savefig(path)


def _write_outputs(report: dict[str, Any], json_path: Path | None, plot: Path | None) -> None:
    from vgbp_jax import files

    if plot is not None:
        files.atomic_write(plot, lambda p: plot_scaling(report, p))
        report.setdefault("files", {})["plot"] = str(plot)
    if json_path is not None:
        text = json.dumps(report, indent=2) + "\n"
        files.atomic_write(json_path, lambda p: p.write_text(text))
    written = [str(p) for p in (json_path, plot) if p is not None]
    if written:
        print(f"wrote {', '.join(written)}")


if __name__ == "__main__":
    sys.exit(standalone())
