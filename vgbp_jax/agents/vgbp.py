"""Value-Gradient Based Policy with an LSTD(lambda) RBF critic and an LLR process model (Section V,
Algorithm 1).

Per step (Algorithm 1, lines 4-17): the transition (s_k, a_k | s_{k+1}) goes into the process-model
memory M^P (line 10); the model is then queried at s_{k+1} (lines 12-13) for the input Jacobian
beta^P_a, and the action solves eq. (30). For the quadratic reward (41) that is eq. (42),

    a = 1/2 gamma P^-1 (dV/ds(s_{k+1}) beta^P_a)^T,

followed by exploration and saturation, eq. (31). The model is queried at action 0, since the action
is what is being chosen; beta^P_a is the local slope of the next state in the action there.

Per trial: the critic is updated once at the end of the trial from the whole trajectory, eqs.
(36)-(39) (Section VI-A.4: "updated at the end of every trial").
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from vgbp_jax.agents.base import Agent, Transition, explore
from vgbp_jax.approx import llr, lstd, rbf
from vgbp_jax.envs.base import wrap_periodic


class VGBPState(NamedTuple):
    critic: lstd.LSTDState
    model: llr.LLRMemory
    last_action: jax.Array  # a_k, for querying the model around the current operating point


def greedy_action(
    dv_ds: jax.Array, beta_a: jax.Array, gamma: jax.Array, p: jax.Array, a_max: jax.Array
) -> jax.Array:
    """Eq. (42) (eq. (30) for the quadratic reward (41) with diagonal P), then saturation:
    -dR/da = 2 P a = gamma dV/ds beta^P_a  =>  a = 1/2 gamma P^-1 (dV/ds beta^P_a)^T."""
    return jnp.clip(0.5 * gamma * (dv_ds @ beta_a) / p, -a_max, a_max)


def make(static: dict[str, Any], env) -> Agent:
    """Build the VGBP-LSTD agent for ``env`` from the static settings (shapes and rules)."""
    d, n_a = env.state_dim, env.action_dim
    counts = static["critic.rbf.counts"]
    p = math.prod(counts)
    n_mem, k_nn = static["model.memory"], static["model.neighbours"]
    rule, solver = static["model.replace"], static["critic.solver"]
    query_action = static["model.query_action"]
    state_periodic = jnp.asarray(env.periodic())
    model_periodic = env.periodic() + (False,) * n_a  # the action is not an angle

    def grid(hp):
        c = hp["critic"]["rbf"]
        return rbf.make_grid(counts, c["low"], c["high"], env.periodic(), c["low"].dtype)

    def init(key, hp):
        del key
        dtype = hp["gamma"].dtype
        return VGBPState(
            critic=lstd.init(p, hp["critic"]["a0"], solver, dtype),
            model=llr.init(n_mem, d + n_a, d, dtype),
            last_action=jnp.zeros(n_a, dtype),
        )

    def model_jacobian(state: VGBPState, s, hp):
        """beta^P_a = d s_{k+1} / d a from the LLR fit of eq. (32), queried at (s, a_q) with a_q = 0
        or a_q = a_k (``model.query_action``)."""
        m = hp["model"]
        a_q = state.last_action if query_action == "previous" else jnp.zeros(n_a, s.dtype)
        q = jnp.concatenate([s, a_q])
        beta = llr.query(state.model, q, m["scaling"], k_nn, m["ridge"], model_periodic)
        return beta[:, d : d + n_a]

    def greedy(state: VGBPState, s, hp):
        dv_ds = rbf.value_gradient(state.critic.theta, grid(hp), s)  # eq. (34)
        env_p = hp["env"]
        return greedy_action(dv_ds, model_jacobian(state, s, hp), hp["gamma"], env_p.p, env_p.a_max)

    def draw(key, hp):
        """One step's random numbers: z ~ N(0, I) for exploration, u ~ U[0, 1) for the memory."""
        k_z, k_u = jax.random.split(key)
        dtype = hp["gamma"].dtype
        return {"z": jax.random.normal(k_z, (n_a,), dtype), "u": jax.random.uniform(k_u, (), dtype)}

    def act(state: VGBPState, s, noise, k, hp):
        a = greedy(state, s, hp)
        x = hp["explore"]
        return explore(a, noise["z"], k, x["sigma"], x["every"], hp["env"].a_max)  # eq. (31)

    def observe(state: VGBPState, tr: Transition, noise, hp):
        """Algorithm 1 line 10: insert (s_k, a_k | s_{k+1} - s_k) into M^P.

        The model predicts the state *difference*, wrapped, so a transition across +-pi is a small
        step, not a 2 pi jump."""
        m = hp["model"]
        x = jnp.concatenate([tr.s, tr.a])
        y = wrap_periodic(tr.s_next - tr.s, state_periodic)
        model = llr.insert(
            state.model, x, y, m["scaling"], model_periodic, rule, noise["u"], tr.mask > 0
        )
        return state._replace(model=model, last_action=tr.a)

    def end_of_trial(state: VGBPState, traj: Transition, hp):
        """Eqs. (36)-(39) over the trial, then theta = A^-1 b (the per-trial critic update)."""
        g = grid(hp)
        feats = jax.vmap(lambda s: rbf.features(g, s))
        e, dmat, eb = lstd.trial_statistics(
            feats(traj.s),
            feats(traj.s_next),
            traj.r,
            traj.mask,
            hp["gamma"],
            hp["critic"]["lambda"],
            1.0 - traj.terminal,
        )
        return state._replace(critic=lstd.update(state.critic, e, dmat, eb, solver))

    return Agent("vgbp-lstd", init, draw, act, observe, end_of_trial, greedy)
