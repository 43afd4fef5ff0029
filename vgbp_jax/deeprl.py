"""The deep-RL methods a user would pick instead: rejax's SAC, TD3 and PPO as experiments of
``vgbp run``, recorded as the engine records its own methods.

An experiment file with ``algorithm = "rejax-sac"`` (``-td3``, ``-ppo``) names one of rejax's
algorithms; its ``[rejax]`` table sets that algorithm's fields (``learning_rate``, ``num_epochs``,
``hidden_layer_sizes``, ...; ``schema`` lists them, with rejax's own defaults). The algorithms
are rejax's (``rejax.SAC.create(env=..., env_params=...)`` and its ``train``); this module adds
only what rejax does not record:

- per trial of interaction (one episode of every parallel environment: 100 steps = 3 s on the
  paper's pendulum), the return of the learning trial (``ReturnRecorder``) and the return of the
  greedy policy (``greedy_action``: the Gaussian's mean for SAC and PPO, TD3's deterministic
  policy), from the system's start states or, on gymnax's ``Pendulum-v1``, from a fixed set of
  random starts;
- every seed and every value of a traced setting (rejax's pytree fields: the learning rate, the
  discount, ...) vmapped into one program (``train``), so a sweep over them compiles once.

Systems: the engine's ``pendulum`` and ``manipulator`` through their gymnax interface
(vgbp_jax/envs/gymnax.py), and gymnax's own ``Pendulum-v1`` as ``gymnax-pendulum``.

Needs the optional extra ``pip install 'vgbp-jax[baselines]'``; the core package imports this
module only for such an experiment (config.validate).
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vgbp_jax import loop
from vgbp_jax.envs.gymnax import INSTALL
from vgbp_jax.schema import NONNEGATIVE, POSITIVE, ConfigError, Setting, settings_of
from vgbp_jax.settings import Experiment

try:
    import gymnax
    import rejax
    from flax import struct
    from gymnax.environments import environment
except ImportError as err:  # config.validate turns this into one line and status 2
    raise ImportError(f"the rejax baselines need the optional extra: {INSTALL} ({err})") from None

from vgbp_jax.envs import gymnax as gx

ALGORITHMS = {"rejax-sac": "SAC", "rejax-td3": "TD3", "rejax-ppo": "PPO"}
ENV_NAMES = ("pendulum", "manipulator", "gymnax-pendulum")
GYMNAX_NAMES = {"gymnax-pendulum": "Pendulum-v1"}  # systems that are gymnax's own

EVAL_STARTS = 10  # random starts of each greedy test on a gymnax system (a fixed set)
FINAL_EVAL_STARTS = 100  # random starts of the final policy's test on a gymnax system

# The fields of rejax's algorithms a user may set, with their ranges. Their defaults are rejax's
# own; whether one is static (a shape, a loop length) or traced (vmappable) is rejax's too: its
# field's ``pytree_node``.
UNIT = dict(lo=0.0, hi=1.0)
TUNABLE: dict[str, dict[str, Any]] = {
    "learning_rate": POSITIVE,
    "num_epochs": dict(lo=1, hi=10_000),  # SAC/TD3: updates per step of every env; PPO: passes
    "num_envs": dict(lo=1, hi=4096),
    "batch_size": dict(lo=1, hi=1_000_000),
    "buffer_size": dict(lo=1, hi=100_000_000),
    "fill_buffer": dict(lo=0, hi=100_000_000),
    "polyak": UNIT,
    "target_entropy_ratio": NONNEGATIVE,
    "exploration_noise": NONNEGATIVE,
    "target_noise": NONNEGATIVE,
    "target_noise_clip": NONNEGATIVE,
    "policy_delay": dict(lo=1, hi=10_000),
    "num_steps": dict(lo=1, hi=1_000_000),
    "num_minibatches": dict(lo=1, hi=1_000_000),
    "gae_lambda": UNIT,
    "clip_eps": POSITIVE,
    "vf_coef": NONNEGATIVE,
    "ent_coef": NONNEGATIVE,
    "normalize_observations": {},
}
HIDDEN = "hidden_layer_sizes"  # rejax's default network, two layers of 64, for all three
DEFAULT_HIDDEN = [64, 64]


def _kind(value: Any) -> str:
    return {bool: "bool", int: "int", float: "float"}[type(value)]


def schema(algorithm: str, env_name: str = Experiment.env_name) -> dict[str, Setting]:
    """Every key a rejax experiment may set, with defaults (``config.validate`` checks them)."""
    cls = getattr(rejax, ALGORITHMS[algorithm])
    fields = {f.name: f for f in dataclasses.fields(cls)}
    top = settings_of(Experiment)  # the engine's top-level keys, with the same defaults
    s = {
        "experiment": top["experiment"],
        "algorithm": Setting("str", algorithm, static=True, choices=tuple(ALGORITHMS)),
        "seeds": top["seeds"],
        "seed": top["seed"],
        "trials": top["trials"],
        "devices": dataclasses.replace(top["devices"], hi=1, doc="one device (0: the default)"),
        "micro_batch": dataclasses.replace(
            top["micro_batch"], lo=1, hi=100_000, doc="runs computed together (padded)"
        ),
        "gamma": top["gamma"],
        "env.name": dataclasses.replace(top["env.name"], choices=ENV_NAMES),
        f"rejax.{HIDDEN}": Setting("int[]", DEFAULT_HIDDEN, static=True, lo=1, hi=65_536),
    }
    for name, bounds in TUNABLE.items():
        if name in fields:
            f = fields[name]
            static = not f.metadata.get("pytree_node", True)
            s[f"rejax.{name}"] = Setting(_kind(f.default), f.default, static=static, **bounds)
    return s


def check(cfg: dict[str, Any]) -> None:
    """What the ranges alone do not catch: trials that rejax's loop cannot align with episodes."""
    steps = make_env(cfg["env.name"])[1].max_steps_in_episode
    if cfg["algorithm"] == "rejax-ppo":
        n_steps, n_envs, n_mb = (
            cfg[f"rejax.{k}"] for k in ("num_steps", "num_envs", "num_minibatches")
        )
        if steps % n_steps:
            raise ConfigError(
                f"rejax.num_steps: {n_steps} must divide the episode of {steps} steps, so that "
                "every trial ends at an update"
            )
        if (n_envs * n_steps) % n_mb:
            raise ConfigError(
                f"rejax.num_minibatches: {n_mb} must divide num_envs * num_steps "
                f"= {n_envs * n_steps}"
            )
    if not cfg[f"rejax.{HIDDEN}"]:
        raise ConfigError(f"rejax.{HIDDEN}: at least one layer")


# --- the systems ---------------------------------------------------------------------------


def make_env(name: str) -> tuple[environment.Environment, Any]:
    """``(env, env_params)`` for an experiment's ``env.name``."""
    if name in GYMNAX_NAMES:
        return gymnax.make(GYMNAX_NAMES[name])
    return gx.make(name)


def trial_seconds(params) -> float:
    """Seconds of interaction in one episode."""
    dt = params.physics.dt if hasattr(params, "physics") else params.dt
    return float(params.max_steps_in_episode * dt)


def start_states(env, params, n: int) -> tuple[jax.Array, Any]:
    """The starts of a greedy test, as a batch of (obs, state): the engine's systems' own start
    states (one for the pendulum, four corners for the manipulator), or ``n`` random starts of a
    gymnax system reset with ``loop.start_keys``: the starts the engine's own greedy
    evaluations use, the same for every run, method and trial."""
    if isinstance(env, gx._System):
        return jax.vmap(lambda k: env.start(params, k))(jnp.arange(env.start_states))
    keys = loop.start_keys(n)
    return jax.vmap(lambda k: env.reset_env(k, params))(keys)


def episode_return(env, params, act: Callable, obs, state) -> jax.Array:
    """The return of one episode of the deterministic policy ``act`` from (obs, state)."""

    def step(carry, _):
        obs, state, total, alive = carry
        obs, state, reward, done, _ = env.step_env(jax.random.key(0), state, act(obs), params)
        return (obs, state, total + jnp.where(alive, reward, 0.0), alive & ~done), None

    zero = jnp.zeros((), jnp.result_type(float))
    carry = (obs, state, zero, jnp.ones((), bool))
    (_, _, total, _), _ = jax.lax.scan(step, carry, None, params.max_steps_in_episode)
    return total


def start_returns(env, params, act: Callable, n: int = EVAL_STARTS) -> jax.Array:
    """``episode_return`` from each start of a greedy test (``start_states``)."""
    obs, states = start_states(env, params, n)
    return jax.vmap(lambda o, s: episode_return(env, params, act, o, s))(obs, states)


def mean_return(env, params, act: Callable, n: int = EVAL_STARTS) -> jax.Array:
    """``episode_return`` averaged over the starts of a greedy test."""
    return jnp.mean(start_returns(env, params, act, n))


def zero_action(env, params) -> Callable:
    shape = env.action_space(params).shape
    return lambda obs: jnp.zeros(shape)


# --- what rejax does not record ------------------------------------------------------------


@struct.dataclass
class RecordedState:
    """The wrapped state, the running return of this episode and that of the last finished one."""

    inner: Any
    running: jax.Array
    last: jax.Array


class ReturnRecorder(environment.Environment):
    """``env`` unchanged, its state extended by the return of the last finished episode (NaN
    before the first), so that the evaluation callback can read the learning trials' returns."""

    def __init__(self, env: environment.Environment):
        self.env = env

    @property
    def default_params(self):
        return self.env.default_params

    def reset(self, key, params=None):
        obs, state = self.env.reset(key, params)
        zero = jnp.zeros((), jnp.result_type(float))
        return obs, RecordedState(inner=state, running=zero, last=zero + jnp.nan)

    def step(self, key, state: RecordedState, action, params=None):
        obs, inner, reward, done, info = self.env.step(key, state.inner, action, params)
        total = state.running + reward
        recorded = RecordedState(
            inner=inner,
            running=jnp.where(done, 0.0, total).astype(total.dtype),
            last=jnp.where(done, total, state.last).astype(total.dtype),
        )
        return obs, recorded, reward, done, info

    def action_space(self, params=None):
        return self.env.action_space(params)

    def observation_space(self, params=None):
        return self.env.observation_space(params)

    @property
    def name(self) -> str:
        return self.env.name


def _mean_action(module, obs):
    """The mean of SAC's or PPO's Gaussian policy, before SAC's squashing: the layers rejax's
    policies are built of (``features``, ``action_mean``), the names of their parameters."""
    return module.action_mean(module.features(obs))


def greedy_action(algo, ts, obs: jax.Array) -> jax.Array:
    """The action of the policy without its exploration noise, for one observation."""
    if getattr(algo, "normalize_observations", False):
        obs = algo.normalize_obs(ts.obs_rms_state, obs)
    obs = obs[None]
    params = ts.actor_ts.params
    if isinstance(algo, rejax.TD3):
        return algo.actor.apply(params, obs)[0]
    mean = algo.actor.apply(params, obs, method=_mean_action)[0]
    if isinstance(algo, rejax.SAC):  # squashed: the mean's image under tanh, scaled to the box
        return algo.actor.action_loc + jnp.tanh(mean) * algo.actor.action_scale
    space = algo.action_space
    return jnp.clip(mean, space.low, space.high)


def evaluation(env, on_trial: Callable | None = None) -> Callable:
    """rejax's evaluation callback, once per trial: (learning return of the trial just ended,
    greedy return). ``on_trial(step)`` is called on the host with the global step (progress)."""

    def callback(algo, ts, rng):
        del rng  # the greedy test is deterministic: fixed starts, the mean action
        learning = jnp.mean(ts.env_state.last)  # over the parallel environments
        greedy = mean_return(env, algo.env_params, lambda o: greedy_action(algo, ts, o))
        if on_trial is not None:
            jax.debug.callback(on_trial, ts.global_step)
        return learning, greedy

    return callback


# --- experiments ---------------------------------------------------------------------------


def rejax_settings(cfg: dict[str, Any]) -> dict[str, Any]:
    return {k.removeprefix("rejax."): v for k, v in cfg.items() if k.startswith("rejax.")}


def traced_keys(cfg: dict[str, Any]) -> list[str]:
    """The settings of ``cfg`` that enter rejax's program as arrays (vmappable)."""
    sch = schema(cfg["algorithm"], cfg["env.name"])
    return [k for k in cfg if not sch[k].static and k != "experiment"]


def create(cfg: dict[str, Any], on_trial: Callable | None = None):
    """rejax's algorithm for ``cfg``, evaluated once per trial (every env's episode)."""
    env, params = make_env(cfg["env.name"])
    settings = rejax_settings(cfg)
    hidden = tuple(settings.pop(HIDDEN))
    cls = getattr(rejax, ALGORITHMS[cfg["algorithm"]])
    per_trial = settings["num_envs"] * params.max_steps_in_episode
    algo = cls.create(
        env=ReturnRecorder(env),
        env_params=params,
        skip_initial_evaluation=True,
        eval_freq=per_trial,
        total_timesteps=cfg["trials"] * per_trial,
        gamma=cfg["gamma"],
        **_network(cls, hidden),
        **settings,
    )
    algo = _with_network(algo, hidden)
    return algo.replace(eval_callback=evaluation(env, on_trial))


def _network(cls, hidden: tuple[int, ...]) -> dict[str, Any]:
    """How each of rejax's ``create`` takes the hidden layers: SAC as a setting, PPO inside its
    ``agent_kwargs``; TD3 builds fixed 64-64 networks (``_with_network`` replaces them)."""
    if cls is rejax.SAC:
        return {HIDDEN: hidden}
    if cls is rejax.PPO:
        return {"agent_kwargs": {HIDDEN: hidden}}
    return {}


def _with_network(algo, hidden: tuple[int, ...]):
    if not isinstance(algo, rejax.TD3) or hidden == tuple(DEFAULT_HIDDEN):
        return algo
    actor = dataclasses.replace(algo.actor, hidden_layer_sizes=hidden)
    critic = dataclasses.replace(algo.critic, hidden_layer_sizes=hidden)
    return algo.replace(actor=actor, critic=critic)


def final_greedy(env, params, algo, ts) -> jax.Array:
    """The final policy's greedy return from each of FINAL_EVAL_STARTS random starts of a
    gymnax system, or from each of the engine's start states."""
    return start_returns(env, params, lambda o: greedy_action(algo, ts, o), FINAL_EVAL_STARTS)


def _trials_done(on_trial: Callable, runs: int) -> Callable:
    """The evaluation callback's host call (once per run and trial) as trials done by all."""
    calls = itertools.count(1)
    return lambda step: on_trial(next(calls) // runs)


def train(cfgs: list[dict[str, Any]], on_trial: Callable | None = None) -> dict[str, Any]:
    """Every seed of every configuration in ``cfgs`` (the same static settings; traced ones may
    differ) as one program, ``on_trial(trials done)`` called as the runs progress. Returns arrays
    (point, seed, trial) of the learning and greedy returns, (point, seed, start) of the final
    policy's greedy returns, the passive return, timings."""
    first = cfgs[0]
    env, params = make_env(first["env.name"])
    keys = traced_keys(first)
    n_seeds = first["seeds"]
    values = {k: np.repeat([c[k] for c in cfgs], n_seeds) for k in keys}
    seeds = np.concatenate([np.arange(c["seed"], c["seed"] + n_seeds) for c in cfgs])
    # Runs in micro-batches of a fixed size, the last one padded: a run's numbers then depend on
    # nothing but its seed and settings, bit for bit (alone, beside other seeds, in a sweep).
    micro, n_runs = first["micro_batch"], len(seeds)
    padded = n_runs + -n_runs % micro
    algo = create(first, None if on_trial is None else _trials_done(on_trial, padded))

    def one(key, values):
        fields = {k.removeprefix("rejax."): v for k, v in values.items()}
        a = algo.replace(**fields)
        ts, (learning, greedy) = a.train(key)
        return learning, greedy, final_greedy(env, params, a, ts)

    pad = lambda x: np.concatenate([x, np.repeat(x[-1:], padded - n_runs, axis=0)])  # noqa: E731
    args = (loop.run_keys(pad(seeds)), {k: pad(v) for k, v in values.items()})

    def program_fn(keys, values):
        batch = lambda k, v, _group: jax.vmap(one)(k, v)  # noqa: E731
        return loop.in_micro_batches(batch, micro, keys, values)

    t0 = time.perf_counter()
    program = jax.jit(program_fn).lower(*args).compile()
    t1 = time.perf_counter()
    out = jax.block_until_ready(program(*args))
    learning, greedy, final = (x[:n_runs] for x in out)
    t2 = time.perf_counter()
    passive = mean_return(env, params, zero_action(env, params), FINAL_EVAL_STARTS)
    shape = (len(cfgs), n_seeds)
    return {
        "returns": np.asarray(learning, np.float64).reshape(*shape, -1),
        "greedy": np.asarray(greedy, np.float64).reshape(*shape, -1),
        "final_greedy": np.asarray(final, np.float64).reshape(*shape, -1),
        "passive": float(passive),
        "trial_seconds": trial_seconds(params) * first["rejax.num_envs"],
        "steps": params.max_steps_in_episode * first["rejax.num_envs"],
        "compile_seconds": t1 - t0,
        "run_seconds": t2 - t1,
    }


def versions() -> dict[str, str]:
    """The versions of the ecosystem libraries a baseline's numbers depend on too."""
    from importlib.metadata import version

    return {name: version(name) for name in ("rejax", "gymnax", "flax", "distrax", "optax")}
