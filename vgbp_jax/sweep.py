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
written atomically under ``DIR/chunks`` as soon as it finishes, with the (point, seed) of each of
its rows and the identity of what made it (configuration, precision, versions, source hash). An
interrupted sweep rerun with the same ``--out`` reuses the runs of the chunks whose identity
matches, found by their recorded (point, seed), computes only the missing runs and ends with the
same files; a chunk made otherwise is refused (docs/provenance.md). Every chunk of a program is
padded to the same number of runs, so a program is compiled once.

Several processes may share a sweep's chunks (``run``'s ``share``; ``vgbp sweep --distributed``,
see ``vgbp_jax.distributed`` and docs/distributed.md): each computes its own chunks into the
shared folder, and one gathers them as a resume does.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from vgbp_jax import config, files, provenance, results, runner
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
        text = _canonical([_numbers_config(p.cfg) for p in self.points])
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
    _check_spec(spec)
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
        where = ", ".join(f"{k}={v}" for k, v in overrides.items())
        try:
            if not isinstance(base, str):
                raise ConfigError(f"experiment: expected a name, got {base!r}")
            cfg = config.load(base, {**fixed, **settings})
            if cfg["algorithm"] in config.BASELINES:  # rejax's program: not the engine's chunks
                raise ConfigError(
                    f"{cfg['algorithm']} runs with vgbp run, a sweep of it with "
                    "benchmarks/deeprl_sweep.py"
                )
        except ConfigError as exc:
            raise ConfigError(f"sweep point {i} ({where}): {exc}") from None
        points.append(Point(i, overrides, {**cfg, "experiment": f"{path.stem}/{i:04d}"}))
    _check_distinct(points)
    if len({(p.cfg["seeds"], p.cfg["trials"], p.cfg["seed"]) for p in points}) > 1:
        raise ConfigError("sweep: every point must have the same seeds and trials")
    budget = float(memory_gb or spec.get("memory_gb", runner.DEFAULT_MEMORY_GB))
    return Sweep(
        path.stem, spec["experiment"], axes, mode, points, budget, spec.get("title", path.stem)
    )


SPEC_TYPES = {  # the sweep keys whose values config.load does not check, and their types
    "experiment": (str, "the name of an experiment"),
    "mode": (str, "one of product, zip"),
    "title": (str, "a text"),
    "set": (dict, "a table of settings"),
}


def _check_spec(spec: dict[str, Any]) -> None:
    """The keys of the [sweep] table and the types of the values that are not settings."""
    unknown = set(spec) - SWEEP_KEYS
    if unknown:
        raise ConfigError(f"sweep: unknown key {sorted(unknown)[0]!r}")
    if "experiment" not in spec:
        raise ConfigError("sweep.experiment: the base experiment is missing")
    for key, (kind, what) in SPEC_TYPES.items():
        if key in spec and not isinstance(spec[key], kind):
            raise ConfigError(f"sweep.{key}: expected {what}, got {spec[key]!r}")
    if "memory_gb" in spec:
        value = spec["memory_gb"]
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if not number or not math.isfinite(value) or not value > 0:
            raise ConfigError(f"sweep.memory_gb: expected a positive number, got {value!r}")


def _check_distinct(points: list[Point]) -> None:
    """No two points with the same configuration: they would be one result twice."""
    seen: dict[str, int] = {}
    for p in points:
        key = _canonical({k: v for k, v in p.cfg.items() if k != "experiment"})
        if key in seen:
            raise ConfigError(f"sweep point {p.index} repeats point {seen[key]}")
        seen[key] = p.index


def _canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, default=str)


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
    nonfinite: np.ndarray | None = None  # (points, seeds, trials): see runner.RunResult

    @property
    def seed_steps_per_second(self) -> float:
        runs = self.returns.shape[1] * self.returns.shape[2]
        return float(np.sum(self.steps * runs) / max(self.run_seconds, 1e-9))


@dataclasses.dataclass
class Group:
    """The points of one compiled program and how its runs go in chunks."""

    index: int
    points: list[Point]
    prog: runner.Program
    layout: runner.Layout  # its chunks: one shape, one compilation

    @property
    def runs_per_device(self) -> int | None:
        """Runs computed together on a device, where the numbers depend on it (no micro-batch):
        then a chunk may be reused only by a layout with the same number; None where they
        do not (with micro-batches a run's numbers are bitwise the same in any chunk)."""
        return None if self.layout.micro_batch else self.layout.share


CHUNK_FORMAT = 2  # chunks of format 1 recorded neither their runs nor what made them


def _numbers_config(cfg: dict[str, Any]) -> dict[str, Any]:
    """The settings a run's numbers depend on: all but the devices (see ``Group``), as JSON."""
    return json.loads(_canonical({k: v for k, v in cfg.items() if k != "devices"}))


def chunk_identity(group: Group, points: list[int]) -> dict[str, Any]:
    """What a chunk of ``group``'s runs of ``points`` records, and a resumed one must match."""
    configs = {str(i): _numbers_config(p.cfg) for p in group.points if (i := p.index) in points}
    return {
        "format": CHUNK_FORMAT,
        **provenance.identity(),
        "runs_per_device": group.runs_per_device,
        "configs": configs,
    }


@dataclasses.dataclass
class Chunk:
    """A chunk file's runs: row j is run (``point[j]``, ``seed[j]``)."""

    path: Path
    point: np.ndarray
    seed: np.ndarray
    returns: np.ndarray
    terminated: np.ndarray
    greedy: np.ndarray | None
    run_seconds: float
    identity: dict[str, Any]
    nonfinite: np.ndarray | None = None  # (rows, trials): see runner.RunResult


class DamagedChunk(ValueError):
    pass


def save_chunk(path: Path, chunk: Chunk) -> None:
    extra = {k: v for k in ("greedy", "nonfinite") if (v := getattr(chunk, k)) is not None}
    arrays = dict(point=chunk.point, seed=chunk.seed, returns=chunk.returns)
    arrays.update(terminated=chunk.terminated, run_seconds=chunk.run_seconds)
    ident = np.asarray(json.dumps(chunk.identity, sort_keys=True))
    files.atomic_write(path, lambda f: np.savez(f, identity=ident, **arrays, **extra))


def read_chunk(path: Path, trials: int) -> Chunk:
    """A chunk file, checked whole (the zip's CRC of every array, the shapes of its rows);
    ``DamagedChunk`` if it cannot be read as one."""
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}  # reads (and CRC-checks) every array
        identity = json.loads(str(arrays["identity"])) if "identity" in arrays else {}
        point, seed = (np.asarray(arrays.get(k, []), np.int64) for k in ("point", "seed"))
        chunk = Chunk(
            path,
            point,
            seed,
            np.asarray(arrays["returns"], np.float64),
            np.asarray(arrays["terminated"], bool),
            np.asarray(arrays["greedy"], np.float64) if "greedy" in arrays else None,
            float(arrays["run_seconds"]),
            identity if isinstance(identity, dict) else {},
            np.asarray(arrays["nonfinite"], np.int32) if "nonfinite" in arrays else None,
        )
    except Exception as exc:  # a damaged zip or array raises any of several errors
        raise DamagedChunk(f"{path.name}: {type(exc).__name__}: {exc}") from None
    rows = len(chunk.point) if "point" in arrays else len(chunk.returns)
    shapes = [chunk.returns.shape, chunk.terminated.shape]
    shapes += [x.shape for x in (chunk.greedy, chunk.nonfinite) if x is not None]
    if any(shape != (rows, trials) for shape in shapes) or len(chunk.seed) != len(chunk.point):
        raise DamagedChunk(f"{path.name}: its arrays do not have one row per run")
    return chunk


@dataclasses.dataclass
class Resume:
    """The runs an earlier invocation left in ``DIR/chunks`` that this one reuses."""

    found: set[tuple[int, int]]  # the (point, seed) of every run they hold
    chunks: list[Chunk]
    damaged: list[tuple[Path, str]]  # the chunks left out as damaged (computed again), and why


def _mismatch(chunk: Chunk, sweep: Sweep, groups: list[Group]) -> str | None:
    """Why ``chunk`` cannot be reused by this command, or None if it can."""
    ident = chunk.identity
    if ident.get("format") != CHUNK_FORMAT:
        return "an older vgbp that did not record which runs a chunk holds"
    differs = provenance.differences(ident, provenance.identity())
    if differs:
        return ", ".join(differs)
    group_of = {p.index: g for g in groups for p in g.points}
    n_seeds, first = sweep.seeds, sweep.points[0].cfg["seed"]
    for i in set(chunk.point.tolist()):
        if i not in group_of:
            return f"point {i}, which this sweep does not have"
        recorded = (ident.get("configs") or {}).get(str(i))
        if recorded != _numbers_config(sweep.points[i].cfg):
            return f"another configuration of point {i}"
        if group_of[i].runs_per_device not in (None, ident.get("runs_per_device")):
            was, now = ident.get("runs_per_device"), group_of[i].runs_per_device
            return f"{was} runs per device computed together (micro_batch = 0), now {now}"
    if not ((chunk.seed >= first) & (chunk.seed < first + n_seeds)).all():
        return "seeds this sweep does not have"
    return None


def scan(sweep: Sweep, groups: list[Group], out: Path) -> Resume:
    """The chunks in ``out/chunks`` this command can reuse; damaged ones are left out (and
    computed again). ConfigError if any was made by another configuration, precision or code:
    one result must never mix them."""
    trials = sweep.points[0].cfg["trials"]
    resume = Resume(set(), [], [])
    for path in sorted((out / "chunks").glob("*.npz")):
        try:
            chunk = read_chunk(path, trials)
        except DamagedChunk as exc:
            resume.damaged.append((path, str(exc)))
            continue
        why = _mismatch(chunk, sweep, groups)
        if why is not None:
            raise ConfigError(
                f"{path}: computed with {why}; resume with the settings it was started with, "
                "or pass --force to start over"
            )
        resume.chunks.append(chunk)
        resume.found.update(zip(chunk.point.tolist(), chunk.seed.tolist(), strict=True))
    return resume


SHARED_MICRO_BATCHES = 2  # micro-batches per device in a chunk of a sweep shared by processes


def layout(
    sweep: Sweep, on_trial: Callable[[int, int], None] | None = None, shared: bool = False
) -> list[Group]:
    """Each program's points, built program and ``runner.Layout`` (its chunks, shares and
    micro-batches).

    ``shared``: for a sweep whose chunks processes share (``run``'s ``share``), chunks of at
    most ``SHARED_MICRO_BATCHES`` micro-batches per device, so that every process gets several
    and a process that dies loses little. The size depends on the devices of a process, never
    on the number of processes; with ``micro_batch = 0`` it stays as without sharing, since the
    numbers then depend on the runs computed together."""
    groups = []
    for g, pts in enumerate(programs(sweep)):
        runs, cfg = len(pts) * sweep.seeds, pts[0].cfg
        devices = runner.resolve_devices({**cfg, "seeds": runs})
        prog = runner.build(config.static_settings(cfg), on_trial, devices)
        at_most = SHARED_MICRO_BATCHES if shared else None  # micro-batches per device
        layout = runner.Layout.of_sweep(prog, cfg, runs, sweep.memory_gb, at_most)
        groups.append(Group(g, pts, prog, layout))
    return groups


def chunk_rows(
    groups: list[Group], todo: list[np.ndarray], n_seeds: int, share: tuple[int, int] | None
) -> list[list[np.ndarray]]:
    """Per group, the rows (in its run order) of each chunk to compute: ``todo``'s runs cut into
    chunks of the group's size.

    ``share`` = (process, processes): only this process's chunks. The chunks are then cut from
    the group's whole run order (chunk k holds runs k * size .. (k + 1) * size - 1, those of them
    still to do), numbered over all groups, and chunk k is process k % processes's: which
    process computes which run depends on the sweep alone, not on the chunks each process found
    when it started (a run found by one process and not by another is at most computed twice,
    with the same numbers, never left out)."""
    pairs = list(zip(groups, todo, strict=True))
    if share is None:
        return [
            [left[lo : lo + g.layout.runs] for lo in range(0, len(left), g.layout.runs)]
            for g, left in pairs
        ]
    process, processes = share
    out, number = [], 0
    for g, left in pairs:
        size, blocks = g.layout.runs, g.layout.chunks(len(g.points) * n_seeds)
        mine = []
        for k in range(blocks):
            rows = left[(left >= k * size) & (left < (k + 1) * size)]
            if (number + k) % processes == process and len(rows):
                mine.append(rows)
        out.append(mine)
        number += blocks
    return out


def _chunk_path(out: Path, group: int, point: np.ndarray, seed: np.ndarray) -> Path:
    """Named by its runs: a chunk of other runs never takes the name of one already there."""
    digest = hashlib.sha256(np.stack([point, seed]).astype(np.int64).tobytes()).hexdigest()
    return out / "chunks" / f"program{group:02d}-{digest[:12]}.npz"


def run(
    sweep: Sweep,
    out: Path,
    on_trial: Callable[[int, int], None] | None = None,
    on_chunk: Callable[[int, int, bool], None] | None = None,
    plan: Callable[[int], None] | None = None,
    on_compiled: Callable[[], None] | None = None,
    groups: list[Group] | None = None,
    resume: Resume | None = None,
    share: tuple[int, int] | None = None,
) -> SweepResult:
    """Run every (point, seed) of ``sweep``, reusing the runs of the chunks in ``out/chunks``
    whose identity matches (``scan``; ``groups`` and ``resume`` if already made, as ``vgbp
    sweep`` does to refuse a mismatch before writing anything). Runs are found by the
    (point, seed) their chunk records, so a resume with another chunk size or device count
    reuses them correctly.

    ``plan(total_trials)`` is called once with the number of chunk-trials of the work left (for a
    progress bar), ``on_trial(done, trials)`` as a chunk's trials progress, and
    ``on_chunk(points_done, points, computed)`` after each chunk, computed or reused, and
    ``on_compiled()`` after each program is compiled (or loaded), before it runs.

    ``share`` = (process, processes): compute only this process's chunks (``chunk_rows``) of a
    sweep that several processes share; the result then holds NaN for the others' runs.
    """
    n_seeds, trials = sweep.seeds, sweep.points[0].cfg["trials"]
    first_seed = sweep.points[0].cfg["seed"]
    seeds = np.arange(first_seed, first_seed + n_seeds)
    n_points = len(sweep.points)
    returns = np.full((n_points, n_seeds, trials), np.nan)
    terminated = np.zeros((n_points, n_seeds, trials), bool)
    greedy = np.full((n_points, n_seeds, trials), np.nan)
    nonfinite = np.full((n_points, n_seeds, trials), -1, np.int32)
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    groups = groups if groups is not None else layout(sweep, on_trial)
    resume = resume if resume is not None else scan(sweep, groups, out)
    for path, _ in resume.damaged:  # their runs are computed again below
        path.unlink(missing_ok=True)
    todo = []  # per group: the indices (in the group's run order) of the runs left to compute
    for g in groups:
        # run r of the group is (point r // n_seeds, seed r % n_seeds)
        runs = itertools.product((p.index for p in g.points), seeds.tolist())
        todo.append(np.array([r for r, run in enumerate(runs) if run not in resume.found], int))
    chunks = chunk_rows(groups, todo, n_seeds, share)
    if plan is not None:
        plan(trials * sum(len(c) for c in chunks))

    def store(chunk: Chunk, rows) -> None:
        p, s = chunk.point[rows], chunk.seed[rows] - first_seed
        returns[p, s] = chunk.returns[rows]
        terminated[p, s] = chunk.terminated[rows]
        if chunk.greedy is not None:
            greedy[p, s] = chunk.greedy[rows]
        if chunk.nonfinite is not None:
            nonfinite[p, s] = chunk.nonfinite[rows]

    def report(computed_now: bool) -> None:
        if on_chunk is not None:
            done_points = int(np.sum(~np.isnan(returns[:, :, 0]).any(axis=1)))
            on_chunk(done_points, n_points, computed_now)

    compiled_programs, compile_s, run_s = 0, 0.0, 0.0
    point_seconds = np.zeros(n_points)
    computed = 0
    for g, rows_of_chunks in zip(groups, chunks, strict=True):
        members = {p.index for p in g.points}
        group_s = 0.0
        for chunk in resume.chunks:
            if not members.intersection(chunk.point.tolist()):
                continue
            store(chunk, slice(None))  # a run in two chunks has the same numbers in both
            run_s += chunk.run_seconds  # the chunk's own compute time, from when it ran
            group_s += chunk.run_seconds
            report(False)
        point_of = np.repeat(np.array([p.index for p in g.points]), n_seeds)
        seed_of = np.tile(seeds, len(g.points))
        hp_all = runner.stack_hp([runner.batch_hp(p.cfg, n_seeds) for p in g.points])
        chunk_results = runner.run_chunks(
            g.prog, g.layout, seed_of, hp_all, rows_of_chunks, on_compiled
        )
        for k, (rows, res) in enumerate(zip(rows_of_chunks, chunk_results, strict=True)):
            if k == 0:  # the chunk that compiled the program (or loaded it)
                compiled_programs += 1
                compile_s += res.compile_seconds
            run_s += res.run_seconds
            group_s += res.run_seconds
            point, seed = point_of[rows], seed_of[rows].astype(np.int64)
            chunk = Chunk(
                _chunk_path(out, g.index, point, seed),
                point,
                seed,
                res.returns,
                res.terminated,
                res.greedy_returns,
                res.run_seconds,
                chunk_identity(g, set(point.tolist())),
                res.nonfinite,
            )
            save_chunk(chunk.path, chunk)
            store(chunk, slice(None))
            computed += 1
            report(True)
        for p in g.points:
            point_seconds[p.index] = group_s / len(g.points)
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
        len(resume.chunks),
        point_seconds,
        nonfinite,
    )


def write(sweep: Sweep, res: SweepResult, out: Path) -> dict[str, Any]:
    """Per-point summaries, the labelled dataset, the sensitivity figure and ``index.json``."""
    from vgbp_jax import plots

    n_seeds = res.returns.shape[1]
    seeds = np.arange(sweep.points[0].cfg["seed"], sweep.points[0].cfg["seed"] + n_seeds)
    entries, summaries = [], []
    passive = runner.passive_returns([p.cfg for p in sweep.points])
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
            greedy_returns=res.greedy[p.index] if p.cfg["greedy_test"] else None,
        )
        summary["run_seconds_note"] = "its program's run time shared evenly over its points"
        summary["provenance"]["point"] = p.index
        results.write_summary(d / "summary.json", summary)
        summaries.append(summary)
        entries.append(
            {
                "index": p.index,
                "overrides": p.overrides,
                "summary": str((d / "summary.json").relative_to(out)),
                "config": p.cfg,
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
        "provenance": {**provenance.identity(), "seed_indices": seeds.tolist()},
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
    ds.attrs.update(results.provenance_attrs())
    ds.attrs.update(sweep=sweep.name, experiment=sweep.base, axes=json.dumps(list(sweep.axes)))
    ds.attrs.update(configs=json.dumps([p.cfg for p in sweep.points], default=str))
    return ds


def open_sweep(out: Path) -> xr.Dataset:
    """The sweep's results with one dimension per axis for a product grid (point for zip)."""
    ds = results.open_checked(Path(out) / "results.nc")
    axes = json.loads(ds.attrs["axes"])
    index = json.loads((Path(out) / "index.json").read_text())
    if index["mode"] == "product" and len(axes) == 1:  # set_index makes no MultiIndex of one
        ds = ds.swap_dims(point=axes[0]).drop_vars("point").transpose(..., axes[0])
    elif index["mode"] == "product":
        ds = ds.set_index(point=axes).unstack("point")
    return ds


def check_out(out: Path, sweep: Sweep, force: bool) -> None:
    """A folder may be resumed only by the same sweep; finished results need --force, and a
    run's folder is never used (``files.wrong_kind_problem``). Reads only: call it again holding
    ``files.locked(out)``, where no other command can change the folder meanwhile."""
    problem = files.out_folder_problem(out) or files.wrong_kind_problem(out, "sweep")
    if problem:
        raise ConfigError(problem)
    if force or not out.is_dir():
        return
    marker = out / "sweep.json"
    if marker.exists():
        previous = _read_marker(marker)
        if previous.get("digest") != sweep.digest():
            raise ConfigError(f"{out} holds another sweep's results; pass --force to replace them")
        if (out / "index.json").exists():
            raise ConfigError(f"{out} already holds this sweep's results; pass --force to redo it")
    elif not files.is_empty(out):
        raise ConfigError(f"{out} is not empty; pass --force to use it")


def _read_marker(marker: Path) -> dict[str, Any]:
    try:
        previous = json.loads(marker.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        previous = None
    if not isinstance(previous, dict):
        raise ConfigError(f"{marker} is damaged; pass --force to start the sweep over")
    return previous


def prepare_out(out: Path, sweep: Sweep, force: bool) -> None:
    """With --force, start over: every file an earlier sweep wrote goes first. Then the marker
    that names the sweep the folder's chunks belong to."""
    if force and out.is_dir():
        files.remove_outputs(out, files.SWEEP_OUTPUTS)
    out.mkdir(parents=True, exist_ok=True)
    spec = {"sweep": sweep.name, "digest": sweep.digest(), "started": time.time()}
    files.atomic_write(out / "sweep.json", lambda f: f.write_text(json.dumps(spec)))
