"""The ``vgbp`` command line.

    vgbp run EXPERIMENT [--seeds N] [--seed S] [--trials T] [--out DIR] [--set KEY=VALUE ...]
                        [--devices D] [--x64] [--no-progress] [--no-cache] [--force]
    vgbp sweep SWEEP [--out DIR] [--devices D] [--memory-gb G] [--x64] [--no-progress] [--force]
                     [--processes N | --distributed [--coordinator HOST:PORT --num-processes N
                                                     --process-id I]]
    vgbp plot DIR [DIR ...] [--out FILE] [--seed S]
    vgbp bench [--quick] [--json FILE] [--plot FILE] [--experiments NAME ...] [--devices D]

Bad input exits with status 2 and one line on stderr, before anything is compiled or written.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import functools
import importlib.util
import io
import os
import signal
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING

# NumPy (and JAX) are imported inside the commands, not here: a Ctrl-C during an import at module
# level, before ``main`` catches it, ended in a traceback (measured: 0.1-0.8 s into start-up).
if TYPE_CHECKING:
    import numpy as np

PROG = "vgbp"


class UsageError(Exception):
    """Bad command-line input: reported in one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not argparse's usage block
        raise UsageError(message)


def _int_at_least(lowest: int):
    """An argparse type: an integer no smaller than ``lowest``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < lowest:
            raise argparse.ArgumentTypeError(f"must be at least {lowest}, got {value}")
        return value

    return parse


_positive_int = _int_at_least(1)


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


_nonnegative_int = _int_at_least(0)


def _out_path(text: str) -> Path:
    """An argparse type: a path that is not empty (Path("") would be the current folder)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a path, got an empty one")
    return Path(text)


def add_devices_argument(parser: argparse.ArgumentParser, what: str = "seeds") -> None:
    parser.add_argument(
        "--devices",
        type=_nonnegative_int,
        default=None,
        metavar="D",
        help=f"devices that share the {what}; on a CPU, at most one per core (default 0: all)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Batched VGBP reinforcement-learning experiments.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", help="run every seed of an experiment as one compiled program")
    run.add_argument("experiment", help="name of a file in sweeps/ (without .toml) or a TOML path")
    run.add_argument("--seeds", type=_positive_int, help="number of seeds (default: the TOML's)")
    run.add_argument("--seed", type=_nonnegative_int, help="first seed index (default 0)")
    run.add_argument("--trials", type=_positive_int, help="trials per seed (default: the TOML's)")
    run.add_argument("--out", type=_out_path, help="output directory (default runs/EXPERIMENT)")
    run.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a setting by its dotted key, e.g. --set critic.lambda=0.5 (repeatable)",
    )
    add_devices_argument(run)
    run.add_argument(
        "--memory-gb",
        type=_positive_float,
        help="memory budget of one chunk of runs: more seeds than it holds run in chunks "
        "(default 4)",
    )
    run.add_argument("--x64", action="store_true", help="compute in float64")
    run.add_argument(
        "--no-cache",
        action="store_true",
        help="do not use the persistent compilation cache (also: VGBP_NO_CACHE=1)",
    )
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument("--force", action="store_true", help="overwrite results already in --out")
    sweep = sub.add_parser("sweep", help="run a grid of experiments, as few programs as possible")
    sweep.add_argument("sweep", help="name of a sweep file in sweeps/ (without .toml) or a path")
    sweep.add_argument("--out", type=_out_path, help="output directory (default runs/SWEEP)")
    add_devices_argument(sweep, "runs")
    sweep.add_argument(
        "--memory-gb",
        type=_positive_float,
        help="memory budget of one chunk of runs (default: the sweep's memory_gb, else 4)",
    )
    sweep.add_argument("--x64", action="store_true", help="compute in float64")
    sweep.add_argument("--no-cache", action="store_true", help="no persistent compilation cache")
    sweep.add_argument("--no-progress", action="store_true", help="no progress bar")
    sweep.add_argument("--force", action="store_true", help="redo a finished or different sweep")
    from vgbp_jax import distributed

    distributed.add_arguments(sweep)
    sub.add_parser(  # parsed by benchmarks/bench.py itself: see cmd_bench
        "bench",
        add_help=False,
        help="time every experiment, the NumPy reference, batch scaling and the cache "
        "(a source checkout's benchmarks/bench.py)",
    )
    plot = sub.add_parser(
        "plot", help="compare runs (Fig. 2(h)); policy map and trajectory of each run"
    )
    plot.add_argument("dirs", nargs="+", type=Path, metavar="DIR", help="output folders of runs")
    plot.add_argument(
        "--out", type=_out_path, default=Path("comparison.png"), help="comparison figure to write"
    )
    plot.add_argument("--seed", type=_nonnegative_int, help="seed of the maps (default: first)")
    return parser


def cmd_plot(args) -> int:
    """The comparison figure to --out, and policy_map.png / trajectory.png into each run's DIR."""
    for d in args.dirs:
        if not (d / "summary.json").is_file() or not (d / "results.nc").is_file():
            raise UsageError(f"{d} holds no run results (summary.json and results.nc)")
    from vgbp_jax import files

    problem = files.file_problem("--out", args.out, files.FIGURE_SUFFIXES)
    if problem:
        raise UsageError(problem)
    for folder in args.dirs:  # the maps and trajectories go into each DIR
        if not os.access(folder, os.W_OK):
            raise UsageError(f"{folder} is not writable (vgbp plot writes its figures there)")

    from vgbp_jax import plots

    summaries, datasets = zip(*(_read_run(d) for d in args.dirs), strict=True)
    for d, ds in zip(args.dirs, datasets, strict=True):
        if args.seed is not None and args.seed not in ds.seed.values:
            raise UsageError(f"{d} has no seed {args.seed}")
    files.atomic_write(args.out, lambda p: plots.comparison(summaries, p))
    written = [str(args.out)]
    figures = {"trajectory.png": ("greedy_states", plots.trajectory)}
    figures["policy_map.png"] = ("policy", plots.policy_map)
    for d, ds in zip(args.dirs, datasets, strict=True):
        for name, (needs, draw) in figures.items():
            if needs in ds:
                files.atomic_write(d / name, functools.partial(_draw, draw, ds, args.seed))
                written.append(str(d / name))
        ds.close()
    print(f"wrote {', '.join(written)}")
    return 0


# The summary keys the comparison figure reads, and the type each must have.
PLOTTED_KEYS = {"returns_mean": list, "ci95_low": list, "ci95_high": list, "algorithm": str}
PLOTTED_KEYS.update(seeds=int, env=str, trial_seconds=float)


def _read_run(folder: Path):
    """A run folder's summary and loaded dataset; UsageError in one line if either is damaged
    (cut short, bytes changed: not what ``vgbp run`` wrote)."""
    from vgbp_jax import results

    try:
        summary = results.load_summary(folder)
        wrong = [k for k, kind in PLOTTED_KEYS.items() if not isinstance(summary.get(k), kind)]
        if wrong:
            raise ValueError(f"no valid {wrong[0]!r}")
    except (ValueError, AttributeError, UnicodeDecodeError) as exc:
        raise UsageError(f"{folder}/summary.json is damaged ({exc}); run it again") from None
    try:
        ds = results.open_results(folder)
    except results.DamagedResults as exc:
        raise UsageError(f"{exc}; run it again") from None
    if "returns" not in ds or "seed" not in ds.coords:
        raise UsageError(f"{folder}/results.nc holds no returns; run it again")
    return summary, ds


def cmd_sweep(args) -> int:
    from vgbp_jax import distributed, files
    from vgbp_jax import sweep as sweeps

    problem = distributed.argument_problem(args)
    if problem:
        raise UsageError(problem)
    if args.distributed:
        return _shared_sweep(args, distributed.start(args))
    spec, out = _checked_sweep(args)
    if args.processes is not None:
        return distributed.launch(args, out, _error_line)
    progress = _SweepProgress(spec, args.no_progress)
    groups = sweeps.layout(spec, progress.on_trial)
    with files.locked(out):
        resume = _found_chunks(args, spec, groups, out)
        _prepare_out(args, spec, out, resume)
        res = progress.run(spec, out, groups, resume)
        return _written_sweep(spec, res, out)


def _checked_sweep(args):
    """The sweep file read and every point checked, and its folder (read only): (sweep, out)."""
    from vgbp_jax import sweep as sweeps

    spec = sweeps.load(args.sweep, devices=args.devices or 0, memory_gb=args.memory_gb)
    out = args.out or Path("runs") / spec.name
    sweeps.check_out(out, spec, args.force)
    _setup_jax(args)
    _check_sweep(spec)
    return spec, out


def _found_chunks(args, spec, groups, out: Path):
    """With the folder held (``files.locked``): checked again, now that no other command writes
    there, and the chunks to reuse found (reads only). Returns the ``sweep.Resume``."""
    from vgbp_jax import sweep as sweeps

    sweeps.check_out(out, spec, args.force)
    return sweeps.Resume(set(), [], []) if args.force else sweeps.scan(spec, groups, out)


def _prepare_out(args, spec, out: Path, resume) -> None:
    """The held folder made ready: the damaged chunks removed (to be computed again), the
    marker of the sweep written (with --force, an earlier sweep's files removed first)."""
    from vgbp_jax import sweep as sweeps

    for path, why in resume.damaged:
        print(f"{PROG}: damaged chunk computed again: {why}", file=sys.stderr)
        path.unlink(missing_ok=True)
    resume.damaged.clear()
    sweeps.prepare_out(out, spec, args.force)


class _SweepProgress:
    """A sweep's progress bar over the trials of the chunks it computes (none if ``off``)."""

    def __init__(self, spec, off: bool, desc: str | None = None):
        self.bar, self.off, self.desc = None, off, desc or spec.name
        self.trials = spec.points[0].cfg["trials"]
        self.base = 0  # chunk-trials of the chunks finished so far
        self.on_trial = None if off else self._on_trial

    def plan(self, total: int) -> None:
        if not self.off and total:
            self.bar = _progress_bar(total, self.desc)

    def _on_trial(self, done, total) -> None:  # trials done of the chunk being computed
        if self.bar is not None:
            self.bar.update(max(0, self.base + int(done) - self.bar.n))

    def on_chunk(self, done: int, total: int, computed: bool) -> None:
        self.base += self.trials if computed else 0
        if self.bar is not None:
            self.bar.update(max(0, self.base - self.bar.n))
            self.bar.set_postfix_str(f"points {done}/{total}")

    def on_compiled(self) -> None:  # the compilation's time left out of the bar's rate
        if self.bar is not None:
            self.bar.unpause()

    def run(self, spec, out: Path, groups, resume, share=None):
        """``sweep.run`` with this bar."""
        from vgbp_jax import sweep as sweeps

        try:
            return sweeps.run(
                spec,
                out,
                on_chunk=self.on_chunk,
                plan=self.plan,
                on_compiled=self.on_compiled,
                groups=groups,
                resume=resume,
                share=share,
            )
        finally:
            if self.bar is not None:
                self.bar.close()
            self.bar = None


def _written_sweep(spec, res, out: Path, by: str = "") -> int:
    """The sweep's files written from its results, and its line; status 1 and no files if a
    number is not finite."""
    from vgbp_jax import sweep as sweeps

    bad = _nonfinite(res.returns, res.nonfinite)
    if bad is not None:
        p, s, t = bad
        what = _nonfinite_what(res.returns, res.nonfinite, bad, spec.points[p].cfg)
        print(
            f"{PROG}: error: {spec.name}: non-finite {what} at point {p}, seed {s}, trial "
            f"{t + 1}; no index written",
            file=sys.stderr,
        )
        return 1
    index = sweeps.write(spec, res, out)
    print(
        f"{spec.name}: {len(spec.points)} points x {spec.seeds} seeds in {index['programs']} "
        f"program(s); compile {res.compile_seconds:.1f} s, run {res.run_seconds:.1f} s, "
        f"{res.seed_steps_per_second:,.0f} seed-steps/s; {res.computed_chunks} chunk(s) "
        f"computed{by}, {res.reused_chunks} reused; wrote {out}"
    )
    return 0


def _shared_sweep(args, session) -> int:
    """This process's part of a sweep shared by processes (``vgbp_jax.distributed``): every
    process checks what it was started with and they agree on it, before anything is computed
    or written; process 0 holds and prepares the folder; each computes its share of the chunks;
    once all have, process 0 gathers them (computing any run still missing, as a resume does)
    and writes the sweep's files."""
    import dataclasses

    from vgbp_jax import config, distributed, files
    from vgbp_jax import sweep as sweeps

    main, n = session.process == 0, session.processes
    with contextlib.ExitStack() as held:  # process 0 holds the folder until the sweep is written
        problem, parts, resume = None, dict.fromkeys(distributed.DIFFERENT), None
        try:
            spec, out = _checked_sweep(args)
            desc = f"{spec.name} (process 0 of {n})"
            progress = _SweepProgress(spec, args.no_progress or not main, desc)
            groups = sweeps.layout(spec, progress.on_trial, shared=True)
            parts = distributed.started_with(spec, groups, out, args.force)
            if main:
                held.enter_context(files.locked(out))
                resume = _found_chunks(args, spec, groups, out)
        except (UsageError, config.ConfigError, files.FolderBusy) as exc:
            problem = str(exc)
        session.agree(problem, parts)  # nothing written before every process agreed
        unwritable = None
        if main:
            try:
                _prepare_out(args, spec, out, resume)
            except OSError as exc:
                unwritable = exc
        try:
            session.agree(f"{out}: {unwritable}" if unwritable else None, {})
        except config.ConfigError:
            if unwritable:  # said as a file that cannot be written is, status 1
                raise unwritable from None
            raise
        # Process 0 has prepared the folder: every process must see it.
        session.agree(None if main else distributed.folder_problem(out, spec.digest()), {})
        if resume is None:  # the folder is process 0's to change: only read here
            resume = sweeps.scan(spec, groups, out)
            resume.damaged.clear()
        own = progress.run(spec, out, groups, resume, session.share)
        session.finish()
        if not main:
            print(
                f"{spec.name}: process {session.process} of {n}: {own.computed_chunks} chunk(s) "
                f"computed, run {own.run_seconds:.1f} s"
            )
            return 0
        everything = sweeps.scan(spec, groups, out)
        for _, why in everything.damaged:
            print(f"{PROG}: damaged chunk computed again: {why}", file=sys.stderr)
        res = sweeps.run(spec, out, groups=groups, resume=everything)  # anything still missing
        res = dataclasses.replace(
            res,
            programs=own.programs + res.programs,
            compile_seconds=own.compile_seconds + res.compile_seconds,
            computed_chunks=len(everything.chunks) - len(resume.chunks) + res.computed_chunks,
            reused_chunks=len(resume.chunks),
        )
        return _written_sweep(spec, res, out, f" by {n} processes")


def _error_line(line: str) -> None:
    print(f"{PROG}: error: {line}", file=sys.stderr)


def _check_sweep(spec) -> None:
    """What a sweep's points cannot say alone, refused before its folder is prepared: their
    numbers in the float type just chosen, and the devices of each program, which computes the
    runs of all its points together (``runner.resolve_devices``, as ``sweep.layout`` calls it)."""
    from vgbp_jax import config, runner
    from vgbp_jax import sweep as sweeps

    for point in spec.points:
        try:
            config.check_representable(point.cfg)
        except config.ConfigError as exc:
            raise config.ConfigError(f"sweep point {point.index}: {exc}") from None
    for points in sweeps.programs(spec):
        runner.resolve_devices({**points[0].cfg, "seeds": len(points) * spec.seeds})


BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench.py"


def cmd_bench(arguments: list[str]) -> int:
    """``vgbp bench ARGS``: ``python benchmarks/bench.py ARGS``. Benchmarking is a tool of the
    source checkout, not part of the installed package, so the command runs the checkout's script
    (which parses its own options) and says so when there is none."""
    if not BENCH.is_file():
        return _usage_error(
            UsageError(f"bench: no {BENCH}; vgbp bench runs the benchmarks of a source checkout")
        )
    spec = importlib.util.spec_from_file_location("vgbp_benchmarks_bench", BENCH)
    bench = sys.modules[spec.name] = importlib.util.module_from_spec(spec)  # as an import does
    spec.loader.exec_module(bench)
    return bench.standalone(arguments)


def _progress_bar(total: int, desc: str, delay: float = 0.0):
    """A tqdm bar on stderr counting trials (rate, time left); a log gets a line every 5 s."""
    from tqdm import tqdm

    return tqdm(
        total=total,
        unit="trial",
        desc=desc,
        delay=delay,
        file=sys.stderr,
        dynamic_ncols=True,
        mininterval=0.1 if sys.stderr.isatty() else 5.0,
    )


def _setup_jax(args) -> None:
    """Float64 and the persistent compilation cache, as the flags ask."""
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    # Never JAX's own persistent cache, even where JAX_COMPILATION_CACHE_DIR names one: its
    # entries are not checked before XLA loads them (docs/caches.md).
    jax.config.update("jax_enable_compilation_cache", False)
    if not (args.no_cache or os.environ.get("VGBP_NO_CACHE")):
        enable_compilation_cache()


def _draw(draw, ds, seed, path) -> None:
    draw(ds, seed, path)


def _run_config(args) -> dict:
    from vgbp_jax import config

    overrides = dict(config.parse_override(o) for o in args.overrides)
    for key in ("seeds", "seed", "trials", "devices"):
        if getattr(args, key) is not None:
            overrides[key] = getattr(args, key)
    overrides.setdefault("devices", 0)  # the command line's default: every core (--set may say)
    return config.load(args.experiment, overrides)


def _check_out(out: Path, force: bool) -> None:
    from vgbp_jax import files  # not results: its xarray import waits for the run (cmd_run)

    problem = files.out_folder_problem(out) or files.wrong_kind_problem(out, "run")
    if problem:
        raise UsageError(problem)
    if out.is_dir() and (out / "summary.json").exists() and not force:
        raise UsageError(f"{out} already holds results; pass --force to overwrite them")


def cmd_run(args) -> int:
    from vgbp_jax import config

    cfg = _run_config(args)
    out = args.out or Path("runs") / cfg["experiment"]
    _check_out(out, args.force)
    baseline = cfg["algorithm"] in config.BASELINES
    if baseline and args.x64:
        raise UsageError(f"{cfg['algorithm']}: rejax's networks compute in float32; no --x64")

    _setup_jax(args)
    from vgbp_jax import files

    with files.locked(out):
        _check_out(out, args.force)  # again, now that no other command writes there
        return (_run_baseline if baseline else _run_into)(args, cfg, out)


def _run_baseline(args, cfg: dict, out: Path) -> int:
    """``vgbp run`` of one of rejax's methods (vgbp_jax.deeprl): every seed in one program, the
    same files as the engine's runs."""
    import numpy as np

    from vgbp_jax import deeprl

    bar = None

    def on_trial(done: int) -> None:  # from the program, as its runs progress
        nonlocal bar
        if bar is None:  # created at the first trial, so that its rate leaves compilation out
            bar = _progress_bar(cfg["trials"], cfg["experiment"], delay=0.5)
        bar.update(done - bar.n)

    try:
        res = deeprl.train([cfg], None if args.no_progress else on_trial)
    finally:
        if bar is not None:
            bar.close()
    returns, greedy, final = res["returns"][0], res["greedy"][0], res["final_greedy"][0]
    either = returns + greedy + final.sum(axis=1, keepdims=True)  # NaN or inf where any is
    bad = _nonfinite(either, np.full(returns.shape, -1))
    if bad is not None:
        print(
            f"{PROG}: error: {cfg['experiment']}: non-finite return at seed "
            f"{cfg['seed'] + bad[0]}, trial {bad[1] + 1}; no results written",
            file=sys.stderr,
        )
        return 1
    from vgbp_jax import files, plots, results

    summary = results.summarize(
        returns,
        cfg,
        trial_seconds=res["trial_seconds"],
        compile_seconds=res["compile_seconds"],
        run_seconds=res["run_seconds"],
        steps=res["steps"],
        passive_return=res["passive"],
        greedy_returns=greedy,
    )
    summary.update(results.final_greedy_summary(final))
    summary["versions"] = {**summary["versions"], **deeprl.versions()}
    seeds = np.arange(cfg["seed"], cfg["seed"] + cfg["seeds"])
    ds = results.dataset(
        returns, seeds, {"experiment": cfg["experiment"], "config": cfg}, greedy_returns=greedy
    )
    ds.coords["start"] = np.arange(final.shape[1], dtype=np.int32)
    ds["greedy_return"] = (("seed", "start"), final)
    ds["greedy_return"].attrs.update(long_name="return of the final greedy policy")
    out.mkdir(parents=True, exist_ok=True)
    files.remove_outputs(out, files.RUN_OUTPUTS)
    results.write_dataset(out / "results.nc", ds)
    files.atomic_write(out / "learning_curve.png", lambda p: plots.learning_curve(summary, p))
    results.write_summary(out / "summary.json", summary)  # last: its presence marks a whole run
    conv = summary["convergence_trial"]
    print(
        f"{cfg['experiment']}: {summary['seeds']} seeds x {cfg['trials']} trials; "
        f"final return {summary['final_return_mean']:.1f}, final greedy policy "
        f"{summary['final_greedy_return_mean']:.1f}; convergence trial {conv}; "
        f"compile {res['compile_seconds']:.1f} s, run {res['run_seconds']:.1f} s; wrote {out}"
    )
    return 0


def _run_into(args, cfg: dict, out: Path) -> int:
    """``vgbp run`` once its folder is checked and held: run, then write the results."""
    from vgbp_jax import runner

    trials = cfg["trials"]
    bar = None
    # The writers' imports (xarray with pandas, matplotlib: 0.6-1.2 s) are not needed before the
    # run ends: they happen in a thread while the devices compute, where the main thread only
    # waits.
    writers = threading.Thread(target=_import, args=WRITERS, daemon=True)

    def compiled():
        writers.start()
        if not args.no_progress:
            start_bar()

    def start_bar():
        # Created once compilation is done, so its rate and time left describe the run itself.
        # It appears only if the run lasts more than a moment (delay), and is advanced after
        # each segment of trials (runner.segment_trials: about 20 updates a run).
        nonlocal bar
        desc = cfg["experiment"]
        if runs.chunks > 1:  # the bar then counts the trials of every chunk
            desc += f" ({runs.chunks} chunks of {runs.layout.runs} runs)"
        bar = _progress_bar(trials * runs.chunks, desc, delay=0.5)

    def on_trial(done, total) -> None:
        bar.update(max(0, int(done) - bar.n))

    # More seeds than the memory budget holds run in chunks of runs, one after another (the
    # paper's 20 seeds are one chunk); every chunk but the last is evaluated at once and its
    # agents dropped, so the host holds at most one chunk's agents.
    runs = runner.plan(
        cfg,
        on_trial=None if args.no_progress else on_trial,
        memory_gb=args.memory_gb or runner.DEFAULT_MEMORY_GB,
    )
    parts, evaluations = [], []
    try:
        for res in runs.results(on_compiled=compiled):
            if len(parts) < runs.chunks - 1:
                evaluations.append(runs.evaluate(res))
                res.final_state = None
            parts.append(res)
    finally:
        if bar is not None:
            bar.close()
    last, res = parts[-1], runner.join_runs(parts)
    if writers.is_alive():
        writers.join()
    from vgbp_jax import files, plots, results

    bad = _nonfinite(res.returns, res.nonfinite)
    if bad is not None:
        seed_i, trial_i = bad
        what = _nonfinite_what(res.returns, res.nonfinite, bad, cfg)
        print(
            f"{PROG}: error: {cfg['experiment']}: non-finite {what} at seed {res.seeds[seed_i]}, "
            f"trial {trial_i + 1}; no results written",
            file=sys.stderr,
        )
        return 1

    steps = res.program.steps
    trial_seconds = steps * float(cfg["env.dt"])
    summary = results.summarize(
        res.returns,
        cfg,
        trial_seconds=trial_seconds,
        compile_seconds=res.compile_seconds,
        run_seconds=res.run_seconds,
        steps=steps,
        passive_return=runner.passive_returns([cfg])[0],
        terminated=res.terminated,
        greedy_returns=res.greedy_returns,
    )
    attrs = {"experiment": cfg["experiment"], "config": cfg}
    out.mkdir(parents=True, exist_ok=True)
    # An earlier run's files (--force) go first, its summary first of all: written last, it
    # marks a whole run, and must not stand beside this run's files should writing them fail.
    files.remove_outputs(out, files.RUN_OUTPUTS)
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        # The learning curve needs only the summary: drawn (in memory, 0.3 s) while the devices
        # evaluate the final policies and the main thread waits for them.
        curve = pool.submit(_png, functools.partial(plots.learning_curve, summary))
        evaluation = runner.join_evaluations([*evaluations, runs.evaluate(last)])
        # a new dict: the learning curve's thread may still read the summary
        final = evaluation.rewards.astype(float).sum(axis=-1)  # (seed, start), as results.nc's
        summary = {**summary, **results.final_greedy_summary(final)}
        ds = results.dataset(
            res.returns,
            res.seeds,
            attrs,
            evaluation,
            res.program.env,
            float(cfg["env.dt"]),
            res.greedy_returns,
        )
        results.write_dataset(out / "results.nc", ds)
        png = curve.result()
    files.atomic_write(out / "learning_curve.png", lambda p: p.write_bytes(png))
    results.write_summary(out / "summary.json", summary)  # last: its presence marks a whole run
    conv, strict = summary["convergence_trial"], summary["convergence_trial_strict"]
    minutes = (
        "" if conv is None else f" ({summary['convergence_interaction_seconds'] / 60:.2f} min)"
    )
    lo, hi = summary["final_return_ci95"] if summary["seeds"] > 1 else (None, None)
    ci = f" (95% CI {lo:.0f} .. {hi:.0f})" if lo is not None else ""
    terminal = (
        f"terminal fraction {summary['terminal_fraction']:.3f}; " if res.terminated.any() else ""
    )
    starts = summary["final_greedy_starts"]
    over = f" (mean over {starts} start states)" if starts > 1 else ""
    print(
        f"{cfg['experiment']}: {summary['seeds']} seeds x {trials} trials; "
        f"final return {summary['final_return_mean']:.1f}{ci}; {terminal}"
        f"greedy return of the final policies {summary['final_greedy_return_mean']:.1f}{over}; "
        f"convergence trial {conv}{minutes}, strict {strict}; "
        f"compile {res.compile_seconds:.1f} s, run {res.run_seconds:.1f} s, "
        f"{summary['seed_steps_per_second']:,.0f} seed-steps/s; "
        f"wrote {out}"
    )
    return 0


def _nonfinite(returns: np.ndarray, nonfinite: np.ndarray) -> tuple | None:
    """The first index (point, seed, trial or seed, trial), in row order, of a trial whose return
    or whose agent state after it is not finite (``nonfinite``: see ``RunResult``); None if all
    are finite. The run's numbers are then not results: nothing is written."""
    import numpy as np

    bad = ~np.isfinite(returns) | (nonfinite >= 0)
    return tuple(int(i) for i in np.argwhere(bad)[0]) if bad.any() else None


def _nonfinite_what(returns, nonfinite, at: tuple, cfg: dict) -> str:
    """What is not finite at index ``at``: the return, the agent state (naming its first
    non-finite part), or both."""
    import numpy as np

    from vgbp_jax import runner

    what = [] if np.isfinite(returns[at]) else ["return"]
    if nonfinite[at] >= 0:
        what.append(f"agent state ({runner.state_parts(cfg)[nonfinite[at]]})")
    return " and ".join(what)


def _png(draw) -> bytes:
    """The PNG file that ``draw(file)`` writes, as bytes."""
    buf = io.BytesIO()
    draw(buf)
    return buf.getvalue()


WRITERS = ("vgbp_jax.results", "vgbp_jax.plots")  # what writes a run's files


def _import(*modules: str) -> None:
    for name in modules:
        with contextlib.suppress(Exception):  # the main thread's import then says what failed
            importlib.import_module(name)


def cache_dir() -> Path:
    """Where compiled programs are kept between runs: $VGBP_CACHE_DIR, else the user cache."""
    if os.environ.get("VGBP_CACHE_DIR"):
        return Path(os.environ["VGBP_CACHE_DIR"])
    from vgbp_jax import files

    return files.user_cache() / "xla"


def enable_compilation_cache() -> None:
    """The store of compiled programs (``executables``), so that a second run of the same program
    skips tracing, lowering and compiling. JAX's own persistent cache stays off: the store holds
    every program worth keeping, and an executable that XLA:CPU loaded from JAX's cache cannot
    be serialised into the store (its kernels are missing when the copy runs)."""
    import jax

    from vgbp_jax import executables

    jax.config.update("jax_enable_compilation_cache", False)
    executables.enable(cache_dir() / "executables")


def host_devices(requested: int) -> None:
    """Make ``requested`` host devices (0: one per core) for XLA:CPU, before JAX's backend starts.

    XLA:CPU runs the many small ops of a step on one thread per device; with one host device per
    core the seeds of a run are split over the cores (measured 1.9x on 2 cores). Never more than
    one per core: more would only pad the runs to more shares on the same cores (``--devices 99``
    made 2 seeds 990 runs, 12.7 GB); asking for more is then refused, as ``--set devices=99``
    is (``runner.resolve_devices``). Leaves an explicit setting in XLA_FLAGS alone, and does
    nothing once a backend is running (the flag is read then).
    """
    cores = os.cpu_count() or 1
    count = min(requested, cores) if requested else cores
    flags = os.environ.get("XLA_FLAGS", "")
    if count > 1 and "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}".strip()


def _usage_error(exc: Exception) -> int:
    print(f"{PROG}: error: {exc}", file=sys.stderr)
    return 2


class Terminated(BaseException):
    """SIGTERM arrived: stop like Ctrl-C does. A ``BaseException``, like ``KeyboardInterrupt``:
    the fallbacks that catch ``Exception`` (a failed copy of an executable, an unreadable stored
    one) must not swallow it, or the run would go on to the end (measured: status 0 in CI)."""


LEAVING = {signal.SIGINT: ("interrupted", 130), signal.SIGTERM: ("terminated", 143)}
FALLBACK_SECONDS = 3.0  # how long a signal's exception may take to reach ``main``


def _on_signal(signum, frame) -> None:
    """Raise the signal's exception, and leave anyway should it not reach ``main`` in time.

    Python runs a handler wherever the main thread is, and where that is a garbage-collector
    callback or a ``__del__`` (JAX's run often), the exception is printed as "ignored" and lost:
    the command went on to the end (measured: a SIGTERM lost during compilation, status 0 after
    the whole run). The fallback timer then leaves with the same line and status."""
    SIGNALLED.append(signum)
    fallback = threading.Timer(FALLBACK_SECONDS, _abandon, (signum,))
    fallback.daemon = True
    fallback.start()
    raise KeyboardInterrupt if signum == signal.SIGINT else Terminated


SIGNALLED: list[int] = []  # the signals this process received


def _abandon(signum: int) -> None:
    """Leave at once for ``signum``, from anywhere: the locks this process holds released."""
    from vgbp_jax import files

    files.abandon()
    word, status = LEAVING[signum]
    _leave(f"{word}; no results written", status)


def _unraisable(hook):
    """``sys.unraisablehook`` that leaves at once for a signal's exception Python could not
    raise (in a garbage-collector callback, a ``__del__``), instead of printing it as ignored."""

    def unraisable(info) -> None:
        if isinstance(info.exc_value, KeyboardInterrupt | Terminated) and SIGNALLED:
            _abandon(SIGNALLED[-1])
        hook(info)

    return unraisable


def _excepthook(hook):
    """``sys.excepthook`` that prints nothing for a signal's exception: an extension module
    whose import it interrupted prints it so (jaxlib's), before raising an ImportError that
    ``main`` turns into the signal's one line."""

    def excepthook(kind, value, traceback) -> None:
        if not (isinstance(value, KeyboardInterrupt | Terminated) and SIGNALLED):
            hook(kind, value, traceback)

    return excepthook


def _leave(message: str, status: int) -> None:
    """Print one line and leave at once: a normal exit would wait for the XLA computation still
    running in its threads. Nothing is half-written: results are written after the run, each file
    to a temporary name first and renamed into place."""
    print(f"{PROG}: {message}", file=sys.stderr)
    sys.stderr.flush()
    sys.stdout.flush()
    os._exit(status)


def main(argv: list[str] | None = None) -> int:
    """The command line. Ctrl-C or SIGTERM at any point, the imports included (JAX's takes a
    second), leaves with one line and the signal's status."""
    previous = {signal.SIGTERM: signal.signal(signal.SIGTERM, _on_signal)}
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:  # not where it is ignored
        previous[signal.SIGINT] = signal.signal(signal.SIGINT, _on_signal)
    hook, sys.unraisablehook = sys.unraisablehook, _unraisable(sys.unraisablehook)
    excepthook, sys.excepthook = sys.excepthook, _excepthook(sys.excepthook)
    SIGNALLED.clear()
    try:
        return _main(argv)
    except KeyboardInterrupt:
        _leave("interrupted; no results written", 130)
    except Terminated:
        _leave("terminated; no results written", 128 + signal.SIGTERM)
    except Exception:
        if SIGNALLED:  # the signal's exception turned into another (in an extension's import)
            _abandon(SIGNALLED[-1])
        raise
    finally:
        sys.unraisablehook, sys.excepthook = hook, excepthook
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    return 1  # not reached


def _main(argv: list[str] | None) -> int:
    _use_agg()
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["bench"]:
        return cmd_bench(argv[1:])
    try:
        args = build_parser().parse_args(argv)
    except UsageError as exc:
        return _usage_error(exc)
    from vgbp_jax import distributed

    distributed.pin_to_cores()  # in a process of ``vgbp sweep --processes``: before JAX starts
    host_devices(getattr(args, "devices", None) or distributed.default_devices(args))
    from vgbp_jax import config, files  # config imports JAX: after the device flag is set

    commands = {"run": cmd_run, "sweep": cmd_sweep, "plot": cmd_plot}
    try:
        return commands[args.command](args)
    except (UsageError, config.ConfigError, files.FolderBusy) as exc:
        return _usage_error(exc)
    except OSError as exc:  # a file that cannot be written or read: disk full, no permission, ...
        # Every file goes to a temporary name first (files.atomic_write), so none is left
        # half-written; one line, not a traceback.
        where = f": {exc.filename}" if exc.filename else ""
        print(f"{PROG}: error: {exc.strerror or exc}{where}; nothing half-written", file=sys.stderr)
        return 1


def _use_agg() -> None:
    """The command line writes figure files and never needs a display: matplotlib's Agg backend.

    Said through MPLBACKEND when matplotlib is not imported yet: importing it only to call ``use``
    took 0.2 s of every start-up, before the run, where ``vgbp run`` imports it in a thread while
    the run computes."""
    if "matplotlib" in sys.modules:
        sys.modules["matplotlib"].use("Agg")
    else:
        os.environ["MPLBACKEND"] = "Agg"


def entry() -> None:
    """The ``vgbp`` console script: ``main``, then leave without the interpreter's teardown.

    Tearing down JAX's CPU client and its thread pools took 0.3-0.4 s after every command
    (measured); everything the command writes is closed and renamed into place before ``main``
    returns, so nothing is lost by leaving at once. ``main`` itself returns normally, for callers
    in Python (the tests)."""
    status = main()
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except BrokenPipeError:  # the reader left (vgbp ... | head): nothing more to say
        pass
    os._exit(status)


if __name__ == "__main__":
    entry()
