"""The generic experiment loop: one trial, the greedy rollout, the key streams, micro-batches.

A run (one seed of one configuration) is ``trials`` trials of ``env.steps`` steps of one agent
(``vgbp_jax.agents.base``) on one system (``vgbp_jax.envs``). This module builds the functions of
one run; ``vgbp_jax.runner`` vmaps them over many runs, compiles and dispatches them.

Randomness: run ``seed`` gets the key ``fold_in(PRNGKey(ROOT_SEED), seed)`` (``run_keys``);
everything it draws derives from that key alone, whatever else runs beside it. The greedy
evaluations start from a fixed set of reset keys of their own (``start_keys``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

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
