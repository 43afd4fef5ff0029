"""The functional, gymnax-style environment interface shared by every system.

An environment is a bundle of pure functions over a parameter pytree; nothing is stored on the
object itself, so ``jax.vmap`` over parameters or keys just works.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


class EnvState(NamedTuple):
    """State of one environment instance: the physical state and the step counter."""

    s: Float[Array, " D"]
    t: jax.Array


def wrap_angle(x: jax.Array) -> jax.Array:
    """Wrap an angle to [-pi, pi).

    Written with ``floor`` rather than ``jnp.mod``: XLA:CPU lowers a float remainder to a scalar
    ``fmod`` call per element, which made the LLR distance computation (2500 wrapped differences per
    query) about 100 times slower than the vectorised floor.
    """
    two_pi = 2.0 * jnp.pi
    y = x - two_pi * jnp.floor((x + jnp.pi) / two_pi)
    return jnp.where(y >= jnp.pi, y - two_pi, y)  # guard the rounding at the upper end


def wrap_difference(d: jax.Array) -> jax.Array:
    """Wrap the difference of two angles that each lie in [-pi, pi) (so d is in (-2 pi, 2 pi)) to
    [-pi, pi). Two selects, cheaper than the general ``wrap_angle`` in the hot k-NN loop."""
    two_pi = 2.0 * jnp.pi
    return jnp.where(d >= jnp.pi, d - two_pi, jnp.where(d < -jnp.pi, d + two_pi, d))


def wrap_periodic(x: jax.Array, periodic: jax.Array) -> jax.Array:
    """Wrap the components of ``x`` flagged in the boolean mask ``periodic`` to [-pi, pi)."""
    return jnp.where(periodic, wrap_angle(x), x)


def quadratic_reward(s: jax.Array, a: jax.Array, q: jax.Array, p: jax.Array) -> jax.Array:
    """Eq. (41): r = -s^T Q s - a^T P a for diagonal Q = diag(q) and P = diag(p)."""
    return -(jnp.sum(q * s * s) + jnp.sum(p * a * a))


def rk4(f, s: jax.Array, a: jax.Array, params: Any, h: jax.Array) -> jax.Array:
    """One classic Runge-Kutta step of length ``h`` of ds/dt = f(s, a, params), a held constant."""
    k1 = f(s, a, params)
    k2 = f(s + 0.5 * h * k1, a, params)
    k3 = f(s + 0.5 * h * k2, a, params)
    k4 = f(s + h * k3, a, params)
    return s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


class Environment(Protocol):
    """What the experiment loop and the agents need from a system."""

    name: str
    state_dim: int
    action_dim: int

    def default_params(self) -> Any: ...

    def reset(
        self, key: jax.Array, params: Any, trial: jax.Array | int = 0
    ) -> tuple[jax.Array, EnvState]:
        """The start state of trial number ``trial`` (0-based)."""
        ...

    def step(
        self, key: jax.Array, state: EnvState, action: jax.Array, params: Any
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, dict]: ...

    def dynamics(self, s: jax.Array, a: jax.Array, params: Any) -> jax.Array: ...

    def reward(self, s: jax.Array, a: jax.Array, params: Any) -> jax.Array: ...

    def periodic(self) -> tuple[bool, ...]: ...
