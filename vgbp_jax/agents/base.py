"""The agent interface of the generic experiment loop.

An agent is four pure functions over its own state pytree; the loop in ``experiment.py`` owns the
trials and steps, so no agent re-implements them.

- ``init(key, hp) -> state``
- ``act(state, obs, key, k, hp) -> action``: the action for step k of the trial, in observation obs
- ``observe(state, transition, key, hp) -> state``: per-step learning (for example a model sample)
- ``end_of_trial(state, trajectory, hp) -> state``: per-trial learning from the stacked transitions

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
    act: Callable[[Any, jax.Array, jax.Array, jax.Array, Any], jax.Array]
    observe: Callable[[Any, Transition, jax.Array, Any], Any]
    end_of_trial: Callable[[Any, Transition, Any], Any]
    greedy: Callable[[Any, jax.Array, Any], jax.Array]  # the policy without exploration


def explore(
    a: jax.Array, key: jax.Array, k: jax.Array, sigma: jax.Array, every: jax.Array, a_max: jax.Array
) -> jax.Array:
    """Eq. (31), a <- sat(a + epsilon), with epsilon ~ N(0, sigma^2) on every ``every``-th step of a
    trial (k = 0, every, 2 every, ...) and 0 on the others (Section VI-A.2)."""
    eps = sigma * jax.random.normal(key, a.shape, a.dtype)
    eps = jax.numpy.where(k % every == 0, eps, 0.0)
    return jax.numpy.clip(a + eps, -a_max, a_max)
