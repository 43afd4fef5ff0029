"""Underactuated pendulum swing-up, Section VI-A of the paper.

State s = [theta, theta_dot] with theta = 0 upright and theta = pi hanging down; the action a is the
motor voltage. Dynamics eq. (40) with the parameters of Table I, reward eq. (41) with
Q = diag(5, 0.1) and P = 1.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from vgbp_jax.envs.base import EnvState, quadratic_reward, rk4, wrap_angle


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PendulumParams:
    """Every pendulum parameter, in one place (Table I and Section VI-A.1).

    ``substeps`` and ``steps`` change array shapes or loop lengths and are static; every other field
    is a (traceable) number, so a sweep over it needs no recompilation.
    """

    inertia: float = 1.91e-4  # J, kg m^2
    mass: float = 5.50e-2  # M, kg
    gravity: float = 9.81  # g, m/s^2
    length: float = 4.20e-2  # l, m
    damping: float = 3.0e-6  # b, N m s
    torque_constant: float = 5.36e-2  # K, N m / A
    resistance: float = 9.50  # R, Ohm
    dt: float = 0.03  # Ts, s (control sampling time)
    # Velocity bound, rad/s. The paper gives none; +-12 pi is the bound of a common public
    # implementation of this setup. It lies well above the optimum's peak speed (about 11.4 rad/s)
    # and above the RBF grid's +-25 rad/s, so it never shapes a good policy; it only keeps wild
    # exploration bounded. Applied after every RK4 substep.
    max_speed: float = 12.0 * math.pi
    a_max: float = 3.0  # saturation, V: actions are clipped to [-a_max, a_max]
    q: tuple[float, float] = (5.0, 0.1)  # diag(Q) of eq. (41)
    p: tuple[float] = (1.0,)  # diag(P) of eq. (41)
    s0: tuple[float, float] = (math.pi, 0.0)  # initial state: hanging down, at rest
    substeps: int = dataclasses.field(default=5, metadata=dict(static=True))  # RK4 substeps per dt
    steps: int = dataclasses.field(default=100, metadata=dict(static=True))  # steps per trial (3 s)


def state_derivative(s: jax.Array, a: jax.Array, params: PendulumParams) -> jax.Array:
    """Eq. (40): ds/dt for s = [theta, theta_dot] and voltage a (shape (1,))."""
    theta, theta_dot = s[0], s[1]
    p = params
    theta_ddot = (
        p.mass * p.gravity * p.length * jnp.sin(theta)
        - (p.damping + p.torque_constant**2 / p.resistance) * theta_dot
        + (p.torque_constant / p.resistance) * a[0]
    ) / p.inertia
    return jnp.stack([theta_dot, theta_ddot])


def dynamics(s: jax.Array, a: jax.Array, params: PendulumParams) -> jax.Array:
    """One control step: saturate a, integrate eq. (40) with RK4, bound the speed, wrap theta."""
    a = jnp.clip(a, -params.a_max, params.a_max)
    h = params.dt / params.substeps
    for _ in range(params.substeps):  # unrolled: a few tiny ops, cheaper than an inner scan
        s = rk4(state_derivative, s, a, params, h)
        s = s.at[1].set(jnp.clip(s[1], -params.max_speed, params.max_speed))
    return s.at[0].set(wrap_angle(s[0]))


def reward(s: jax.Array, a: jax.Array, params: PendulumParams) -> jax.Array:
    """Eq. (41) on the state the step started from and the saturated action applied in it."""
    a = jnp.clip(a, -params.a_max, params.a_max)
    return quadratic_reward(s, a, jnp.asarray(params.q), jnp.asarray(params.p))


class Pendulum:
    """Gymnax-style functional interface: ``reset`` and ``step`` are pure."""

    name = "pendulum"
    state_dim = 2
    action_dim = 1
    params_type = PendulumParams
    state_names = ("theta", "theta_dot")
    state_units = ("rad", "rad/s")
    action_names = ("u",)
    action_units = ("V",)
    # The domain of policy maps (Fig. 2(b, d, f)): the critic's RBF grid.
    map_bounds = ((-math.pi, math.pi), (-25.0, 25.0))

    def default_params(self) -> PendulumParams:
        return PendulumParams()

    def periodic(self) -> tuple[bool, ...]:
        """Which state components are angles (wrapped to [-pi, pi))."""
        return (True, False)

    def reset(
        self, key: jax.Array, params: PendulumParams, trial: jax.Array | int = 0
    ) -> tuple[jax.Array, EnvState]:
        del key, trial  # the pendulum always starts hanging down at rest
        s0 = jnp.asarray(params.s0, dtype=jnp.result_type(float))
        s = s0.at[0].set(wrap_angle(s0[0]))
        return s, EnvState(s=s, t=jnp.zeros((), jnp.int32))

    def step(self, key, state: EnvState, action, params: PendulumParams):
        del key  # deterministic system
        action = jnp.reshape(jnp.asarray(action, dtype=state.s.dtype), (1,))
        r = reward(state.s, action, params)
        s_next = dynamics(state.s, action, params)
        t = state.t + 1
        done = t >= params.steps
        return s_next, EnvState(s=s_next, t=t), r, done, {}

    dynamics = staticmethod(dynamics)
    reward = staticmethod(reward)
