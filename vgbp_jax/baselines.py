"""rejax's SAC, TD3 and PPO on the paper's systems through the gymnax interface, recorded as the
engine records its own methods: per trial of interaction (one episode of ``max_steps_in_episode``
steps, 100 = 3 s for the pendulum), the return of the learning trial and the greedy policy's
return, every seed of one experiment vmapped into one program.

The algorithms are rejax's own (``rejax.SAC.create(env=..., env_params=...)`` and its ``train``);
this module only adds two things rejax does not keep: a wrapper that remembers the return of the
last finished episode, and an evaluation callback that plays the greedy policy (the mean action of
SAC's and PPO's Gaussian policies, TD3's deterministic one) for one episode from the start state.

Experiments (``EXPERIMENTS``) run from the command line and write a run folder as ``vgbp run`` does
(summary.json, results.nc, learning_curve.png), so that ``vgbp plot`` draws them beside VGBP::

    python -m vgbp_jax.baselines pendulum-sac [--seeds 20] [--trials 200] [--out runs/pendulum-sac]

Needs the optional extra: ``pip install 'vgbp-jax[baselines]'``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

PROG = "python -m vgbp_jax.baselines"

try:
    import rejax
    from flax import struct
    from gymnax.environments import environment

    from vgbp_jax.envs import gymnax as gx
except ImportError as err:
    message = f"the baselines need the optional extra: pip install 'vgbp-jax[baselines]' ({err})"
    if __name__ == "__main__":  # the command line: one line and status 2, no traceback
        sys.exit(print(f"{PROG}: error: {message}", file=sys.stderr) or 2)
    raise ImportError(message) from None

ALGORITHMS = ("SAC", "TD3", "PPO")


@struct.dataclass
class RecordedState:
    """The wrapped state, the running return of this episode and that of the last finished one."""

    inner: Any
    running: jax.Array
    last: jax.Array


class ReturnRecorder(environment.Environment):
    """``env`` unchanged, its state extended by the return of the last finished episode (NaN
    before the first), so that an evaluation callback can read the learning trials' returns."""

    def __init__(self, env: environment.Environment):
        self.env = env

    @property
    def default_params(self):
        return self.env.default_params

    def reset(self, key, params=None):
        obs, state = self.env.reset(key, params)
        zero = jnp.zeros((), obs.dtype)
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


def greedy_action(algo, ts, obs: jax.Array) -> jax.Array:
    """The action of the policy without its exploration noise, for one observation."""
    if getattr(algo, "normalize_observations", False):
        obs = algo.normalize_obs(ts.obs_rms_state, obs)
    obs = obs[None]
    params = ts.actor_ts.params
    if isinstance(algo, rejax.TD3):
        return algo.actor.apply(params, obs)[0]

    def mean(module, o):
        return module._action_dist(o).loc  # the Gaussian's mean, before any squashing

    loc = algo.actor.apply(params, obs, method=mean)[0]
    if isinstance(algo, rejax.SAC):  # squashed: the mean's image under tanh, scaled to the box
        return algo.actor.action_loc + jnp.tanh(loc) * algo.actor.action_scale
    low, high = algo.action_space.low, algo.action_space.high
    return jnp.clip(loc, low, high)


def episode_return(env: gx._System, params, act, trial) -> jax.Array:
    """The return of one episode of ``act`` from the engine's start state number ``trial``."""
    obs, state = env.start(params, trial)

    def step(carry, _):
        obs, state, total, alive = carry
        obs, state, reward, done, _ = env.step_env(None, state, act(obs), params)
        return (obs, state, total + jnp.where(alive, reward, 0.0), alive & ~done), None

    zero = jnp.zeros((), obs.dtype)
    carry = (obs, state, zero, jnp.ones((), bool))
    (_, _, total, _), _ = jax.lax.scan(step, carry, None, params.max_steps_in_episode)
    return total


def mean_return(env: gx._System, params, act) -> jax.Array:
    """``episode_return`` averaged over every start state (one for the pendulum, four corners
    for the manipulator): the greedy test of the engine's experiments."""
    trials = jnp.arange(env.start_states)
    return jnp.mean(jax.vmap(lambda k: episode_return(env, params, act, k))(trials))


def evaluation(env: gx._System):
    """rejax's evaluation callback: (learning return of the last trial, greedy return)."""

    def callback(algo, ts, rng):
        learning = jnp.mean(ts.env_state.last)  # over the parallel environments, if several
        del rng  # the systems and the greedy policy are deterministic
        greedy = mean_return(env, algo.env_params, lambda o: greedy_action(algo, ts, o))
        return learning, greedy

    return callback


def create(algorithm: str, env_name: str, **settings: Any):
    """rejax's ``algorithm`` on ``env_name`` evaluated once per trial of every environment."""
    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algorithm!r}; known: {', '.join(ALGORITHMS)}")
    env, params = gx.make(env_name)
    cls = getattr(rejax, algorithm)
    num_envs = settings.get("num_envs", cls.num_envs)
    settings.setdefault("eval_freq", num_envs * params.max_steps_in_episode)
    algo = cls.create(
        env=ReturnRecorder(env), env_params=params, skip_initial_evaluation=True, **settings
    )
    return algo.replace(eval_callback=evaluation(env))


def train(algo, seeds: int, seed: int = 0):
    """Train ``seeds`` independent runs as one vmapped program; (learning, greedy) returns, each
    of shape (seeds, evaluations)."""
    keys = jax.random.split(jax.random.key(seed), seeds)
    _, (learning, greedy) = jax.jit(jax.vmap(algo.train))(keys)
    return learning, greedy


# rejax's defaults but the paper's discount, one environment (so each evaluation follows exactly
# one learning trial), 200 trials of 3 s as the pendulum experiments of the engine.
PPO_ONE_ENV = {"num_envs": 1, "num_steps": 100, "num_minibatches": 4}
EXPERIMENTS: dict[str, dict[str, Any]] = {
    "pendulum-sac": {"algorithm": "SAC", "settings": {}},
    "pendulum-td3": {"algorithm": "TD3", "settings": {}},
    "pendulum-ppo": {"algorithm": "PPO", "settings": PPO_ONE_ENV},
}
DEFAULTS = {"env": "pendulum", "seeds": 20, "trials": 200, "gamma": 0.97}


def experiment_config(name: str, seeds: int | None = None, trials: int | None = None) -> dict:
    """The flat configuration of a baseline experiment, keyed as the engine's (``experiment``,
    ``algorithm``, ``env.name``, ...) so that its summary reads like theirs."""
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; known: {', '.join(EXPERIMENTS)}")
    spec = EXPERIMENTS[name]
    _, params = gx.make(DEFAULTS["env"])
    return {
        "experiment": name,
        "algorithm": f"rejax-{spec['algorithm'].lower()}",
        "seeds": seeds or DEFAULTS["seeds"],
        "seed": 0,
        "trials": trials or DEFAULTS["trials"],
        "gamma": DEFAULTS["gamma"],
        "env.name": DEFAULTS["env"],
        "env.dt": params.physics.dt,
        "env.steps": params.max_steps_in_episode,
        **{f"rejax.{k}": v for k, v in spec["settings"].items()},
    }


def run(cfg: dict) -> dict[str, Any]:
    """Train every seed of ``cfg`` as one program; returns, greedy returns, timings."""
    algorithm = EXPERIMENTS[cfg["experiment"]]["algorithm"]
    settings = {k.removeprefix("rejax."): v for k, v in cfg.items() if k.startswith("rejax.")}
    num_envs = settings.get("num_envs", 1)
    algo = create(
        algorithm,
        cfg["env.name"],
        total_timesteps=cfg["trials"] * cfg["env.steps"] * num_envs,
        gamma=cfg["gamma"],
        **settings,
    )
    keys = jax.random.split(jax.random.key(cfg["seed"]), cfg["seeds"])
    t0 = time.perf_counter()
    program = jax.jit(jax.vmap(algo.train)).lower(keys).compile()
    t1 = time.perf_counter()
    _, (learning, greedy) = jax.block_until_ready(program(keys))
    env, params = gx.make(cfg["env.name"])
    passive = mean_return(env, params, lambda o: jnp.zeros(env.action_space(params).shape))
    return {
        "returns": np.asarray(learning, np.float64),
        "greedy": np.asarray(greedy, np.float64),
        "passive": float(passive),
        "compile_seconds": t1 - t0,
        "run_seconds": time.perf_counter() - t1,
    }


def write(cfg: dict, res: dict[str, Any], out: Path) -> dict[str, Any]:
    """The run folder, as ``vgbp run`` writes it; summary.json last (it marks a whole run)."""
    from vgbp_jax import files, plots, results

    summary = results.summarize(
        res["returns"],
        cfg,
        trial_seconds=cfg["env.steps"] * cfg["env.dt"],
        compile_seconds=res["compile_seconds"],
        run_seconds=res["run_seconds"],
        steps=cfg["env.steps"],
        passive_return=res["passive"],
        greedy_returns=res["greedy"],
    )
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").unlink(missing_ok=True)
    attrs = {"experiment": cfg["experiment"], "config": cfg}
    seeds = np.arange(cfg["seeds"])
    ds = results.dataset(res["returns"], seeds, attrs, greedy_returns=res["greedy"])
    results.write_dataset(out / "results.nc", ds)
    files.atomic_write(out / "learning_curve.png", lambda p: plots.learning_curve(summary, p))
    results.write_summary(out / "summary.json", summary)
    return summary


def _positive(text: str) -> int:
    value = int(text) if text.isdigit() else 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    parser.add_argument("experiment", choices=sorted(EXPERIMENTS))
    parser.add_argument("--seeds", type=_positive, help=f"default {DEFAULTS['seeds']}")
    parser.add_argument("--trials", type=_positive, help=f"default {DEFAULTS['trials']}")
    parser.add_argument("--out", type=Path, help="run folder (default runs/<experiment>)")
    parser.add_argument("--force", action="store_true", help="overwrite an earlier run")
    args = parser.parse_args(argv)
    from vgbp_jax import files

    cfg = experiment_config(args.experiment, args.seeds, args.trials)
    out = args.out or Path("runs") / cfg["experiment"]
    problem = files.out_folder_problem(out)
    if problem is None and (out / "summary.json").exists() and not args.force:
        problem = f"{out} already holds results; pass --force to overwrite them"
    if problem:
        print(f"{PROG}: error: {problem}", file=sys.stderr)
        return 2
    res = run(cfg)
    if not (np.all(np.isfinite(res["returns"])) and np.all(np.isfinite(res["greedy"]))):
        print(
            f"{PROG}: error: {cfg['experiment']}: non-finite return; no results written",
            file=sys.stderr,
        )
        return 1
    try:
        summary = write(cfg, res, out)
    except OSError as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return 1
    print(
        f"{cfg['experiment']}: {cfg['seeds']} seeds x {cfg['trials']} trials; final return "
        f"{summary['final_return_mean']:.1f}, greedy {np.mean(res['greedy'][:, -1]):.1f}; "
        f"compile {res['compile_seconds']:.1f} s, run {res['run_seconds']:.1f} s; wrote {out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
