"""Sweeps: a grid of experiments run as few compiled programs as their static settings allow.

A sweep file (``sweeps/NAME.toml``) names a base experiment and the axes to vary::

    [sweep]
    experiment = "pendulum-vgbp-lstd"   # the base: a name in sweeps/ or a TOML path
    mode = "product"                    # every combination of the axes; "zip": the i-th values
    seeds = 20                          # optional: overrides of the base, as --set would give
    [sweep.set]
    trials = 200
    [sweep.axes]
    "critic.lambda" = [0.0, 0.3, 0.6, 0.9]
    "explore.sigma" = [0.5, 1.0, 2.0]

Instead of axes, ``[[sweep.points]]`` tables list the points one by one (``mode = "list"``), each
with its overrides and optionally its own base ``experiment``: the way to name the valid cells
of a factorial whose factors do not all combine (the Section VII ablation).

Every point is validated like a ``vgbp run`` before anything is compiled. Points whose static
settings agree (shapes, rules, the algorithm) share one program: their (point, seed) runs are one
vmapped run axis, and an axis over a traced setting (gamma, lambda, sigma, A0, ...) costs no
compilation at all. Programs run one after another.

The run axis is cut into chunks that fit a memory budget (``memory_gb``); each chunk's results are
written atomically under ``DIR/chunks`` as soon as it finishes, so an interrupted sweep rerun with
the same ``--out`` computes only the missing chunks and ends with the same files. Every chunk of a
program is padded to the same number of runs, so a program is compiled once.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
import xarray as xr

from vgbp_jax import config, experiment, files, results
from vgbp_jax.config import ConfigError

SWEEP_KEYS = {"experiment", "mode", "seeds", "seed", "set", "axes", "points", "memory_gb", "title"}


@dataclasses.dataclass(frozen=True)
class Point:
    index: int
    overrides: dict[str, Any]  # the axis values of this point
    cfg: dict[str, Any]  # the validated configuration


@dataclasses.dataclass(frozen=True)
class Sweep:
    name: str
    base: str
    axes: dict[str, list]
    mode: str
    points: list[Point]
    memory_gb: float
    title: str

    @property
    def seeds(self) -> int:
        return self.points[0].cfg["seeds"]

    def digest(self) -> str:
        """Identifies the sweep's computations: a rerun may reuse chunks only if it matches."""
        # devices excluded: a run's numbers do not depend on them (experiment.build)
        cfgs = [{k: v for k, v in p.cfg.items() if k != "devices"} for p in self.points]
        text = json.dumps(cfgs, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def load(name: str, devices: int | None = None, memory_gb: float | None = None) -> Sweep:
    """Read and validate a sweep file and every one of its points."""
    path = config.resolve(name)
    try:
        table = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    spec = table.get("sweep")
    if not isinstance(spec, dict):
        raise ConfigError(f"{path.stem}: not a sweep (no [sweep] table); use vgbp run for it")
    unknown = set(spec) - SWEEP_KEYS
    if unknown:
        raise ConfigError(f"sweep: unknown key {sorted(unknown)[0]!r}")
    if "experiment" not in spec:
        raise ConfigError("sweep.experiment: the base experiment is missing")
    if "points" in spec:
        listed = spec["points"]
        if (
            not isinstance(listed, list)
            or not all(isinstance(t, dict) for t in listed)
            or not listed
        ):
            raise ConfigError("sweep.points: expected [[sweep.points]] tables")
        keys = sorted({k for t in listed for k in t})
        axes = {k: [t.get(k, "") for t in listed] for k in keys}
        mode = "list"
        combos = [dict(t) for t in listed]
    else:
        axes = spec.get("axes", {})
        if not isinstance(axes, dict) or not axes:
            raise ConfigError("sweep.axes: expected a table of keys with lists of values")
        for key, values in axes.items():
            if not isinstance(values, list) or not values:
                raise ConfigError(f"sweep.axes.{key}: expected a non-empty list of values")
        mode = spec.get("mode", "product")
        if mode not in ("product", "zip"):
            raise ConfigError(f"sweep.mode: {mode!r} is not one of product, zip")
        if mode == "zip" and len({len(v) for v in axes.values()}) > 1:
            raise ConfigError("sweep.axes: zipped axes must have the same length")
        values = list(axes.values())
        rows = zip(*values, strict=True) if mode == "zip" else itertools.product(*values)
        combos = [dict(zip(axes, row, strict=True)) for row in rows]
    fixed = dict(spec.get("set", {}))
    for key in ("seeds", "seed"):
        if key in spec:
            fixed[key] = spec[key]
    if devices is not None:
        fixed["devices"] = devices
    points = []
    for i, overrides in enumerate(combos):
        settings = {k: v for k, v in overrides.items() if k != "experiment"}
        base = overrides.get("experiment", spec["experiment"])
        try:
            cfg = config.load(base, {**fixed, **settings})
        except ConfigError as exc:
            where = ", ".join(f"{k}={v}" for k, v in overrides.items())
            raise ConfigError(f"sweep point {i} ({where}): {exc}") from None
        points.append(Point(i, overrides, {**cfg, "experiment": f"{path.stem}/{i:04d}"}))
    if len({(p.cfg["seeds"], p.cfg["trials"], p.cfg["seed"]) for p in points}) > 1:
        raise ConfigError("sweep: every point must have the same seeds and trials")
    budget = float(memory_gb or spec.get("memory_gb", experiment.DEFAULT_MEMORY_GB))
    if not budget > 0:
        raise ConfigError(f"sweep.memory_gb: must be positive, got {budget}")
    return Sweep(
        path.stem, spec["experiment"], axes, mode, points, budget, spec.get("title", path.stem)
    )


def programs(sweep: Sweep) -> list[list[Point]]:
    """The points grouped by their static settings: one compiled program per group."""
    groups: dict[tuple, list[Point]] = {}
    for p in sweep.points:
        groups.setdefault(config.static_part(p.cfg), []).append(p)
    return list(groups.values())


@dataclasses.dataclass
class SweepResult:
    returns: np.ndarray  # (points, seeds, trials)
    terminated: np.ndarray
    greedy: np.ndarray  # (points, seeds, trials): greedy-test returns, NaN without greedy_test
    programs: int  # programs compiled by this invocation
    compile_seconds: float
    run_seconds: float
    steps: np.ndarray  # steps per trial of each point
    computed_chunks: int
    reused_chunks: int
    point_seconds: np.ndarray  # each point's share of its program's run time (this invocation)
    nonfinite: np.ndarray | None = None  # (points, seeds, trials): see experiment.RunResult

    @property
    def seed_steps_per_second(self) -> float:
        runs = self.returns.shape[1] * self.returns.shape[2]
        return float(np.sum(self.steps * runs) / max(self.run_seconds, 1e-9))


def _save_chunk(path: Path, **arrays) -> None:
    np.savez(path, **arrays)


def _chunk_path(out: Path, group: int, chunk: int) -> Path:
    return out / "chunks" / f"program{group:02d}-chunk{chunk:04d}.npz"


def run(
    sweep: Sweep,
    out: Path,
    on_trial: Callable[[int, int], None] | None = None,
    on_chunk: Callable[[int, int, bool], None] | None = None,
    plan: Callable[[int], None] | None = None,
    on_compiled: Callable[[], None] | None = None,
) -> SweepResult:
    """Run every (point, seed) of ``sweep``, reusing the chunks already in ``out/chunks``.

    ``plan(total_trials)`` is called once with the number of chunk-trials of the work left (for a
    progress bar), ``on_trial(done, trials)`` as a chunk's trials progress, and
    ``on_chunk(points_done, points, computed)`` after each chunk, computed or reused, and
    ``on_compiled()`` after each program is compiled (or loaded), before it runs.
    """
    n_seeds, trials = sweep.seeds, sweep.points[0].cfg["trials"]
    seeds = np.arange(sweep.points[0].cfg["seed"], sweep.points[0].cfg["seed"] + n_seeds)
    n_points = len(sweep.points)
    returns = np.full((n_points, n_seeds, trials), np.nan)
    terminated = np.zeros((n_points, n_seeds, trials), bool)
    greedy = np.full((n_points, n_seeds, trials), np.nan)
    nonfinite = np.full((n_points, n_seeds, trials), -1, np.int32)
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    groups = programs(sweep)
    layout = []  # (group index, its points, its program, chunk size, chunk starts)
    todo = 0
    for g, pts in enumerate(groups):
        static = config.static_settings(pts[0].cfg)
        devices = experiment.resolve_devices({**pts[0].cfg, "seeds": len(pts) * n_seeds})
        prog = experiment.build(static, on_trial, devices)
        size = min(len(pts) * n_seeds, experiment.chunk_runs(prog, pts[0].cfg, sweep.memory_gb))
        size += (-size) % devices
        starts = list(range(0, len(pts) * n_seeds, size))
        layout.append((g, pts, prog, size, starts))
        todo += trials * sum(not _chunk_path(out, g, c).exists() for c in range(len(starts)))
    if plan is not None:
        plan(todo)

    compiled_programs, compile_s, run_s = 0, 0.0, 0.0
    point_seconds = np.zeros(n_points)
    computed = reused = 0
    for g, pts, prog, size, starts in layout:
        # run r of the group is (point r // n_seeds, seed r % n_seeds)
        point_of = np.repeat(np.arange(len(pts)), n_seeds)
        seed_of = np.tile(seeds, len(pts))
        hp_all = experiment.stack_hp([experiment.batch_hp(p.cfg, n_seeds) for p in pts])
        compiled = None
        group_s = 0.0
        for c, lo in enumerate(starts):
            hi = min(lo + size, len(point_of))
            path = _chunk_path(out, g, c)
            computed_now = not path.exists()
            if not computed_now:
                with np.load(path) as f:
                    r, t = f["returns"], f["terminated"]
                    gr = f["greedy"] if "greedy" in f else None
                    nf = f["nonfinite"] if "nonfinite" in f else np.full(t.shape, -1)
                    seconds = float(f["run_seconds"])
                run_s += seconds  # the chunk's own compute time, from when it ran
                group_s += seconds
                reused += 1
            else:
                hp = jax.tree.map(lambda x: x[lo:hi], hp_all)  # noqa: B023
                res, compiled_now = experiment.run_batch(
                    prog,
                    seed_of[lo:hi],
                    hp,
                    on_compiled=on_compiled if compiled is None else None,
                    compiled=compiled,
                    pad_to=size,
                )
                if compiled is None:
                    compiled_programs += 1
                    compile_s += res.compile_seconds
                compiled = compiled_now
                run_s += res.run_seconds
                group_s += res.run_seconds
                r, t, gr, nf = res.returns, res.terminated, res.greedy_returns, res.nonfinite
                extra = {"nonfinite": nf} if gr is None else {"greedy": gr, "nonfinite": nf}
                files.atomic_write(
                    path,
                    functools.partial(
                        _save_chunk, returns=r, terminated=t, run_seconds=res.run_seconds, **extra
                    ),
                )
                computed += 1
            for j in range(hi - lo):
                idx = pts[point_of[lo + j]].index
                returns[idx, (lo + j) % n_seeds] = r[j]
                terminated[idx, (lo + j) % n_seeds] = t[j]
                nonfinite[idx, (lo + j) % n_seeds] = nf[j]
                if gr is not None:
                    greedy[idx, (lo + j) % n_seeds] = gr[j]
            done_points = int(np.sum(~np.isnan(returns[:, :, 0]).any(axis=1)))
            if on_chunk is not None:
                on_chunk(done_points, n_points, computed_now)
        for p in pts:
            point_seconds[p.index] = group_s / len(pts)
    steps = np.array([p.cfg["env.steps"] for p in sweep.points])
    return SweepResult(
        returns,
        terminated,
        greedy,
        compiled_programs,
        compile_s,
        run_s,
        steps,
        computed,
        reused,
        point_seconds,
        nonfinite,
    )


def write(sweep: Sweep, res: SweepResult, out: Path) -> dict[str, Any]:
    """Per-point summaries, the labelled dataset, the sensitivity figure and ``index.json``."""
    from vgbp_jax import plots

    n_seeds = res.returns.shape[1]
    seeds = np.arange(sweep.points[0].cfg["seed"], sweep.points[0].cfg["seed"] + n_seeds)
    entries, summaries = [], []
    passive = experiment.passive_returns([p.cfg for p in sweep.points])
    for p in sweep.points:
        d = out / "points" / f"{p.index:04d}"
        d.mkdir(parents=True, exist_ok=True)
        steps = p.cfg["env.steps"]
        summary = results.summarize(
            res.returns[p.index],
            p.cfg,
            trial_seconds=steps * float(p.cfg["env.dt"]),
            compile_seconds=res.compile_seconds,
            run_seconds=max(float(res.point_seconds[p.index]), 1e-9),
            steps=steps,
            passive_return=passive[p.index],
            terminated=res.terminated[p.index],
            greedy_returns=res.greedy[p.index] if p.cfg.get("greedy_test") else None,
        )
        summary["run_seconds_note"] = "its program's run time shared evenly over its points"
        results.write_summary(d / "summary.json", summary)
        summaries.append(summary)
        entries.append(
            {
                "index": p.index,
                "overrides": p.overrides,
                "summary": str((d / "summary.json").relative_to(out)),
                "final_return_mean": summary["final_return_mean"],
                "final_return_ci95": summary["final_return_ci95"],
                "passive_return": summary["passive_return"],
                "convergence_trial": summary["convergence_trial"],
                "convergence_trial_strict": summary["convergence_trial_strict"],
                "seed_steps_per_second": summary["seed_steps_per_second"],
            }
        )
    ds = dataset(sweep, res.returns, res.terminated, seeds, res.greedy)
    results.write_dataset(out / "results.nc", ds)
    files.atomic_write(
        out / "sensitivity.png", lambda f: plots.sensitivity(sweep.axes, entries, summaries, f)
    )
    write_table(sweep, entries, out)
    if len(sweep.points) <= 12:
        labelled = [
            {**s, "algorithm": label(e["overrides"])}
            for e, s in zip(entries, summaries, strict=True)
        ]
        files.atomic_write(out / "comparison.png", lambda f: plots.comparison(labelled, f))
    index = {
        "sweep": sweep.name,
        "title": sweep.title,
        "experiment": sweep.base,
        "mode": sweep.mode,
        "axes": sweep.axes,
        "seeds": n_seeds,
        "trials": int(res.returns.shape[2]),
        "points": entries,
        "programs": len(programs(sweep)),
        "programs_compiled": res.programs,
        "compile_seconds": res.compile_seconds,
        "run_seconds": res.run_seconds,
        "seed_steps_per_second": res.seed_steps_per_second,
        "chunks_computed": res.computed_chunks,
        "chunks_reused": res.reused_chunks,
        "digest": sweep.digest(),
        "versions": results.versions(),
    }
    files.atomic_write(out / "index.json", lambda f: f.write_text(json.dumps(index, indent=2)))
    return index


def label(overrides: dict[str, Any]) -> str:
    return ", ".join(f"{k.split('.')[-1]}={v}" for k, v in overrides.items() if v != "")


def write_table(sweep: Sweep, entries: list[dict], out: Path) -> None:
    """``table.md`` and ``table.csv``: each point's settings, convergence trials (the criterion
    and the strict one), final return with its 95% CI and seed-steps per second."""
    import csv
    import io

    keys = list(sweep.axes)
    convergence = ["convergence_trial", "convergence_trial_strict"]
    head = [*keys, *convergence, "final_return", "ci95_low", "ci95_high", "seed_steps_per_s"]
    rows = []
    for e in entries:
        lo, hi = e["final_return_ci95"]
        rows.append(
            [
                *(e["overrides"].get(k, "") for k in keys),
                *("" if e[c] is None else e[c] for c in convergence),
                f"{e['final_return_mean']:.1f}",
                "" if lo is None else f"{lo:.1f}",
                "" if hi is None else f"{hi:.1f}",
                f"{e['seed_steps_per_second']:.0f}",
            ]
        )
    buf = io.StringIO()
    csv.writer(buf).writerows([head, *rows])
    files.atomic_write(out / "table.csv", lambda f: f.write_text(buf.getvalue()))
    md = [f"# {sweep.title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    md += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    files.atomic_write(out / "table.md", lambda f: f.write_text("\n".join(md) + "\n"))


def dataset(sweep: Sweep, returns, terminated, seeds, greedy=None) -> xr.Dataset:
    """Dims (point, seed, trial), with one coordinate per axis along ``point``: a notebook gets
    one dim per axis of a product grid with ``ds.set_index(point=list(axes)).unstack("point")``.
    ``greedy_test_returns`` (NaN for points without ``greedy_test``) if any point has them."""
    n_points, _, n_trials = returns.shape
    ds = xr.Dataset(
        {
            "returns": (("point", "seed", "trial"), returns),
            "terminated": (("point", "seed", "trial"), terminated.astype(np.int8)),
        },
        coords={
            "point": np.arange(n_points, dtype=np.int32),
            "seed": np.asarray(seeds, np.int32),
            "trial": np.arange(1, n_trials + 1, dtype=np.int32),
        },
    )
    for key, values in sweep.axes.items():
        column = [p.overrides.get(key, "") for p in sweep.points]
        mixed = len({type(v) for v in column}) > 1
        if mixed or isinstance(values[0], list):
            column = [v if isinstance(v, str) else json.dumps(v) for v in column]  # as text
        ds.coords[key] = ("point", np.asarray(column))
    ds["returns"].attrs.update(long_name="sum of rewards per trial")
    if greedy is not None and not np.isnan(greedy).all():
        ds["greedy_test_returns"] = (("point", "seed", "trial"), greedy)
        ds["greedy_test_returns"].attrs.update(long_name=results.GREEDY_TEST_NAME)
    ds.attrs.update(sweep=sweep.name, experiment=sweep.base, axes=json.dumps(list(sweep.axes)))
    return ds


def open_sweep(out: Path) -> xr.Dataset:
    """The sweep's results with one dimension per axis for a product grid (point for zip)."""
    ds = xr.open_dataset(Path(out) / "results.nc")
    axes = json.loads(ds.attrs["axes"])
    index = json.loads((Path(out) / "index.json").read_text())
    if index["mode"] == "product":
        ds = ds.set_index(point=axes).unstack("point")
    return ds


def check_out(out: Path, sweep: Sweep, force: bool) -> None:
    """A folder may be resumed only by the same sweep; finished results need --force."""
    marker = out / "sweep.json"
    problem = files.out_folder_problem(out)
    if problem:
        raise ConfigError(problem)
    if marker.exists():
        previous = json.loads(marker.read_text())
        if previous.get("digest") != sweep.digest() and not force:
            raise ConfigError(f"{out} holds another sweep's results; pass --force to replace them")
        if (out / "index.json").exists() and not force:
            raise ConfigError(f"{out} already holds this sweep's results; pass --force to redo it")
    elif out.is_dir() and any(out.iterdir()) and not force:
        raise ConfigError(f"{out} is not empty; pass --force to use it")


def prepare_out(out: Path, sweep: Sweep, force: bool) -> None:
    import shutil

    marker = out / "sweep.json"
    if force and out.is_dir():
        same = marker.exists() and json.loads(marker.read_text()).get("digest") == sweep.digest()
        if not same or (out / "index.json").exists():
            shutil.rmtree(out / "chunks", ignore_errors=True)
            (out / "index.json").unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    spec = {"sweep": sweep.name, "digest": sweep.digest(), "started": time.time()}
    files.atomic_write(marker, lambda f: f.write_text(json.dumps(spec)))
