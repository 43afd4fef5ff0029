"""Environments: one file per system, each a bundle of pure functions (gymnax style)."""

from __future__ import annotations

from typing import Any

from vgbp_jax.envs.base import Environment, EnvState, wrap_angle
from vgbp_jax.envs.from_gymnax import GymnaxPendulum
from vgbp_jax.envs.manipulator import Manipulator, ManipulatorParams
from vgbp_jax.envs.pendulum import Pendulum, PendulumParams

# gymnax-pendulum: gymnax's own Pendulum-v1 through the adapter of from_gymnax.py (gymnax is
# imported only when it runs; without the optional extra the configuration refuses it)
REGISTRY: dict[str, type] = {
    "pendulum": Pendulum,
    "manipulator": Manipulator,
    "gymnax-pendulum": GymnaxPendulum,
}


def make(name: str) -> tuple[Environment, Any]:
    """Return ``(env, default_params)`` for a registered environment name."""
    try:
        env = REGISTRY[name]()
    except KeyError:
        raise ValueError(
            f"unknown environment {name!r}; known: {', '.join(sorted(REGISTRY))}"
        ) from None
    return env, env.default_params()


__all__ = [
    "REGISTRY",
    "EnvState",
    "Environment",
    "GymnaxPendulum",
    "Manipulator",
    "ManipulatorParams",
    "Pendulum",
    "PendulumParams",
    "make",
    "wrap_angle",
]
