"""H-step planning by iterative LQR (iLQR/DDP) through local linear models; not in the paper.

VGBP looks one step ahead: it maximises eq. (26), r(s, a) + gamma V(f(s, a)), and linearises
it (eqs. (29)-(30)). The planner looks H steps ahead. A plan u_0 .. u_{H-1} from s_0 is scored by
the discounted return of the paper's criterion (eq. (3)) cut at the horizon and closed by the
critic, as eq. (26) is for H = 1:

    J(u) = sum_{t<H} gamma^t r(s_t, u_t) + gamma^H V(s_H),   s_{t+1} = f(s_t, u_t),

with r the quadratic reward eq. (41). The process model gives at every (s_t, u_t) a local linear
model, s_{t+1} ~ f(s_t, u_t) + A_t ds + B_t du (for the LLR model, eq. (32): A_t = I + beta^P_s,
B_t = beta^P_a). One iteration:

1. ``rollout``: the plan through the model, with the local model at every step (H queries);
2. ``backward``: from the critic's quadratic expansion at s_H back to s_0, the Bellman backup of
   eq. (26) on quadratic models (``q_expansion``), each stage's Q maximised over the action box
   (``stage_policy``): du_t = k_t + K_t ds_t;
3. ``improve``: the new plan u_t + step k_t + K_t ds_t, ds propagated by the local models.

For a linear model, a quadratic reward and a quadratic terminal value the first iteration gives
the exact optimum (one Newton step on a quadratic), so the first action is the LQR action (a test
checks it against a Riccati iteration). With H = 1, no curvature of V and one iteration from the
zero plan it is eq. (42) with dV/ds at the model's prediction f(s, 0) (``stage_policy`` with
Q_u = gamma B^T dV/ds and -Q_uu = 2 P).

Only the unrolled Cholesky of the LLR fits is used to solve (no LAPACK call inside the step loop).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from vgbp_jax.approx.llr import spd_solve


class Problem(NamedTuple):
    """The numbers of one planning problem: discount, eq. (41)'s diag(Q) and diag(P), the action
    bound, the step size of ``improve`` and the regularisation mu added to -Q_uu."""

    gamma: jax.Array
    q: jax.Array
    p: jax.Array
    a_max: jax.Array
    step: jax.Array
    regularisation: jax.Array


class Trajectory(NamedTuple):
    """A nominal plan with its predicted states and the local models along it."""

    states: jax.Array  # (H + 1, d): s_0 .. s_H
    actions: jax.Array  # (H, n_a)
    a: jax.Array  # (H, d, d): ds_{t+1} / ds_t
    b: jax.Array  # (H, d, n_a): ds_{t+1} / du_t


def rollout(linearise: Callable, s0: jax.Array, actions: jax.Array) -> Trajectory:
    """The plan through the model: ``linearise(s, u) -> (s_next, A, B)`` at every step."""

    def step(s, u):
        s_next, a, b = linearise(s, u)
        return s_next, (s, a, b)

    s_h, (states, a, b) = jax.lax.scan(step, s0, actions)
    return Trajectory(jnp.concatenate([states, s_h[None]]), actions, a, b)


def reward_expansion(s: jax.Array, u: jax.Array, q: jax.Array, p: jax.Array):
    """Eq. (41)'s derivatives, r = -s^T Q s - u^T P u: r_s = -2 Q s, r_u = -2 P u, r_ss = -2 Q,
    r_uu = -2 P (and r_su = 0). Written out, not differentiated: the reward saturates u, and a
    planned action on the bound would get half a derivative from the clip."""
    return -2.0 * q * s, -2.0 * p * u, -2.0 * jnp.diag(q), -2.0 * jnp.diag(p)


def q_expansion(r_terms, a, b, w_s, w_ss, gamma):
    """The quadratic model of Q_t(s, u) = r(s, u) + gamma W_{t+1}(f(s, u)) around the nominal,
    eq. (26)'s right-hand side with W_{t+1} quadratic and f linear: (Q_s, Q_u, Q_ss, Q_uu, Q_us)."""
    r_s, r_u, r_ss, r_uu = r_terms
    return (
        r_s + gamma * a.T @ w_s,
        r_u + gamma * b.T @ w_s,
        r_ss + gamma * a.T @ w_ss @ a,
        r_uu + gamma * b.T @ w_ss @ b,
        gamma * b.T @ w_ss @ a,
    )


def curvature(q_uu: jax.Array, mu: jax.Array) -> jax.Array:
    """-Q_uu + mu I, shifted further where needed to be positive definite (so each stage has a
    maximum): by the Gershgorin bound on its smallest eigenvalue, up to a small floor. A concave
    stage (-Q_uu = 2 P + ...) keeps its curvature unchanged."""
    n = q_uu.shape[0]
    h = -q_uu + mu * jnp.eye(n, dtype=q_uu.dtype)
    diag = jnp.diag(h)
    radius = jnp.sum(jnp.abs(h), axis=1) - jnp.abs(diag)
    floor = 1e-6 * (1.0 + jnp.max(jnp.abs(diag)))
    shift = jnp.maximum(floor - jnp.min(diag - radius), 0.0)
    return h + shift * jnp.eye(n, dtype=h.dtype)


def stage_policy(q_u, q_us, h, u, a_max):
    """The maximiser of the stage's quadratic Q over du, du = k + K ds with k = h^-1 Q_u and
    K = h^-1 Q_us (h = -Q_uu, regularised), within the action box: k is cut so that u + k stays in
    [-a_max, a_max], and a component cut so gets no feedback (the rule of box-constrained DDP;
    exact for a single action)."""
    k = spd_solve(h, q_u[:, None])[:, 0]
    gain = spd_solve(h, q_us)
    target = u + k
    free = jnp.abs(target) < a_max
    return jnp.clip(target, -a_max, a_max) - u, gain * free[:, None]


def value_backup(q_terms, h, k, gain):
    """W_t's quadratic model under du = k + K ds (Q_uu taken as -h): W_s = Q_s + K^T Q_uu k +
    K^T Q_u + Q_us^T k, W_ss = Q_ss + K^T Q_uu K + K^T Q_us + Q_us^T K."""
    q_s, q_u, q_ss, _, q_us = q_terms
    w_s = q_s - gain.T @ h @ k + gain.T @ q_u + q_us.T @ k
    w_ss = q_ss - gain.T @ h @ gain + gain.T @ q_us + q_us.T @ gain
    return w_s, 0.5 * (w_ss + w_ss.T)


def backward(traj: Trajectory, v_s: jax.Array, v_ss: jax.Array, pr: Problem):
    """From V's expansion (v_s, v_ss) at s_H back to s_0: the stage policies (k_t, K_t) and the
    quadratic model (W_s, W_ss) of the planned return at s_0."""

    def stage(carry, xs):
        w_s, w_ss = carry
        s, u, a, b = xs
        q_terms = q_expansion(reward_expansion(s, u, pr.q, pr.p), a, b, w_s, w_ss, pr.gamma)
        h = curvature(q_terms[3], pr.regularisation)
        k, gain = stage_policy(q_terms[1], q_terms[4], h, u, pr.a_max)
        return value_backup(q_terms, h, k, gain), (k, gain)

    xs = (traj.states[:-1], traj.actions, traj.a, traj.b)
    (w_s, w_ss), (k, gain) = jax.lax.scan(stage, (v_s, v_ss), xs, reverse=True)
    return k, gain, w_s, w_ss


def improve(traj: Trajectory, k: jax.Array, gain: jax.Array, pr: Problem) -> jax.Array:
    """The new plan u_t + step k_t + K_t ds_t, saturated, with ds_{t+1} = A_t ds_t + B_t du_t
    (the local models; the next iteration or step rolls the new plan out through the model)."""

    def stage(ds, xs):
        u, k, gain, a, b = xs
        du = jnp.clip(u + pr.step * k + gain @ ds, -pr.a_max, pr.a_max) - u
        return a @ ds + b @ du, u + du

    ds0 = jnp.zeros_like(traj.states[0])
    _, actions = jax.lax.scan(stage, ds0, (traj.actions, k, gain, traj.a, traj.b))
    return actions


def planned_return(traj: Trajectory, v_h: jax.Array, pr: Problem) -> jax.Array:
    """J(u) of the plan: sum_t gamma^t r(s_t, u_t) (eq. (41)) + gamma^H V(s_H)."""
    s, u = traj.states[:-1], traj.actions
    r = -(jnp.sum(pr.q * s * s, axis=-1) + jnp.sum(pr.p * u * u, axis=-1))
    discount = pr.gamma ** jnp.arange(u.shape[0], dtype=r.dtype)
    return jnp.sum(discount * r) + pr.gamma ** u.shape[0] * v_h


def best_of(linearise: Callable, value: Callable, s0, candidates, pr: Problem) -> Trajectory:
    """The candidate plan (C, H, n_a) of the highest J, rolled out (C H model queries)."""
    trajs = jax.vmap(lambda u: rollout(linearise, s0, u))(candidates)
    scores = jax.vmap(lambda tr: planned_return(tr, value(tr.states[-1]), pr))(trajs)
    return jax.tree.map(lambda x: x[jnp.argmax(scores)], trajs)


def iteration(traj: Trajectory, terminal: Callable, pr: Problem) -> jax.Array:
    """One iLQR iteration on a rolled-out plan: expand V at s_H (``terminal(s) -> (dV/ds,
    d2V/ds2)``), back up, improve."""
    k, gain, _, _ = backward(traj, *terminal(traj.states[-1]), pr)
    return improve(traj, k, gain, pr)


def plan(linearise: Callable, terminal: Callable, s0, actions, iterations: int, pr: Problem):
    """``iterations`` (static) iLQR iterations from the plan ``actions`` (H, n_a)."""

    def one(_, u):
        return iteration(rollout(linearise, s0, u), terminal, pr)

    return jax.lax.fori_loop(0, iterations, one, actions)
