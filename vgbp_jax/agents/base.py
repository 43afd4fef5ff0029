"""The agent interface of the generic experiment loop.

An agent is four pure functions over its own state pytree; the loop in ``loop.py`` owns the
trials and steps, so no agent re-implements them.

- ``init(key, hp) -> state``
- ``draw(key, hp) -> noise``: the random numbers one step needs (exploration noise, ...)
- ``act(state, obs, noise, k, hp) -> (action, state)``: the action for step k of the trial in
  observation obs; the returned state may remember what acting looked up (a critic's value at obs,
  the neighbours of obs in a memory) or do learning that needs the action (Sarsa's update)
- ``observe(state, transition, noise, hp) -> state``: per-step learning (for example a model sample)
- ``end_of_trial(state, trajectory, hp) -> state``: per-trial learning from the stacked transitions
- ``greedy(state, obs, hp) -> action``: the learned policy without exploration (for policy maps
  and test trajectories); it leaves the state alone
- ``greedy_step(state, obs, hp) -> (action, state)``, optional: the same policy for an agent
  that carries something from one step of a trial to the next (the planner's warm start); a
  greedy test trial then threads the state through its steps (learning nothing, and dropping it
  afterwards)

The loop calls ``act`` at the start of a trial and then, every step, ``observe`` followed by
``act`` in the new state (Algorithm 1's order), also after the last step, whose action is not
applied.

The loop calls ``draw`` for all steps of a trial at once, before the step scan: random-number
generation is then a few large ops per trial instead of a chain of small ones in every step (on
XLA:CPU that chain cost about a quarter of the step, measured).

``hp`` holds the traced hyperparameters (a nested dict of arrays) and ``hp["env"]`` the
environment's parameters, since model-learning agents know the reward function (Section V).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax


class Transition(NamedTuple):
    """One step: s_k, a_k (as applied, saturated), r_{k+1}, s_{k+1}, whether s_{k+1} is terminal,
    and whether the step happened at all (``mask`` is 0 after a trial ended early)."""

    s: jax.Array
    a: jax.Array
    r: jax.Array
    s_next: jax.Array
    terminal: jax.Array
    mask: jax.Array


class Agent(NamedTuple):
    name: str
    init: Callable[[jax.Array, Any], Any]
    draw: Callable[[jax.Array, Any], Any]
    act: Callable[[Any, jax.Array, Any, jax.Array, Any], tuple[jax.Array, Any]]
    observe: Callable[[Any, Transition, Any, Any], Any]
    end_of_trial: Callable[[Any, Transition, Any], Any]
    greedy: Callable[[Any, jax.Array, Any], jax.Array]  # the policy without exploration
    greedy_step: Callable | None = None  # the same, carrying a state along a trial


def explore(
    a: jax.Array, z: jax.Array, k: jax.Array, sigma: jax.Array, every: jax.Array, a_max: jax.Array
) -> jax.Array:
    """Eq. (31), a <- sat(a + epsilon), with epsilon = sigma z, z ~ N(0, I), on every ``every``-th
    step of a trial (k = 0, every, 2 every, ...) and 0 on the others (Section VI-A.2)."""
    eps = jax.numpy.where(k % every == 0, sigma * z, 0.0)
    return jax.numpy.clip(a + eps, -a_max, a_max)


def gaussian_draw(key: jax.Array, n_a: int, dtype) -> dict:
    """One step's random numbers for the agents with Gaussian exploration (VGBP, MLAC):
    z ~ N(0, I) for eq. (31), u ~ U[0, 1) for a random memory-replacement rule."""
    k_z, k_u = jax.random.split(key)
    return {"z": jax.random.normal(k_z, (n_a,), dtype), "u": jax.random.uniform(k_u, (), dtype)}
