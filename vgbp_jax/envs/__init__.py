"""Environments: one file per system, each a bundle of pure functions (gymnax style)."""

from __future__ import annotations

from typing import Any

from vgbp_jax.envs.base import Environment, EnvState, wrap_angle
from vgbp_jax.envs.manipulator import Manipulator, ManipulatorParams
from vgbp_jax.envs.pendulum import Pendulum, PendulumParams

REGISTRY: dict[str, type] = {"pendulum": Pendulum, "manipulator": Manipulator}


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
    "Manipulator",
    "ManipulatorParams",
    "Pendulum",
    "PendulumParams",
    "make",
    "wrap_angle",
]
