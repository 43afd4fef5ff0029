"""Two-link robotic manipulator in a horizontal plane, Section VI-B of the paper.

State s = [psi1, psi1_dot, psi2, psi2_dot] (angles in rad, not wrapped: the operating range
[-1.2, 1.2] rad per joint is far from +-pi), action a = [tau1, tau2], the joint torques in N m.
The paper gives Table III and the task but not the equations of motion; this is the standard planar
two-link arm without gravity (docs/paper-gaps.md, "The 2-DOF manipulator"):

    M(q) q_ddot + C(q, q_dot) q_dot + F(q_dot) = tau,
    M(q) = [[P1 + P2 + 2 P3 cos q2, P2 + P3 cos q2], [P2 + P3 cos q2, P2]],
    C(q, q_dot) q_dot = [-P3 sin q2 (2 q1_dot q2_dot + q2_dot^2), P3 sin q2 q1_dot^2],
    P1 = m1 c1^2 + m2 l1^2 + I1,  P2 = m2 c2^2 + I2,  P3 = m2 l1 c2,

with F the per-joint viscous plus (smoothed) Coulomb friction. Reward eq. (41) with
Q = diag(200, 1, 50, 1) and P = diag(2, 2); leaving the operating range ends the trial with a reward
of -4e4. Trials start from the four corner states in turn.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from vgbp_jax.envs.base import EnvState, quadratic_reward, rk4


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ManipulatorParams:
    """Every manipulator parameter, in one place (Table III and Section VI-B.1).

    Per-joint vectors are tuples (link 1, link 2). ``substeps`` and ``steps`` change loop lengths
    and are static; every other field is a (traceable) number, so a sweep over it needs no
    recompilation.
    """

    # Table III. Only l1 enters the dynamics (l2 would place the end effector); kept for reference.
    length: tuple[float, float] = (0.1, 0.1)  # l, m
    mass: tuple[float, float] = (0.125, 0.05)  # m, kg
    com: tuple[float, float] = (0.04, 0.06)  # c, distance of the centre of mass from the joint, m
    # Inertias about the centres of mass, kg m^2. Table III's "0.074" (link 1) is extraction damage
    # and far too large for a 0.125 kg, 0.1 m link (it would be a 1 kg rod 0.9 m long); we take a
    # uniform rod about its centre of mass, m1 l1^2 / 12 = 1.04e-4. Link 2 keeps Table III's
    # 1.2e-4 (its "1.2 . 10^4" with the minus sign of the exponent restored), plausible for a
    # 0.05 kg, 0.1 m link with a hub (a bare rod would be 4.2e-5, one pivoted at its end 1.7e-4).
    inertia: tuple[float, float] = (0.125 * 0.1**2 / 12.0, 1.2e-4)
    # Friction per joint, F_i = viscous_i * v + coulomb_i * tanh(v / coulomb_speed). The paper only
    # says "very high friction in the links". Chosen so that the torque limit moves a link at a
    # steady (a_max - coulomb) / viscous = 1.17 rad/s, about the critic's velocity grid (+-0.8),
    # and an unactuated arm stops within about 0.1 s (two control steps): the link inertias are
    # tiny (1e-4 kg m^2), so friction dominates and the arm is nearly quasi-static. The Coulomb term
    # is smoothed with tanh so the right-hand side stays smooth for RK4 (a sign() would chatter
    # around v = 0); it is fully developed above about 2 coulomb_speed = 0.4 rad/s and acts as an
    # extra viscous coulomb / coulomb_speed = 0.15 N m s below it (a sub-Coulomb torque creeps
    # rather than sticks).
    viscous: tuple[float, float] = (0.06, 0.06)  # b, N m s / rad
    coulomb: tuple[float, float] = (0.03, 0.03)  # F_c, N m
    coulomb_speed: float = 0.2  # v_s, rad/s
    # Ts, s. Table III says 0.01 s, the text 0.05 s; we take 0.05 s: the text states it for the
    # learning procedure and blames "the long sampling time" for the overshoot near the centre,
    # which 0.01 s would not be, and a 10 s trial is then 200 steps rather than 1000 (the engine's
    # cost is per step).
    dt: float = 0.05
    # Velocity bound, rad/s, applied after every RK4 substep. The paper gives none. Friction keeps
    # the speed below about 1.2 rad/s for |tau| <= a_max, so the bound (one turn per second) never
    # shapes the task; it only keeps the state bounded with friction set to zero or a wild state.
    max_speed: float = 2.0 * math.pi
    a_max: float = 0.1  # saturation, N m: each torque is clipped to [-a_max, a_max]
    angle_limit: float = 1.2  # operating range [-angle_limit, angle_limit] rad on both joints
    penalty: float = 4.0e4  # leaving the operating range: the step's reward is -penalty, trial ends
    q: tuple[float, float, float, float] = (200.0, 1.0, 50.0, 1.0)  # diag(Q) of eq. (41)
    p: tuple[float, float] = (2.0, 2.0)  # diag(P) of eq. (41)
    # The four initial states of Section VI-B.1, row after row (trial k starts from row k % 4):
    # the corners [+-1, 0, +-1, 0] of the operating range, farthest from the goal.
    s0: tuple[float, ...] = (
        *(1.0, 0.0, 1.0, 0.0),
        *(1.0, 0.0, -1.0, 0.0),
        *(-1.0, 0.0, 1.0, 0.0),
        *(-1.0, 0.0, -1.0, 0.0),
    )
    # RK4 substeps per dt. The friction makes the system stiff: at q2 = 0 and zero speed the fastest
    # mode of M^-1 (b + F_c / v_s) decays at about 2700 1/s. 80 substeps (h = 0.625 ms) put
    # h * lambda at 1.7, inside RK4's stability limit of 2.78 everywhere in the state space (the
    # smallest eigenvalue of M is at q2 = 0).
    substeps: int = dataclasses.field(default=80, metadata=dict(static=True))
    # steps per trial: 10 s / dt
    steps: int = dataclasses.field(default=200, metadata=dict(static=True))


def _inertia_constants(params: ManipulatorParams):
    """P1, P2, P3 of the mass matrix."""
    m1, m2 = params.mass
    c1, c2 = params.com
    i1, i2 = params.inertia
    l1 = params.length[0]
    return m1 * c1**2 + m2 * l1**2 + i1, m2 * c2**2 + i2, m2 * l1 * c2


def mass_matrix(s: jax.Array, params: ManipulatorParams) -> jax.Array:
    """M(q) of the state s (depends on psi2 only), shape (2, 2)."""
    p1, p2, p3 = _inertia_constants(params)
    c = jnp.cos(s[2])
    m11 = p1 + p2 + 2.0 * p3 * c
    m12 = p2 + p3 * c
    m22 = p2 + jnp.zeros_like(c)
    return jnp.stack([jnp.stack([m11, m12]), jnp.stack([m12, m22])])


def state_derivative(s: jax.Array, a: jax.Array, params: ManipulatorParams) -> jax.Array:
    """ds/dt for s = [psi1, psi1_dot, psi2, psi2_dot] and torques a (shape (2,)), a as given."""
    p1, p2, p3 = _inertia_constants(params)
    v1, v2 = s[1], s[3]
    c, sn = jnp.cos(s[2]), jnp.sin(s[2])
    m11 = p1 + p2 + 2.0 * p3 * c
    m12 = p2 + p3 * c
    m22 = p2
    b1, b2 = params.viscous
    f1, f2 = params.coulomb
    vs = params.coulomb_speed
    # right-hand side tau - C(q, q_dot) q_dot - F(q_dot)
    r1 = a[0] + p3 * sn * (2.0 * v1 * v2 + v2 * v2) - b1 * v1 - f1 * jnp.tanh(v1 / vs)
    r2 = a[1] - p3 * sn * v1 * v1 - b2 * v2 - f2 * jnp.tanh(v2 / vs)
    # closed-form 2x2 solve; det = P1 P2 - P3^2 cos^2 q2 > 0 for any physical parameters
    det = m11 * m22 - m12 * m12
    acc1 = (m22 * r1 - m12 * r2) / det
    acc2 = (m11 * r2 - m12 * r1) / det
    return jnp.stack([v1, acc1, v2, acc2])


def dynamics(s: jax.Array, a: jax.Array, params: ManipulatorParams) -> jax.Array:
    """One control step: saturate a, integrate with RK4 substeps, bound the speeds.

    Pure physics: no termination logic (see ``terminal``), angles not wrapped.
    """
    a = jnp.clip(a, -params.a_max, params.a_max)
    h = params.dt / params.substeps
    speed = jnp.array([False, True, False, True])

    def substep(_, s):
        s = rk4(state_derivative, s, a, params, h)
        return jnp.where(speed, jnp.clip(s, -params.max_speed, params.max_speed), s)

    # a loop, not unrolled: 80 substeps of 4 evaluations would make a large program
    return jax.lax.fori_loop(0, params.substeps, substep, s)


def reward(s: jax.Array, a: jax.Array, params: ManipulatorParams) -> jax.Array:
    """Eq. (41) on the state the step started from and the saturated action applied in it (the
    penalty for leaving the operating range is added by ``step``, which knows the next state)."""
    a = jnp.clip(a, -params.a_max, params.a_max)
    return quadratic_reward(s, a, jnp.asarray(params.q), jnp.asarray(params.p))


def terminal(s: jax.Array, params: ManipulatorParams) -> jax.Array:
    """Whether s lies outside the operating range, |psi| > angle_limit on either joint."""
    return jnp.any(jnp.abs(jnp.stack([s[0], s[2]])) > params.angle_limit)


def terminal_projection(points: jax.Array, params: ManipulatorParams):
    """Known terminal states for initialising a critic (Section VI-B): every point with a joint
    angle on or beyond the edge of the operating range, moved just past the edge; and which
    points those are."""
    lim = params.angle_limit
    angles = points[:, jnp.array([0, 2])]
    at_edge = jnp.abs(angles) >= lim * (1.0 - 1e-6)
    pushed = jnp.where(at_edge, jnp.sign(angles) * lim * 1.001, angles)
    return points.at[:, 0].set(pushed[:, 0]).at[:, 2].set(pushed[:, 1]), jnp.any(at_edge, axis=1)


class Manipulator:
    """Gymnax-style functional interface: ``reset`` and ``step`` are pure."""

    name = "manipulator"
    state_dim = 4
    action_dim = 2
    params_type = ManipulatorParams
    state_names = ("psi1", "psi1_dot", "psi2", "psi2_dot")
    state_units = ("rad", "rad/s", "rad", "rad/s")
    action_names = ("tau1", "tau2")
    action_units = ("N m", "N m")
    start_states = 4  # trials cycle through the four corners (reset's ``trial`` % 4)

    def default_params(self) -> ManipulatorParams:
        return ManipulatorParams()

    def periodic(self) -> tuple[bool, ...]:
        """Which state components are angles wrapped to [-pi, pi): none, the range is +-1.2 rad."""
        return (False, False, False, False)

    def reset(
        self, key: jax.Array, params: ManipulatorParams, trial=0
    ) -> tuple[jax.Array, EnvState]:
        """Start at rest in corner ``trial % 4`` of ``params.s0`` (``trial`` may be traced)."""
        del key  # deterministic: the corners are visited in turn
        corners = jnp.reshape(jnp.asarray(params.s0, dtype=jnp.result_type(float)), (4, 4))
        s = corners[jnp.asarray(trial, jnp.int32) % 4]
        return s, EnvState(s=s, t=jnp.zeros((), jnp.int32))

    def step(self, key, state: EnvState, action, params: ManipulatorParams):
        """Eq. (41) on (s_k, a_k); -penalty instead and ``done`` if s_{k+1} leaves the range.

        ``info["terminal"]`` (a bool array) says whether s_{k+1} is a terminal state; ``done`` is
        that or the end of the 10 s trial.
        """
        del key  # deterministic system
        action = jnp.reshape(jnp.asarray(action, dtype=state.s.dtype), (2,))
        s_next = dynamics(state.s, action, params)
        out = terminal(s_next, params)
        r = jnp.where(out, -params.penalty, reward(state.s, action, params)).astype(state.s.dtype)
        t = state.t + 1
        done = out | (t >= params.steps)
        return s_next, EnvState(s=s_next, t=t), r, done, {"terminal": out}

    dynamics = staticmethod(dynamics)
    reward = staticmethod(reward)
    terminal = staticmethod(terminal)
    terminal_projection = staticmethod(terminal_projection)
