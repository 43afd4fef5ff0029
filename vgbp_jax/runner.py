"""Running many runs as compiled programs: chunks of runs, device shares, micro-batches.

A run is one seed of one configuration (in a sweep, one (point, seed)); runs are independent, and
``vgbp_jax.loop`` builds the trial of one. This module vmaps it over many runs, compiles the
result once per shape and dispatches it. Its words, in this sense in ``vgbp run`` (``plan``),
``vgbp sweep`` (``vgbp_jax.sweep``) and the sweeps shared by processes (``vgbp_jax.distributed``):

- chunk: the runs of one call of a program. A run of more seeds than the memory budget holds,
  or a sweep, goes in chunks, one after another (``run_chunks``); a sweep saves each chunk as one
  file. Every chunk of a program is padded with copies of its last run to one number of runs
  (the copies' results are dropped), so that the program is compiled once.
- share: one device's part of a chunk, of equal size on every device; each device runs the same
  single-device program on its own share (``build``).
- micro-batch: the ``micro_batch`` runs of a share computed together, one micro-batch after
  another (``loop.in_micro_batches``; 0: the whole share at once).
- segment: with progress reports, a chunk's trials are dispatched in segments of
  ``segment_trials`` trials, one dispatch each, with a report between them.

``Layout`` says how one program's runs go: the devices, the micro-batch and the runs per chunk,
from which follow the runs of one call (padded) and of one share. It is made once per program
(``Layout.of_run``, ``Layout.of_sweep``), and all padding follows from it.

The program scans over trials; inside each trial it vmaps one trial over the run axis, and a
trial scans over steps. ``vmap(scan)`` and ``scan(vmap)`` are the same computation, but with the
run axis inside, the trials can be cut into segments.

Randomness: run ``seed`` gets the key ``loop.run_keys``; everything it draws derives from that key
alone, and it is computed by the same code whatever else runs beside it (fixed micro-batches,
one single-device program per device: see ``build``), so its numbers are bitwise the same alone,
in a batch, in a sweep or on several devices.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import json
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vgbp_jax import agents, config, envs, executables, loop
from vgbp_jax.agents.base import Agent


@dataclasses.dataclass(frozen=True)
class Program:
    """A compiled-on-demand batched experiment for one set of static settings."""

    static: dict[str, Any]
    env: Any
    agent: Agent
    fn: Callable  # jitted (seeds[R], hp[R, ...]) -> (returns[R, trials], terminated[R, trials],
    #               greedy-test returns[R, trials] or None, nonfinite[R, trials] (after each
    #               trial, the first non-finite part of the agent state or -1: see
    #               ``first_nonfinite``), final agent states), for the runs of one share
    devices: tuple = ()  # the devices that share the runs (empty: the default device)
    # For a run with progress reports, the same computation in segments (see ``run_batch``):
    start: Callable | None = None  # jitted (seeds, hp) -> (initial agent states, trial keys)
    segment: Callable | None = None  # jitted (states, trial keys, hp, first) -> (returns[R, s],
    #               terminated[R, s], greedy-test returns or None, nonfinite[R, s], states)
    #               for trials first .. first + s - 1
    on_trial: Callable[[int, int], None] | None = None  # (trials done, trials) after a segment
    segment_trials: int = 1  # trials per segment

    def place(self, tree):
        """Put inputs on the program's first device (the default device if none was chosen)."""
        return tree if not self.devices else jax.device_put(tree, self.devices[0])

    @property
    def trials(self) -> int:
        return self.static["trials"]

    @property
    def steps(self) -> int:
        return self.static["env.steps"]

    @property
    def device_count(self) -> int:
        """The devices its runs are shared over (one share each)."""
        return max(len(self.devices), 1)

    @property
    def micro_batch(self) -> int:
        return self.static["micro_batch"]


def _float_leaves(state) -> list:
    """The (path, leaf) pairs of ``state`` that can hold a NaN or an infinity, in a fixed order."""
    pairs = jax.tree_util.tree_leaves_with_path(state)
    return [(path, x) for path, x in pairs if jnp.issubdtype(x.dtype, jnp.inexact)]


def first_nonfinite(state) -> jax.Array:
    """Per run (the leading axis of every leaf of ``state``): the index of the first float part of
    the agent state (``state_parts`` names them) that holds a NaN or an infinity, -1 if none.

    An output of every trial, so that a run whose agent diverged is reported even when its returns
    stay finite (a Sarsa critic whose weights are NaN still picks actions)."""
    leaves = [x for _, x in _float_leaves(state)]
    if not leaves:
        return jnp.full(jax.tree.leaves(state)[0].shape[:1], -1, jnp.int32)
    bad = jnp.stack([~jnp.isfinite(x.reshape(x.shape[0], -1)).all(axis=1) for x in leaves], 1)
    return jnp.where(bad.any(axis=1), jnp.argmax(bad, axis=1), -1).astype(jnp.int32)


def state_parts(cfg: dict[str, Any]) -> list[str]:
    """The names of the float parts of ``cfg``'s agent state (``critic.matrix``, ``model.y``, ...),
    indexed as ``first_nonfinite`` counts them. Traces ``init`` only: nothing is compiled."""
    env, _ = envs.make(cfg["env.name"])
    agent = agents.make(config.static_settings(cfg), env)
    hp = jax.tree.map(lambda x: x[0], batch_hp(cfg, 1))
    state = jax.eval_shape(agent.init, jax.random.PRNGKey(0), hp)
    return [".".join(_key_name(k) for k in path) for path, _ in _float_leaves(state)]


def _key_name(key) -> str:
    for field in ("name", "key", "idx"):  # GetAttrKey, DictKey, SequenceKey
        if hasattr(key, field):
            return str(getattr(key, field))
    return str(key)


def build(
    static: dict[str, Any],
    on_trial: Callable[[Any, Any], None] | None = None,
    devices: int = 1,
) -> Program:
    """Build the jitted program for ``static`` settings. ``on_trial(done, total)`` is called on the
    host with the trials done and to do (for progress): ``run_batch`` then runs the trials in
    segments (``segment_trials``), one dispatch each, and reports after each segment. None of the
    programs holds a host callback, so all of them can be kept compiled (JAX's cache and the
    store of compiled programs keep no program with a callback).

    Runs are computed in micro-batches of ``static["micro_batch"]`` runs (0: all of a device's
    runs at once), one after another with ``lax.map``. XLA:CPU fuses and orders some operations
    differently for different batch shapes (fused multiply-adds inside a fusion, the order of
    short sums and dots: measured), and a learning run amplifies rounding; with a fixed
    micro-batch every run is computed by the same code whatever else runs beside it, so a seed
    gives the same numbers alone, in a batch of 20, in a sweep or on several devices (measured
    bitwise; see the README). The number of runs must be a multiple of the micro-batch and the
    devices (``run_batch`` pads).

    With ``devices`` > 1 the run axis is split into that many equal shares and each device runs
    the same single-device program on its share (``run_batch``); runs are independent, so no
    collective is needed. (A ``shard_map`` over a device mesh computes the same, but XLA:CPU
    compiles its two-partition program with different rounding, so results would depend on the
    device count; measured.)
    """

    env, _ = envs.make(static["env.name"])
    agent = agents.make(static, env)
    trials = static["trials"]
    micro = static["micro_batch"]
    trial = jax.vmap(loop.with_greedy_test(env, agent, static), in_axes=(0, 0, None, 0))

    def begin(seeds, hp):
        """The runs' initial agent states and their trial keys, (trials, R, key) ."""
        keys = loop.run_keys(seeds)
        k_init, k_trials = jnp.moveaxis(jax.vmap(lambda k: jax.random.split(k, 2))(keys), 1, 0)
        state = jax.vmap(agent.init)(k_init, hp)
        trial_keys = jnp.moveaxis(jax.vmap(lambda k: jax.random.split(k, trials))(k_trials), 1, 0)
        return state, trial_keys

    def trials_of(state, indices, trial_keys, hp):
        """Trials ``indices`` (scanned) with their keys, from agent ``state``."""

        def body(state, xs):
            i, keys = xs
            state, outs = trial(state, keys, i, hp)
            return state, (*outs, first_nonfinite(state))

        state, outs = jax.lax.scan(body, state, (indices, trial_keys))
        returns, terminated, greedy, nonfinite = (None if x is None else x.T for x in outs)
        return returns, terminated, greedy, nonfinite, state

    def batch(seeds, hp, group):
        del group
        state, trial_keys = begin(seeds, hp)
        return trials_of(state, jnp.arange(trials), trial_keys, hp)

    def program(seeds, hp):
        return loop.in_micro_batches(batch, micro, seeds, hp)

    def start(seeds, hp):
        def one(seeds, hp, group):
            state, trial_keys = begin(seeds, hp)
            return state, jnp.moveaxis(trial_keys, 0, 1)  # run axis first, for the shares

        return loop.in_micro_batches(one, micro, seeds, hp)

    per_segment = segment_trials(trials)  # read once: the segment program and its dispatches agree

    def segment(state, trial_keys, hp, first):
        def one(state, trial_keys, hp, group):
            keys = jax.lax.dynamic_slice_in_dim(trial_keys, first, per_segment, axis=1)
            indices = first + jnp.arange(per_segment)
            return trials_of(state, indices, jnp.moveaxis(keys, 1, 0), hp)

        return loop.in_micro_batches(one, micro, state, trial_keys, hp)

    # This process's own devices: under the multi-process runtime (vgbp_jax.distributed)
    # ``jax.devices()`` also lists the other processes' devices, which it cannot run on.
    chosen = tuple(jax.local_devices()[:devices]) if devices > 1 else ()
    return Program(
        static,
        env,
        agent,
        jax.jit(program),
        chosen,
        jax.jit(start),
        jax.jit(segment),
        on_trial,
        per_segment,
    )


PROGRESS_REPORTS = 20  # about how many progress reports a run gives


def segment_trials(trials: int) -> int:
    """Trials per segment of a run with progress reports: the largest divisor of ``trials`` no
    larger than trials / PROGRESS_REPORTS (1 for short runs), so every segment has one shape and
    is one compiled program."""
    most = max(1, trials // PROGRESS_REPORTS)
    return max(d for d in range(1, most + 1) if trials % d == 0)


def ceil_div(a: int, b: int) -> int:
    return -(-a // b)


def round_up(n: int, multiple: int) -> int:
    """The smallest multiple of ``multiple`` that is at least ``n``."""
    return ceil_div(n, multiple) * multiple


def call_unit(devices: int, micro_batch: int) -> int:
    """The fewest runs of one call: a micro-batch on every device (a run without micro-batches)."""
    return devices * max(micro_batch, 1)


@dataclasses.dataclass(frozen=True)
class Layout:
    """How one program's runs go (see the module's words): chunks of ``runs`` runs, one call each,
    every chunk padded to ``padded`` runs (whole micro-batches on every device), cut into one
    share of ``share`` runs per device."""

    devices: int
    micro_batch: int  # 0: a share is computed at once
    runs: int  # runs per chunk, a multiple of the devices

    @property
    def unit(self) -> int:
        return call_unit(self.devices, self.micro_batch)

    @property
    def padded(self) -> int:
        """The runs of one call: ``runs`` padded to whole micro-batches on every device."""
        return round_up(self.runs, self.unit)

    @property
    def share(self) -> int:
        """The runs of one device in one call."""
        return self.padded // self.devices

    def chunks(self, n: int) -> int:
        """How many chunks ``n`` runs make."""
        return ceil_div(n, self.runs)

    @classmethod
    def one_chunk(cls, prog: Program, n: int) -> Layout:
        """``n`` runs as one chunk of ``prog`` (``run``, a plain ``run_batch``)."""
        return cls(prog.device_count, prog.micro_batch, round_up(n, prog.device_count))

    @classmethod
    def of_run(cls, prog: Program, cfg: dict[str, Any], memory_gb: float) -> Layout:
        """The seeds of ``vgbp run``: all in one chunk whenever they fit in ``memory_gb`` (the
        paper's 20 do), else as few chunks as fit, of equal sizes in whole units (little
        padding)."""
        unit = call_unit(prog.device_count, prog.micro_batch)
        runs = cfg["seeds"]
        # No more seeds than one unit (the paper's 20 on two cores) need no estimate, which
        # traces the agent (0.14 s).
        if runs > unit:
            most = max(unit, budget_runs(prog, cfg, memory_gb) // unit * unit)
            runs = min(runs, round_up(ceil_div(runs, ceil_div(runs, most)), unit))
        return cls(prog.device_count, prog.micro_batch, round_up(runs, prog.device_count))

    @classmethod
    def of_sweep(
        cls,
        prog: Program,
        cfg: dict[str, Any],
        runs: int,
        memory_gb: float,
        micro_batches: int | None = None,
    ) -> Layout:
        """The ``runs`` of one program of a sweep: chunks as large as ``memory_gb`` holds, and
        with micro-batches at most ``micro_batches`` of them per device."""
        runs = min(runs, budget_runs(prog, cfg, memory_gb))
        if micro_batches and prog.micro_batch:
            runs = min(runs, micro_batches * call_unit(prog.device_count, prog.micro_batch))
        return cls(prog.device_count, prog.micro_batch, round_up(runs, prog.device_count))


class Evaluation(NamedTuple):
    """The learned greedy policies of a run, for policy maps and trajectories (Fig. 2, 3, 6).

    ``policy``: the greedy action over a grid of the first two state components (only for
    environments with a two-dimensional state); ``states``/``actions``/``rewards``: a trial of the
    greedy policy (no exploration, no learning) from each of the environment's start states (the
    pendulum has one, the manipulator four), inert after a terminal state."""

    policy: np.ndarray | None  # (runs, n0, n1, action_dim)
    grid: tuple[np.ndarray, np.ndarray] | None
    states: np.ndarray  # (runs, starts, steps + 1, state_dim)
    actions: np.ndarray  # (runs, starts, steps, action_dim)
    rewards: np.ndarray  # (runs, starts, steps)


POLICY_GRID = 61  # points per axis of a policy map


def evaluate(
    prog: Program, state: Any, hp: Any, layout: Layout | None = None, cache: dict | None = None
) -> Evaluation:
    """Greedy policy map and greedy trajectories of every run's agent ``state``. ``layout``: as
    for ``run_batch``; ``cache``: a dict that keeps the compiled evaluation for later calls with
    the same shapes (the chunks of a ``RunPlan``: one compilation even without the store)."""
    env, agent, steps = prog.env, prog.agent, prog.steps
    starts = getattr(env, "start_states", 1)

    rollout = loop.make_rollout(env, agent, steps)

    bounds = getattr(env, "map_bounds", None)
    grid = None
    # A map only of a greedy policy that is a function of the state alone: the planner's carries
    # its warm start along a trial (``greedy_step``); started cold at every grid point it is not
    # the policy the agent follows, and it cost a third of the planner's run.
    if bounds is not None and agent.greedy_step is None:
        grid = tuple(np.linspace(lo, hi, POLICY_GRID) for lo, hi in bounds)

    def policy_map(agent_state, hp):
        mesh = jnp.stack(jnp.meshgrid(*grid, indexing="ij"), -1).astype(hp["gamma"].dtype)
        flat = mesh.reshape(-1, 2)
        acts = jax.lax.map(lambda s: agent.greedy(agent_state, s, hp), flat, batch_size=512)
        return acts.reshape(POLICY_GRID, POLICY_GRID, -1)

    def evaluate_batch(state, hp, group):
        del group
        each_start = jax.vmap(rollout, in_axes=(None, None, 0, 0))
        index = jnp.arange(starts)
        s, a, r = jax.vmap(each_start, in_axes=(0, 0, None, None))(
            state, hp, index, loop.start_keys(starts)
        )
        pol = jax.vmap(policy_map)(state, hp) if grid is not None else None
        return pol, s, a, r

    def fn(state, hp):
        return loop.in_micro_batches(evaluate_batch, prog.micro_batch, state, hp)

    # In the run's micro-batches and split over its devices like the run itself (the policy maps
    # are 3,721 k-NN queries a run), so a seed's evaluation does not depend on what runs beside it
    # or on the device count; padding runs are dropped again.
    n = len(jax.tree.leaves(hp)[0])
    shares = _shares(prog, layout or Layout.one_chunk(prog, n), (state, hp))
    # No host callback inside, so it is kept in the store.
    recipe = program_recipe("evaluate", prog.static)
    shapes = str(jax.tree.map(lambda x: (x.shape, x.dtype), shares))
    if cache is None or cache.get("shapes") != shapes:
        compiled = _compile_each(jax.jit(fn), shares, recipe)
        if cache is not None:
            cache.update(shapes=shapes, compiled=compiled)
    else:
        compiled = cache["compiled"]
    pol, s, a, r = (None if o is None else o[:n] for o in _gather(_execute(compiled, shares)))
    return Evaluation(pol, grid, s, a, r)


def available_devices() -> int:
    """The devices this process can run on (one process's share under the multi-process
    runtime)."""
    return len(jax.local_devices())


def wait(x: jax.Array, poll: float = 0.05) -> None:
    """Wait for an asynchronously dispatched result, polling, so that Ctrl-C (KeyboardInterrupt)
    reaches Python while XLA computes: a blocking wait in C++ would swallow it until the end."""
    while not x.is_ready():
        time.sleep(poll)


def resolve_devices(cfg: dict[str, Any]) -> int:
    """The number of devices a run uses: ``devices``, or for 0 (auto) every available device, but
    no more than there are micro-batches of seeds, and one where several would hang in LAPACK
    (``config.lapack_batch_limit``; asked for explicitly, that is a ConfigError, as a smallest
    call that cannot fit in memory is: ``check_memory``). ``seeds`` is the number of runs (a
    sweep passes all of a program's). On a CPU-only machine the CLI makes one host device per
    core."""
    devices = _devices(cfg)
    check_memory(cfg, devices)
    return devices


def _devices(cfg: dict[str, Any]) -> int:
    if cfg["devices"] == 0 and cfg.get("critic.solver") == "solve":
        return 1  # see config._check_consistency: this solver must not run on several devices
    want = cfg["devices"] or available_devices()
    if want > available_devices():
        raise config.ConfigError(
            f"devices: {want} requested but only {available_devices()} available"
        )
    micro = cfg["micro_batch"]
    if not cfg["devices"]:  # auto: no more devices than there are micro-batches
        want = max(1, min(want, ceil_div(cfg["seeds"], micro or 1)))
    limit = config.lapack_batch_limit(cfg)
    together = micro or ceil_div(cfg["seeds"], want)  # runs computed at once on a device
    if want > 1 and limit is not None and together > limit:  # see config.LAPACK_TASK_FLOPS
        if cfg["devices"]:
            raise config.ConfigError(config.lapack_problem(cfg, together, limit))
        return 1
    return want


def state_floats_at_least(cfg: dict[str, Any]) -> int:
    """A lower bound of the numbers in one run's agent state, from its largest parts: the LLR
    memories (N samples of inputs and outputs) and the LSTD critic's p x p matrix."""
    env = envs.REGISTRY[cfg["env.name"]]
    d, a = env.state_dim, env.action_dim
    sizes = {"model": d + a + d, "critic": d + 1, "actor": d + a}  # inputs + outputs a sample
    floats = sum(cfg[f"{k}.memory"] * n for k, n in sizes.items() if f"{k}.memory" in cfg)
    if "critic.solver" in cfg:
        floats += math.prod(cfg["critic.rbf.counts"]) ** 2
    return floats


def physical_memory() -> int:
    """The machine's memory in bytes."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check_memory(cfg: dict[str, Any], devices: int) -> None:
    """Refuse a run whose smallest call cannot fit in the machine: every device computes at least
    one micro-batch (padded: 2 seeds with micro_batch = 1000000 are a million runs), whatever the
    memory budget (which only cuts larger batches into chunks of such units)."""
    unit = call_unit(devices, cfg["micro_batch"])
    itemsize = np.dtype(jnp.result_type(float)).itemsize
    need = unit * MEMORY_FACTOR * state_floats_at_least(cfg) * itemsize
    if need > physical_memory():
        raise config.ConfigError(
            f"micro_batch={cfg['micro_batch']} on {devices} device(s): {unit} runs at once "
            f"need at least {need / 2**30:.1f} GB, more than this machine's "
            f"{physical_memory() / 2**30:.1f} GB; lower micro_batch or the memories"
        )


def batch_hp(cfg: dict[str, Any], n_runs: int, dtype=None) -> dict:
    """The traced hyperparameters of ``cfg``, broadcast over ``n_runs`` runs."""
    hp = config.traced_part(cfg, dtype)
    hp["env"] = config.env_params(cfg, dtype)
    # Real copies, not zero-stride broadcast views: the program ran 25% slower on device arrays
    # made from views (measured).
    return jax.tree.map(lambda x: np.tile(x, (n_runs,) + (1,) * np.ndim(x)), hp)


DEFAULT_MEMORY_GB = 4.0  # what one call of a program may hold: a chunk of runs (run, sweep)
# A run's peak memory in the compiled program, as a multiple of its carried state: the state is
# held as the scan's carry and its update, and the per-trial trajectory, features and Woodbury
# temporaries come on top (measured on the LSTD pendulum run: about 3x; 4x leaves a margin).
MEMORY_FACTOR = 4.0


def budget_runs(prog: Program, cfg: dict[str, Any], memory_gb: float) -> int:
    """How many runs one call of ``prog`` may hold within the memory budget (at least one)."""
    hp = batch_hp(cfg, 1)
    state = jax.eval_shape(
        lambda key, hp: prog.agent.init(key, hp),
        jax.random.PRNGKey(0),
        jax.tree.map(lambda x: x[0], hp),
    )
    per_run = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state))
    return max(1, int(memory_gb * 2**30 / (MEMORY_FACTOR * max(per_run, 1))))


@dataclasses.dataclass
class RunResult:
    returns: np.ndarray  # (seeds, trials)
    terminated: np.ndarray  # (seeds, trials): the trial ended early, in a terminal state
    seeds: np.ndarray
    final_state: Any  # the agents' states after the last trial: NumPy, leading seed axis
    hp: Any  # the traced hyperparameters of each seed (NumPy, leading seed axis)
    compile_seconds: float
    run_seconds: float
    program: Program
    greedy_returns: np.ndarray | None = None  # (seeds, trials), with ``greedy_test``
    # (seeds, trials): after each trial, the index of the first part of the agent state
    # (``state_parts``) holding a NaN or an infinity, -1 where all of it is finite
    nonfinite: np.ndarray | None = None

    @property
    def seed_steps_per_second(self) -> float:
        return self.returns.size * self.program.steps / self.run_seconds


def _take(tree, rows):
    """The rows ``rows`` (a slice or indices) of every leaf of ``tree``."""
    return jax.tree.map(lambda x: x[rows], tree)


def program_recipe(kind: str, static: dict[str, Any]) -> str:
    """What built program ``kind`` ("run", "run-start", "run-chunk": a segment, or "evaluate")
    from ``static`` settings, for the store of compiled programs (``executables``)."""
    return json.dumps({"program": kind, "static": static}, sort_keys=True, default=str)


def _compile_each(fn: Callable, shares: list, recipe: str | None = None) -> list:
    """One executable of the jitted ``fn`` per device share, from the store of compiled programs
    when it has it (``recipe``: see ``executables.compile_all``)."""
    return executables.compile_all(fn, shares, recipe)


def _shares(prog: Program, layout: Layout, args: Any) -> list:
    """``args`` (pytrees with a leading run axis: a chunk's runs) padded with copies of the last
    run to ``layout.padded`` runs, cut into one share per device and put there (the default device
    for a program on no chosen devices)."""
    n = len(jax.tree.leaves(args)[0])
    if n > layout.runs:
        raise ValueError(f"{n} runs in a chunk of at most {layout.runs}")
    if layout.padded > n:
        copies = layout.padded - n
        args = jax.tree.map(
            lambda x: np.concatenate([x, np.repeat(np.asarray(x)[-1:], copies, axis=0)]), args
        )
    size = layout.share
    shares = [_take(args, slice(i * size, (i + 1) * size)) for i in range(layout.devices)]
    # Put on the devices here, in the caller's thread, not in the dispatch threads of _execute:
    # JAX's settings made with context managers (``jax.enable_x64``) hold for their thread only,
    # and a float64 input converted in a thread without them became float32 (an argument type
    # error; found by the x64 test).
    targets = prog.devices or (None,)
    return [jax.device_put(share, d) for share, d in zip(shares, targets, strict=True)]


def _execute(compiled: list, shares: list) -> list:
    """Dispatch every device's share at once (``compiled``: one executable per share), then wait
    for all of them.

    Each dispatch runs in a thread of its own, for programs with a host callback (the project
    builds none since the progress bar went between segments; a ``jax.debug.print`` while
    debugging is one): such a program returns from its dispatch only once it has run, so
    dispatched one after the other, two devices ran one after the other (measured: 4.7 s against
    2.4 s for 20 seeds x 50 trials), and the main thread, blocked inside the call, heard Ctrl-C
    only at the end. It polls instead."""
    pool = concurrent.futures.ThreadPoolExecutor(len(compiled))
    try:
        futures = [pool.submit(exe, *share) for exe, share in zip(compiled, shares, strict=True)]
        while not all(f.done() for f in futures):
            time.sleep(0.05)
        outs = [f.result() for f in futures]
    finally:
        pool.shutdown(wait=False)  # after Ctrl-C the caller leaves without waiting for the run
    for out in outs:
        for leaf in jax.tree.leaves(out):
            wait(leaf)
    return outs


SEGMENTS_AHEAD = 2  # segments dispatched beyond the one being waited for


def _run_in_segments(prog: Program, shares: list, on_compiled, compiled) -> tuple:
    """``prog.fn``'s computation as ``prog.start`` and then ``prog.segment`` for each segment of
    trials, so that ``prog.on_trial`` can report progress between segments. Each segment's trials
    are computed by the same trial code from the same state and keys as in ``prog.fn`` (the
    results are the same, bitwise: tested). Segments are dispatched asynchronously (none of these
    programs has a host callback), a few ahead of the one the main thread waits for: the devices
    never wait for the host, and the main thread only polls, so Ctrl-C is heard at once (a
    dispatch far ahead blocks inside XLA once its queue of launches is full). Returns (the
    compiled programs, the time the run started, the outputs)."""
    trials, per_segment = prog.trials, prog.segment_trials
    devices = [executables.device_of(share) for share in shares]

    def firsts(k: int) -> list:  # the first trial of segment k, on each device
        return [jax.device_put(np.int32(k * per_segment), d) for d in devices]

    begun = None
    if compiled is None:
        starts = _compile_each(prog.start, shares, program_recipe("run-start", prog.static))
        begun = _execute(starts, shares)  # the segment program is lowered for these states
        args = [(*b, share[1], f) for b, share, f in zip(begun, shares, firsts(0), strict=True)]
        # "run-chunk" and "progress_chunk": the store's names of the segment program (kept, so
        # that the programs compiled by earlier versions are still found)
        recipe = program_recipe("run-chunk", {**prog.static, "progress_chunk": per_segment})
        compiled = (starts, _compile_each(prog.segment, args, recipe))
    starts, segments = compiled
    if on_compiled is not None:
        on_compiled()
    t1 = time.perf_counter()
    if begun is None:
        begun = _execute(starts, shares)
    states, keys = [b[0] for b in begun], [b[1] for b in begun]
    pieces: list = []  # per segment: per device (returns, terminated, greedy-test returns or
    #                    None, nonfinite)
    reported = 0  # segments whose results have arrived

    def report_until(done_segments: int) -> None:
        nonlocal reported
        while reported < done_segments:
            for leaf in jax.tree.leaves(pieces[reported]):
                wait(leaf)
            reported += 1
            prog.on_trial(reported * per_segment, trials)

    for k in range(trials // per_segment):
        report_until(k - SEGMENTS_AHEAD)
        outs = [
            exe(state, key, share[1], f)
            for exe, state, key, share, f in zip(
                segments, states, keys, shares, firsts(k), strict=True
            )
        ]
        states = [out[-1] for out in outs]
        pieces.append([out[:-1] for out in outs])
    report_until(len(pieces))

    def joined(d: int, i: int):  # output i of device d, its segments joined along the trials
        per_piece = [p[d][i] for p in pieces]
        if per_piece[0] is None:
            return None
        return np.concatenate([np.asarray(x) for x in per_piece], axis=1)

    outs = [
        (*(joined(d, i) for i in range(4)), jax.tree.map(np.asarray, states[d]))
        for d in range(len(shares))
    ]
    return compiled, t1, outs


def _gather(outs: list) -> Any:
    """The devices' outputs concatenated along the run axis, on the host as NumPy."""
    return jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *outs)


def stack_hp(trees: list[dict]) -> dict:
    """Concatenate batched hyperparameter trees along the run axis (points of a sweep)."""
    return jax.tree.map(lambda *xs: np.concatenate(xs), *trees)


def run(
    cfg: dict[str, Any],
    on_trial: Callable[[int, int], None] | None = None,
    on_compiled: Callable[[], None] | None = None,
) -> RunResult:
    """Run every seed of a validated configuration as one chunk (``plan`` cuts them into chunks
    that fit a memory budget, as ``vgbp run`` does).

    ``on_trial(done, trials)`` is called on the host as the trials of every run progress (the run
    then goes in segments of trials, see ``run_batch``), ``on_compiled()`` once compilation is
    done and the run starts.
    ``cfg["devices"]`` devices share the seeds (0: as many as are available and useful).
    """
    static = config.static_settings(cfg)
    seeds = np.arange(cfg["seed"], cfg["seed"] + cfg["seeds"])
    prog = build(static, on_trial, resolve_devices(cfg))
    return run_batch(prog, seeds, batch_hp(cfg, len(seeds)), on_compiled)[0]


def run_chunks(
    prog: Program,
    layout: Layout,
    seeds: np.ndarray,
    hp: dict,
    chunks: Iterable,
    on_compiled: Callable[[], None] | None = None,
) -> Iterator[RunResult]:
    """The chunk loop of ``vgbp run`` (``RunPlan``) and ``vgbp sweep``: each of ``chunks`` (the
    rows of ``seeds`` and ``hp`` of one chunk) run by one call of ``prog``, one after another, as
    a ``RunResult``. The first chunk compiles the program (or loads it: ``on_compiled()`` then),
    the others reuse it: ``layout`` pads every chunk to one shape."""
    compiled = None
    for rows in chunks:
        res, compiled = run_batch(
            prog,
            seeds[rows],
            _take(hp, rows),
            on_compiled if compiled is None else None,
            compiled,
            layout,
        )
        yield res


@dataclasses.dataclass
class RunPlan:
    """The seeds of one configuration in chunks that fit a memory budget (``plan``).

    Iterating over ``results()`` runs the chunks one after another, each a ``RunResult``, in seed
    order; the chunks share one compiled program (the last one is padded: ``layout``), and a
    seed's numbers do not depend on its chunk (with micro-batches; ``micro_batch = 0`` computes
    every chunk as one batch, whose rounding depends on its size, see ``build``). The progress
    callback of ``plan`` counts the trials of all chunks: (trials done, trials x chunks)."""

    prog: Program
    seeds: np.ndarray
    hp: dict
    layout: Layout
    chunk: int = 0  # the chunk being run (for the progress callback)
    _evaluation: dict = dataclasses.field(default_factory=dict)  # its compiled program

    def evaluate(self, res: RunResult) -> Evaluation:
        """``evaluate`` of one chunk's result, padded as the chunks are: one program for all."""
        return evaluate(res.program, res.final_state, res.hp, self.layout, self._evaluation)

    @property
    def chunks(self) -> int:
        return self.layout.chunks(len(self.seeds))

    def results(self, on_compiled: Callable[[], None] | None = None) -> Iterator[RunResult]:
        return run_chunks(self.prog, self.layout, self.seeds, self.hp, self._rows(), on_compiled)

    def _rows(self) -> Iterator[slice]:
        """The rows of each chunk, noting which chunk runs (for the progress callback)."""
        for c in range(self.chunks):
            self.chunk = c
            yield slice(c * self.layout.runs, (c + 1) * self.layout.runs)


def plan(
    cfg: dict[str, Any],
    on_trial: Callable[[int, int], None] | None = None,
    memory_gb: float = DEFAULT_MEMORY_GB,
) -> RunPlan:
    """``run`` for any number of seeds: the runs in chunks of at most what ``memory_gb`` holds
    (``Layout.of_run``; every seed in one chunk whenever they fit, as the paper's 20 do)."""
    static = config.static_settings(cfg)
    seeds = np.arange(cfg["seed"], cfg["seed"] + cfg["seeds"])
    runs = None  # the plan, made below; the program's callback sees its chunks

    def report(done: int, total: int) -> None:
        on_trial(runs.chunk * total + done, runs.chunks * total)

    prog = build(static, report if on_trial is not None else None, resolve_devices(cfg))
    runs = RunPlan(prog, seeds, batch_hp(cfg, len(seeds)), Layout.of_run(prog, cfg, memory_gb))
    return runs


def join_runs(parts: list[RunResult]) -> RunResult:
    """The chunks of a ``RunPlan`` as one result: returns, settings and final agent states
    concatenated in seed order (the states None if a chunk's were dropped), the run seconds
    added up, the compilation that of the first chunk."""
    if len(parts) == 1:
        return parts[0]
    cat = lambda *xs: np.concatenate(xs)  # noqa: E731
    greedy = None if parts[0].greedy_returns is None else cat(*(p.greedy_returns for p in parts))
    kept = all(p.final_state is not None for p in parts)
    return RunResult(
        cat(*(p.returns for p in parts)),
        cat(*(p.terminated for p in parts)),
        cat(*(p.seeds for p in parts)),
        jax.tree.map(cat, *(p.final_state for p in parts)) if kept else None,
        jax.tree.map(cat, *(p.hp for p in parts)),
        parts[0].compile_seconds,
        sum(p.run_seconds for p in parts),
        parts[0].program,
        greedy,
        cat(*(p.nonfinite for p in parts)),
    )


def join_evaluations(parts: list[Evaluation]) -> Evaluation:
    """The evaluations of consecutive chunks of runs as one, in run order."""
    if len(parts) == 1:
        return parts[0]
    cat = lambda xs: None if xs[0] is None else np.concatenate(xs)  # noqa: E731
    return Evaluation(
        cat([e.policy for e in parts]),
        parts[0].grid,
        cat([e.states for e in parts]),
        cat([e.actions for e in parts]),
        cat([e.rewards for e in parts]),
    )


def run_batch(
    prog: Program,
    seeds: np.ndarray,
    hp: dict,
    on_compiled: Callable[[], None] | None = None,
    compiled: Any = None,
    layout: Layout | None = None,
) -> tuple[RunResult, Any]:
    """Run ``prog`` on one chunk: seed indices (R,) and hyperparameters with a leading run axis
    of R. Returns the result and the compiled executables, which a later call with the same
    shapes can pass back as ``compiled`` to skip compiling.

    Without ``prog.on_trial`` the whole run is one program per device (``prog.fn``). With it, the
    run is ``prog.start`` and then ``prog.segment`` for each segment of ``prog.segment_trials``
    trials, with a report after each (``_run_in_segments``): the same numbers, bitwise.

    The runs are padded with copies of the last run to ``layout.padded`` runs (default: the R
    runs as one chunk, ``Layout.one_chunk``), so that every chunk of a layout has one shape; the
    copies' results are dropped. Each run depends on its own key and settings only, so padding
    changes nothing else.
    """
    seeds = np.asarray(seeds).astype(np.uint32)
    n = len(seeds)
    shares = _shares(prog, layout or Layout.one_chunk(prog, n), (seeds, hp))
    t0 = time.perf_counter()
    if prog.on_trial is None:
        if compiled is None:
            compiled = _compile_each(prog.fn, shares, program_recipe("run", prog.static))
        if on_compiled is not None:
            on_compiled()
        t1 = time.perf_counter()
        outs = _execute(compiled, shares)
    else:
        compiled, t1, outs = _run_in_segments(prog, shares, on_compiled, compiled)
    t2 = time.perf_counter()
    # The results and final agent states on the host, without the padding runs: plain NumPy
    # pytrees whatever devices the run used.
    returns, terminated, greedy, nonfinite, state = jax.tree.map(lambda x: x[:n], _gather(outs))
    hp = jax.tree.map(lambda x: np.asarray(x)[:n], hp)
    result = RunResult(
        returns, terminated, seeds, state, hp, t1 - t0, t2 - t1, prog, greedy, nonfinite
    )
    return result, compiled


class _ZeroAction(NamedTuple):
    """A stand-in agent whose greedy action is zero, for ``passive_returns``."""

    action_dim: int
    greedy_step = None  # it carries nothing from step to step

    def greedy(self, agent_state, obs, hp):
        del agent_state, hp
        return jnp.zeros(self.action_dim, obs.dtype)


def passive_returns(cfgs: list[dict[str, Any]]) -> list[float]:
    """Each configuration's passive return R₀: the return (the sum of eq. (41)'s rewards) of the
    zero action held for a whole trial, averaged over the environment's start states, computed
    with the environment and precision the run uses. It is the level a learner starts from, and
    the convergence criterion measures the way from it to the final level
    (``results.convergence_trial``): -4934.8 on the pendulum (hanging still, 100 · 5π²), -50000 on
    the manipulator. Configurations of one environment and trial length share one program, their
    environment parameters (traced settings: a sweep may vary the reward) stacked along a vmapped
    axis, and kept in the store of compiled programs like the run's own."""
    groups: dict[tuple, list[int]] = {}
    for i, cfg in enumerate(cfgs):
        groups.setdefault((cfg["env.name"], cfg["env.steps"]), []).append(i)
    out = [0.0] * len(cfgs)
    for (name, steps), members in groups.items():
        params = [config.env_params(cfgs[i]) for i in members]
        stacked = jax.device_put(jax.tree.map(lambda *xs: np.stack(xs), *params))
        recipe = program_recipe("passive", {"env.name": name, "env.steps": steps})
        (passive,) = _compile_each(_passive_program(name, steps), [(stacked,)], recipe)
        for i, value in zip(members, np.asarray(passive(stacked)), strict=True):
            out[i] = float(value)
    return out


@functools.cache
def _passive_program(name: str, steps: int) -> Callable:
    env, _ = envs.make(name)
    rollout = loop.make_rollout(env, _ZeroAction(env.action_dim), steps)
    n = getattr(env, "start_states", 1)

    def passive(env_p):
        def one(start, key):
            return rollout(None, {"env": env_p}, start, key)[2]

        rewards = jax.vmap(one)(jnp.arange(n), loop.start_keys(n))
        return jnp.mean(jnp.sum(rewards, axis=-1))

    return jax.jit(jax.vmap(passive))
