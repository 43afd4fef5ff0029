"""The generic experiment loop, built as one jitted program.

A run (one seed of one configuration) is ``trials`` trials of ``env.steps`` steps. The program scans
over trials; inside each trial it vmaps one trial over the run axis (every seed, and later every
sweep point), and a trial scans over steps. ``vmap(scan)`` and ``scan(vmap)`` are the same
computation, but with the run axis inside, the trials of the whole batch can be cut into chunks,
one dispatch each, so that a run reports its progress between them (``run_batch``).

Randomness: run ``seed`` gets the key ``fold_in(PRNGKey(0), seed)``; everything it draws derives
from that key alone, whatever else runs beside it, and it is computed by the same code whatever
else runs beside it (fixed micro-batches, one single-device program per device: see ``build``),
so its numbers are bitwise the same alone, in a batch, in a sweep or on several devices.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import json
import math
import os
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vgbp_jax import agents, config, envs, executables
from vgbp_jax.agents.base import Agent, Transition

ROOT_SEED = 0


def run_keys(seeds) -> jax.Array:
    """One PRNG key per seed index; depends on the index only."""
    root = jax.random.PRNGKey(ROOT_SEED)
    return jax.vmap(lambda s: jax.random.fold_in(root, s))(jnp.asarray(seeds, jnp.uint32))


def make_trial(env, agent: Agent, steps: int) -> Callable:
    """One trial of one run: reset, ``steps`` interactions, the agent's end-of-trial update.

    Returns (agent_state, (return, terminated)): the undiscounted sum of rewards of the trial and
    whether it ended early in a terminal state.
    """

    def trial(agent_state, key, index, hp):
        """Trial number ``index`` (0-based; an environment may start each trial elsewhere)."""
        env_p = hp["env"]
        k_reset, k_draw, k_env = jax.random.split(key, 3)
        # All of the trial's random numbers up front (see agents/base.py): draw t is used by the
        # action of step t and by the update after step t - 1.
        noise = jax.vmap(agent.draw, in_axes=(0, None))(jax.random.split(k_draw, steps + 1), hp)
        first = jax.tree.map(lambda x: x[0], noise)
        later = jax.tree.map(lambda x: x[1:], noise)
        obs, env_state = env.reset(k_reset, env_p, index)
        action, agent_state = agent.act(agent_state, obs, first, jnp.int32(0), hp)
        alive = jnp.ones((), obs.dtype)  # 0 once the trial has reached a terminal state

        def step(carry, xs):
            agent_state, env_state, obs, action, alive = carry
            k, k_step, noise = xs
            obs_next, env_state, r, _, info = env.step(k_step, env_state, action, env_p)
            terminal = info.get("terminal", jnp.zeros((), bool)).astype(obs.dtype)
            applied = jnp.clip(action, -env_p.a_max, env_p.a_max)
            tr = Transition(obs, applied, r * alive, obs_next, terminal, alive)
            agent_state = agent.observe(agent_state, tr, noise, hp)
            action, agent_state = agent.act(agent_state, obs_next, noise, k + 1, hp)
            alive = alive * (1.0 - terminal)
            return (agent_state, env_state, obs_next, action, alive), tr

        xs = (jnp.arange(steps, dtype=jnp.int32), jax.random.split(k_env, steps), later)
        carry = (agent_state, env_state, obs, action, alive)
        (agent_state, *_), traj = jax.lax.scan(step, carry, xs)
        agent_state = agent.end_of_trial(agent_state, traj, hp)
        return agent_state, (jnp.sum(traj.r), jnp.max(traj.terminal * traj.mask) > 0)

    return trial


# The seed of the greedy evaluations' start states, apart from the runs' keys (ROOT_SEED); the
# rejax baselines (vgbp_jax.deeprl) use it too, so every method is evaluated from the same random
# starts of a gymnax system.
START_SEED = 2**31 - 1


def start_keys(n: int) -> jax.Array:
    """The reset keys of the ``n`` start states of a greedy evaluation: the same for every seed
    and run, so that an environment with random starts (envs/from_gymnax.py) has a fixed set of
    evaluation starts. The paper's systems ignore them (their starts are fixed)."""
    return jax.random.split(jax.random.key(START_SEED), n)


def make_rollout(env, agent: Agent, steps: int) -> Callable:
    """A trial of ``agent``'s greedy policy (no exploration, no learning) from start state
    ``start``, reset with ``reset_key``: (states (steps + 1, d), actions (steps, n_a), rewards
    (steps,)); inert after a terminal state (the state held, no reward)."""
    key = jax.random.PRNGKey(0)  # the steps' keys: every system here steps deterministically

    def rollout(agent_state, hp, start, reset_key):
        env_p = hp["env"]
        obs, env_state = env.reset(reset_key, env_p, start)

        def policy(memo, obs):
            """The greedy action; ``memo``: what a ``greedy_step`` agent carries (else None)."""
            if agent.greedy_step is None:
                return agent.greedy(agent_state, obs, hp), memo
            return agent.greedy_step(memo, obs, hp)

        def step(carry, _):
            obs, env_state, alive, memo = carry
            a, memo = policy(memo, obs)
            a = jnp.clip(a, -env_p.a_max, env_p.a_max)
            obs_next, env_state_next, r, _, info = env.step(key, env_state, a, env_p)
            terminal = info.get("terminal", jnp.zeros((), bool))
            # after a terminal state the trial is over: hold the state, no reward
            obs_next = jnp.where(alive, obs_next, obs)
            env_state = jax.tree.map(
                lambda new, old: jnp.where(alive, new, old), env_state_next, env_state
            )
            out = (obs_next, jnp.where(alive, a, 0.0), jnp.where(alive, r, 0.0))
            return (obs_next, env_state, alive & ~terminal, memo), out

        memo = None if agent.greedy_step is None else agent_state
        carry = (obs, env_state, jnp.ones((), bool), memo)
        _, (s, a, r) = jax.lax.scan(step, carry, None, length=steps)
        return jnp.concatenate([obs[None], s]), a, r

    return rollout


def with_greedy_test(env, agent: Agent, static: dict[str, Any]) -> Callable:
    """The trial of ``make_trial``; with ``static["greedy_test"]`` followed by a trial of the
    greedy policy just learned, which changes nothing (its return is the third output, else
    None): the learning curve of the policy itself, without the exploration, as [6] and public
    MLAC code report it. It starts from the trial's start state (the paper's systems: the
    manipulator's corner ``index % 4``); an environment with random starts (``test_starts``,
    envs/from_gymnax.py) plays it from that many fixed random starts instead (``start_keys``,
    the same after every trial, for every seed and as the rejax baselines'), and returns their
    mean."""
    learn = make_trial(env, agent, static["env.steps"])
    test = static["greedy_test"]
    rollout = make_rollout(env, agent, static["env.steps"]) if test else None
    starts = getattr(env, "test_starts", 1)

    def greedy_return(agent_state, key, index, hp):
        if starts == 1:  # from the learning trial's start: its reset key (make_trial)
            return jnp.sum(rollout(agent_state, hp, index, jax.random.split(key, 3)[0])[2])
        keys = start_keys(starts)
        rewards = jax.vmap(rollout, in_axes=(None, None, None, 0))(agent_state, hp, index, keys)[2]
        return jnp.mean(jnp.sum(rewards, axis=-1))

    def trial(agent_state, key, index, hp):
        agent_state, (ret, terminated) = learn(agent_state, key, index, hp)
        if not test:
            return agent_state, (ret, terminated, None)
        return agent_state, (ret, terminated, greedy_return(agent_state, key, index, hp))

    return trial


@dataclasses.dataclass(frozen=True)
class Program:
    """A compiled-on-demand batched experiment for one set of static settings."""

    static: dict[str, Any]
    env: Any
    agent: Agent
    fn: Callable  # jitted (seeds[R], hp[R, ...]) -> (returns[R, trials], terminated[R, trials],
    #               greedy-test returns[R, trials] or None, nonfinite[R, trials] (after each
    #               trial, the first non-finite part of the agent state or -1: see
    #               ``first_nonfinite``), final agent states), for the runs of one device
    devices: tuple = ()  # the devices that share the runs (empty: the default device)
    # For a run with progress reports, the same computation in pieces (see ``run_batch``):
    start: Callable | None = None  # jitted (seeds, hp) -> (initial agent states, trial keys)
    chunk: Callable | None = None  # jitted (states, trial keys, hp, first) -> (returns[R, c],
    #               terminated[R, c], greedy-test returns or None, nonfinite[R, c], states)
    #               for trials first .. first + c - 1
    on_trial: Callable[[int, int], None] | None = None  # (trials done, trials) after each chunk
    progress_chunk: int = 1  # trials per chunk

    def place(self, tree):
        """Put inputs on the program's first device (the default device if none was chosen)."""
        return tree if not self.devices else jax.device_put(tree, self.devices[0])

    @property
    def trials(self) -> int:
        return self.static["trials"]

    @property
    def steps(self) -> int:
        return self.static["env.steps"]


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


def in_micro_batches(f: Callable, micro: int, *args: Any) -> Any:
    """``f(*args, group)`` over the runs (the leading axis of every leaf of ``args``) in groups of
    ``micro`` runs, one group after another with ``lax.map`` (``micro`` 0, or no more runs than
    that: all at once, group 0). The number of runs must be a multiple of ``micro``."""
    n = jax.tree.leaves(args)[0].shape[0]
    if not micro or n <= micro:
        return f(*args, 0)
    groups = n // micro
    split = lambda x: x.reshape((groups, micro, *x.shape[1:]))  # noqa: E731
    out = jax.lax.map(lambda xs: f(*xs[0], xs[1]), (jax.tree.map(split, args), jnp.arange(groups)))
    return jax.tree.map(lambda x: x.reshape((n, *x.shape[2:])), out)


def build(
    static: dict[str, Any],
    on_trial: Callable[[Any, Any], None] | None = None,
    devices: int = 1,
) -> Program:
    """Build the jitted program for ``static`` settings. ``on_trial(done, total)`` is called on the
    host with the trials done and to do (for progress): ``run_batch`` then runs the trials in
    chunks (``progress_chunk``), one dispatch each, and reports after each chunk. None of the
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
    trial = jax.vmap(with_greedy_test(env, agent, static), in_axes=(0, 0, None, 0))

    def begin(seeds, hp):
        """The runs' initial agent states and their trial keys, (trials, R, key) ."""
        keys = run_keys(seeds)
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
        return in_micro_batches(batch, micro, seeds, hp)

    def start(seeds, hp):
        def one(seeds, hp, group):
            state, trial_keys = begin(seeds, hp)
            return state, jnp.moveaxis(trial_keys, 0, 1)  # run axis first, for the shares

        return in_micro_batches(one, micro, seeds, hp)

    count = progress_chunk(trials)  # read once: the chunk program and its dispatches agree

    def chunk(state, trial_keys, hp, first):
        def one(state, trial_keys, hp, group):
            keys = jax.lax.dynamic_slice_in_dim(trial_keys, first, count, axis=1)
            indices = first + jnp.arange(count)
            return trials_of(state, indices, jnp.moveaxis(keys, 1, 0), hp)

        return in_micro_batches(one, micro, state, trial_keys, hp)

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
        jax.jit(chunk),
        on_trial,
        count,
    )


PROGRESS_REPORTS = 20  # about how many progress reports a run gives


def progress_chunk(trials: int) -> int:
    """Trials per dispatch of a run with progress reports: the largest divisor of ``trials`` no
    larger than trials / PROGRESS_REPORTS (1 for short runs), so every chunk has one shape and
    is one compiled program."""
    most = max(1, trials // PROGRESS_REPORTS)
    return max(d for d in range(1, most + 1) if trials % d == 0)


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
    prog: Program, state: Any, hp: Any, pad_to: int | None = None, cache: dict | None = None
) -> Evaluation:
    """Greedy policy map and greedy trajectories of every run's agent ``state``. ``pad_to``: as
    for ``run_batch``; ``cache``: a dict that keeps the compiled evaluation for later calls with
    the same shapes (the chunks of a ``RunPlan``: one compilation even without the store)."""
    env, agent, steps = prog.env, prog.agent, prog.steps
    starts = getattr(env, "start_states", 1)

    rollout = make_rollout(env, agent, steps)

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
            state, hp, index, start_keys(starts)
        )
        pol = jax.vmap(policy_map)(state, hp) if grid is not None else None
        return pol, s, a, r

    def fn(state, hp):
        return in_micro_batches(evaluate_batch, prog.static["micro_batch"], state, hp)

    # In the run's micro-batches and split over its devices like the run itself (the policy maps
    # are 3,721 k-NN queries a run), so a seed's evaluation does not depend on what runs beside it
    # or on the device count; padding runs are dropped again.
    n = len(jax.tree.leaves(hp)[0])
    parts = _shares(prog, (state, hp), n, pad_to)
    # No host callback inside, so it is kept in the store.
    recipe = program_recipe("evaluate", prog.static)
    shapes = str(jax.tree.map(lambda x: (x.shape, x.dtype), parts))
    if cache is None or cache.get("shapes") != shapes:
        executables_ = _compile_each(jax.jit(fn), parts, recipe)
        if cache is not None:
            cache.update(shapes=shapes, executables=executables_)
    else:
        executables_ = cache["executables"]
    outs = _execute(executables_, parts)
    pol, s, a, r = (None if o is None else o[:n] for o in _gather(outs))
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
        want = max(1, min(want, -(-cfg["seeds"] // (micro or 1))))
    limit = config.lapack_batch_limit(cfg)
    together = micro or -(-cfg["seeds"] // want)  # runs computed at once on a device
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
    unit = devices * max(cfg["micro_batch"], 1)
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


def chunk_runs(prog: Program, cfg: dict[str, Any], memory_gb: float) -> int:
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


def _take(tree, rows: slice):
    return jax.tree.map(lambda x: x[rows], tree)


def program_recipe(kind: str, static: dict[str, Any]) -> str:
    """What built program ``kind`` ("run", "run-start", "run-chunk" or "evaluate") from ``static``
    settings, for the store of compiled programs (``executables``)."""
    return json.dumps({"program": kind, "static": static}, sort_keys=True, default=str)


def _compile_each(fn: Callable, parts: list, recipe: str | None = None) -> list:
    """One executable of the jitted ``fn`` per device share, from the store of compiled programs
    when it has it (``recipe``: see ``executables.compile_all``)."""
    return executables.compile_all(fn, parts, recipe)


def _shares(prog: Program, args: Any, n: int, total: int | None = None) -> list:
    """``args`` (pytrees with a leading run axis of ``n``) padded with copies of the last run to
    ``total`` (default: ``n``) rounded up to a multiple of the devices times the micro-batch,
    split into one equal share per device and put there (the default device for a program on no
    chosen devices)."""
    devices = max(len(prog.devices), 1)
    total = max(n, total or 0)
    total += (-total) % (devices * max(prog.static["micro_batch"], 1))
    if total > n:
        args = jax.tree.map(
            lambda x: np.concatenate([x, np.repeat(np.asarray(x)[-1:], total - n, axis=0)]), args
        )
    share = total // devices
    parts = [_take(args, slice(i * share, (i + 1) * share)) for i in range(devices)]
    # Put on the devices here, in the caller's thread, not in the dispatch threads of _execute:
    # JAX's settings made with context managers (``jax.enable_x64``) hold for their thread only,
    # and a float64 input converted in a thread without them became float32 (an argument type
    # error; found by the x64 test).
    targets = prog.devices or (None,)
    return [jax.device_put(part, d) for part, d in zip(parts, targets, strict=True)]


def _execute(executables: list, parts: list) -> list:
    """Dispatch every device's share at once, then wait for all of them.

    Each dispatch runs in a thread of its own, for programs with a host callback (the project
    builds none since the progress bar went between chunks; a ``jax.debug.print`` while
    debugging is one): such a program returns from its dispatch only once it has run, so
    dispatched one after the other, two devices ran one after the other (measured: 4.7 s against
    2.4 s for 20 seeds x 50 trials), and the main thread, blocked inside the call, heard Ctrl-C
    only at the end. It polls instead."""
    pool = concurrent.futures.ThreadPoolExecutor(len(executables))
    try:
        futures = [pool.submit(exe, *part) for exe, part in zip(executables, parts, strict=True)]
        while not all(f.done() for f in futures):
            time.sleep(0.05)
        outs = [f.result() for f in futures]
    finally:
        pool.shutdown(wait=False)  # after Ctrl-C the caller leaves without waiting for the run
    for out in outs:
        for leaf in jax.tree.leaves(out):
            wait(leaf)
    return outs


CHUNKS_AHEAD = 2  # chunks dispatched beyond the one being waited for


def _run_in_chunks(prog: Program, parts: list, on_compiled, compiled) -> tuple:
    """``prog.fn``'s computation as ``prog.start`` and then ``prog.chunk`` for each chunk of
    trials, so that ``prog.on_trial`` can report progress between chunks. Each chunk's trials are
    computed by the same trial code from the same state and keys as in ``prog.fn`` (the results
    are the same, bitwise: tested). Chunks are dispatched asynchronously (none of these programs
    has a host callback), a few ahead of the one the main thread waits for: the devices never
    wait for the host, and the main thread only polls, so Ctrl-C is heard at once (a dispatch
    far ahead blocks inside XLA once its queue of launches is full). Returns (the compiled
    programs, the time the run started, the outputs)."""
    trials, count = prog.trials, prog.progress_chunk
    devices = [executables.device_of(part) for part in parts]

    def firsts(c: int) -> list:  # the first trial of chunk c, on each device
        return [jax.device_put(np.int32(c * count), d) for d in devices]

    begun = None
    if compiled is None:
        starts = _compile_each(prog.start, parts, program_recipe("run-start", prog.static))
        begun = _execute(starts, parts)  # the chunk program is lowered for these states
        args = [(*b, part[1], f) for b, part, f in zip(begun, parts, firsts(0), strict=True)]
        recipe = program_recipe("run-chunk", {**prog.static, "progress_chunk": count})
        compiled = (starts, _compile_each(prog.chunk, args, recipe))
    starts, chunks = compiled
    if on_compiled is not None:
        on_compiled()
    t1 = time.perf_counter()
    if begun is None:
        begun = _execute(starts, parts)
    states, keys = [b[0] for b in begun], [b[1] for b in begun]
    pieces: list = []  # per chunk: per device (returns, terminated, greedy-test returns or None,
    #                    nonfinite)
    reported = 0  # chunks whose results have arrived

    def report_until(done_chunks: int) -> None:
        nonlocal reported
        while reported < done_chunks:
            for leaf in jax.tree.leaves(pieces[reported]):
                wait(leaf)
            reported += 1
            prog.on_trial(reported * count, trials)

    for c in range(trials // count):
        report_until(c - CHUNKS_AHEAD)
        outs = [
            exe(state, k, part[1], f)
            for exe, state, k, part, f in zip(chunks, states, keys, parts, firsts(c), strict=True)
        ]
        states = [out[-1] for out in outs]
        pieces.append([out[:-1] for out in outs])
    report_until(len(pieces))

    def joined(d: int, i: int):  # output i of device d, its chunks joined along the trials
        per_chunk = [p[d][i] for p in pieces]
        if per_chunk[0] is None:
            return None
        return np.concatenate([np.asarray(x) for x in per_chunk], axis=1)

    outs = [
        (*(joined(d, i) for i in range(4)), jax.tree.map(np.asarray, states[d]))
        for d in range(len(parts))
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
    """Run every seed of a validated configuration as one batch (``plan`` runs them in chunks
    that fit a memory budget, as ``vgbp run`` does).

    ``on_trial(done, trials)`` is called on the host as the trials of every run progress (the run
    then goes in chunks of trials, see ``run_batch``), ``on_compiled()`` once compilation is done
    and the run starts.
    ``cfg["devices"]`` devices share the seeds (0: as many as are available and useful).
    """
    static = config.static_settings(cfg)
    seeds = np.arange(cfg["seed"], cfg["seed"] + cfg["seeds"])
    prog = build(static, on_trial, resolve_devices(cfg))
    return run_batch(prog, seeds, batch_hp(cfg, len(seeds)), on_compiled)[0]


@dataclasses.dataclass
class RunPlan:
    """The seeds of one configuration in chunks of runs that fit a memory budget (``plan``).

    Iterating over ``results()`` runs the chunks one after another, each a ``RunResult``, in seed
    order; the chunks share one compiled program (the last one is padded to ``size`` runs), and a
    seed's numbers do not depend on its chunk (with micro-batches; ``micro_batch = 0`` computes
    every chunk as one batch, whose rounding depends on its size, see ``build``). The progress
    callback of ``plan`` counts the trials of all chunks: (trials done, trials x chunks)."""

    prog: Program
    seeds: np.ndarray
    hp: dict
    size: int  # runs per chunk
    chunk: int = 0  # the chunk being run (for the progress callback)
    _evaluation: dict = dataclasses.field(default_factory=dict)  # its compiled program

    def evaluate(self, res: RunResult) -> Evaluation:
        """``evaluate`` of one chunk's result, padded to the chunk size: one program for all."""
        return evaluate(res.program, res.final_state, res.hp, self.size, self._evaluation)

    @property
    def chunks(self) -> int:
        return -(-len(self.seeds) // self.size)

    def results(self, on_compiled: Callable[[], None] | None = None):
        compiled = None
        for c in range(self.chunks):
            self.chunk = c
            rows = slice(c * self.size, (c + 1) * self.size)
            res, compiled = run_batch(
                self.prog,
                self.seeds[rows],
                _take(self.hp, rows),
                on_compiled if compiled is None else None,
                compiled,
                pad_to=self.size,
            )
            yield res


def plan(
    cfg: dict[str, Any],
    on_trial: Callable[[int, int], None] | None = None,
    memory_gb: float = DEFAULT_MEMORY_GB,
) -> RunPlan:
    """``run`` for any number of seeds: the runs in chunks of at most what ``memory_gb`` holds
    (``chunk_runs``; every seed in one chunk whenever they fit, as the paper's 20 do)."""
    static = config.static_settings(cfg)
    seeds = np.arange(cfg["seed"], cfg["seed"] + cfg["seeds"])
    runs = None  # the plan, made below; the program's callback sees its chunks

    def report(done: int, total: int) -> None:
        on_trial(runs.chunk * total + done, runs.chunks * total)

    devices = resolve_devices(cfg)
    prog = build(static, report if on_trial is not None else None, devices)
    # A chunk is whole micro-batches on every device, at least one each; so no more seeds than
    # one such unit (the paper's 20 on two cores) need no estimate, which traces the agent (0.14 s).
    unit = devices * max(static["micro_batch"], 1)
    size = len(seeds)
    if size > unit:
        most = max(unit, chunk_runs(prog, cfg, memory_gb) // unit * unit)
        chunks = -(-size // most)  # as few chunks as fit, of equal sizes: little padding
        size = min(size, -(-size // chunks // unit) * unit)
    size += (-size) % devices  # equal shares for the devices
    runs = RunPlan(prog, seeds, batch_hp(cfg, len(seeds)), size)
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
    pad_to: int | None = None,
) -> tuple[RunResult, Any]:
    """Run ``prog`` on a batch of runs: seed indices (R,) and hyperparameters with a leading run
    axis of R. Returns the result and the compiled executables, which a later call with the same
    shapes can pass back as ``compiled`` to skip compiling.

    Without ``prog.on_trial`` the whole run is one program per device (``prog.fn``). With it, the
    run is ``prog.start`` and then ``prog.chunk`` for each chunk of ``prog.progress_chunk``
    trials, with a report after each (``_run_in_chunks``): the same numbers, bitwise.

    The run axis is padded with copies of the last run to ``pad_to`` runs (a sweep's chunk size,
    so that every chunk has one shape) and to a multiple of the device count times the
    micro-batch; the copies' results are dropped. Each run depends on its own key and settings
    only, so padding changes nothing else.
    """
    seeds = np.asarray(seeds).astype(np.uint32)
    n = len(seeds)
    parts = _shares(prog, (seeds, hp), n, pad_to)
    t0 = time.perf_counter()
    if prog.on_trial is None:
        if compiled is None:
            compiled = _compile_each(prog.fn, parts, program_recipe("run", prog.static))
        if on_compiled is not None:
            on_compiled()
        t1 = time.perf_counter()
        outs = _execute(compiled, parts)
    else:
        compiled, t1, outs = _run_in_chunks(prog, parts, on_compiled, compiled)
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
    rollout = make_rollout(env, _ZeroAction(env.action_dim), steps)
    n = getattr(env, "start_states", 1)

    def passive(env_p):
        def one(start, key):
            return rollout(None, {"env": env_p}, start, key)[2]

        rewards = jax.vmap(one)(jnp.arange(n), start_keys(n))
        return jnp.mean(jnp.sum(rewards, axis=-1))

    return jax.jit(jax.vmap(passive))
