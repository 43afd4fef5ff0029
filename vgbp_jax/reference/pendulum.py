"""The pendulum swing-up of Section VI-A in plain NumPy: eq. (40), Table I, reward eq. (41).

Conventions (the same as ``vgbp_jax.envs.pendulum``): s = [theta, theta_dot], theta = 0 upright,
theta = pi hanging; a control step of Ts = 0.03 s is integrated with 5 classic RK4 substeps at a
constant, saturated voltage; the speed is clipped to +-12 pi rad/s after every substep and the
angle wrapped to [-pi, pi) at the end of the step. The reward of a step is eq. (41) on the state
and the saturated action the step started from.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

TWO_PI = 2.0 * math.pi


@dataclasses.dataclass(frozen=True)
class PendulumParams:
    """Table I (model and RL parameters) and Section VI-A.1 (reward weights, initial state)."""

    inertia: float = 1.91e-4  # J, kg m^2
    mass: float = 5.50e-2  # M, kg
    gravity: float = 9.81  # g, m/s^2
    length: float = 4.20e-2  # l, m
    damping: float = 3.0e-6  # b, N m s
    torque_constant: float = 5.36e-2  # K, N m / A
    resistance: float = 9.50  # R, Ohm
    dt: float = 0.03  # Ts, s
    max_speed: float = 12.0 * math.pi  # not in the paper: the bound of vgbp_jax (and GRL)
    a_max: float = 3.0  # a in [-3, 3] V
    q: tuple[float, float] = (5.0, 0.1)  # Q = diag(5, 0.1)
    p: tuple[float] = (1.0,)  # P = 1
    s0: tuple[float, float] = (math.pi, 0.0)  # hanging down at rest
    substeps: int = 5  # RK4 substeps per Ts
    steps: int = 100  # 3 s trials


def wrap_angle(x: np.ndarray | float) -> np.ndarray:
    """Wrap an angle (or an angle difference) to [-pi, pi)."""
    x = np.asarray(x, dtype=float)
    y = x - TWO_PI * np.floor((x + math.pi) / TWO_PI)
    return np.where(y >= math.pi, y - TWO_PI, y)


def saturate(a: np.ndarray, a_max: float) -> np.ndarray:
    """The saturation function ``sat`` of eq. (31): clip to [-a_max, a_max]."""
    return np.clip(a, -a_max, a_max)


def state_derivative(s: np.ndarray, a: float, params: PendulumParams) -> np.ndarray:
    """Eq. (40): ds/dt = [s2, (M g l sin s1 - (b + K^2/R) s2) / J] + [0, K / (J R)] a."""
    p = params
    s1, s2 = s[0], s[1]
    ds2 = (
        p.mass * p.gravity * p.length * math.sin(s1)
        - (p.damping + p.torque_constant**2 / p.resistance) * s2
    ) / p.inertia + p.torque_constant / (p.inertia * p.resistance) * a
    return np.array([s2, ds2])


def rk4_substep(s: np.ndarray, a: float, h: float, params: PendulumParams) -> np.ndarray:
    """One classic fourth-order Runge-Kutta step of length h of eq. (40), a held constant."""
    k1 = state_derivative(s, a, params)
    k2 = state_derivative(s + 0.5 * h * k1, a, params)
    k3 = state_derivative(s + 0.5 * h * k2, a, params)
    k4 = state_derivative(s + h * k3, a, params)
    return s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def pendulum_step(
    s: np.ndarray, a: np.ndarray | float, params: PendulumParams | None = None
) -> np.ndarray:
    """s_{k+1} from s_k and a_k: saturate a, ``substeps`` RK4 substeps of eq. (40) with the speed
    clipped to +-max_speed after each, then the angle wrapped to [-pi, pi)."""
    params = params or PendulumParams()
    a = float(saturate(np.asarray(a, dtype=float).reshape(-1)[0], params.a_max))
    s = np.asarray(s, dtype=float).copy()
    h = params.dt / params.substeps
    for _ in range(params.substeps):
        s = rk4_substep(s, a, h, params)
        s[1] = min(max(s[1], -params.max_speed), params.max_speed)
    s[0] = float(wrap_angle(s[0]))
    return s


def pendulum_reward(
    s: np.ndarray, a: np.ndarray | float, params: PendulumParams | None = None
) -> float:
    """Eq. (41): r_{k+1}(s_k, a_k) = -s_k^T Q s_k - a_k^T P a_k, with the saturated a_k."""
    params = params or PendulumParams()
    s = np.asarray(s, dtype=float)
    a = saturate(np.asarray(a, dtype=float).reshape(-1), params.a_max)
    q, p = np.diag(params.q), np.diag(params.p)
    return float(-(s @ q @ s) - (a @ p @ a))


def pendulum_reset(params: PendulumParams | None = None) -> np.ndarray:
    """The initial state [pi, 0] of every trial, its angle wrapped (pi becomes -pi)."""
    params = params or PendulumParams()
    s = np.array(params.s0, dtype=float)
    s[0] = float(wrap_angle(s[0]))
    return s
