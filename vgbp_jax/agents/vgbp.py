"""Value-Gradient Based Policy (Section V, Algorithm 1) with an LLR process model and either
critic of the paper: VGBP-LSTD (RBFs and LSTD(lambda), Section VI-A.4) or VGBP-LLR (an LLR critic
with a learning rate, Section V-B).

Per step (Algorithm 1, lines 4-17): the transition (s_k, a_k | s_{k+1}) goes into the process-model
memory M^P (line 10) and the critic learns from it (per step for the LLR critic); the model is then
queried at s_{k+1} (lines 12-13) for the input Jacobian beta^P_a, and the action solves eq. (30).
For the quadratic reward (41) that is eq. (42),

    a = 1/2 gamma P^-1 (dV/ds(s_{k+1}) beta^P_a)^T,

followed by exploration and saturation, eq. (31). dV/ds is theta^T dphi/ds (eq. (34)) for the
RBF critic and the local slope beta^C_s of eq. (33) for the LLR critic. The model is queried at
action 0, since the action is what is being chosen; beta^P_a is the local slope of the next state
in the action there.

Per trial: the LSTD critic is updated once at the end of the trial from the whole trajectory, eqs.
(36)-(39) (Section VI-A.4: "updated at the end of every trial").
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from vgbp_jax.agents.base import Agent, Transition, explore, gaussian_draw
from vgbp_jax.agents.components import make_critic, process_model
from vgbp_jax.approx import llr
from vgbp_jax.envs.base import wrap_periodic


class VGBPState(NamedTuple):
    critic: Any  # lstd.LSTDState or components.LLRCriticState
    model: llr.LLRMemory
    last_action: jax.Array  # a_k, for querying the model around the current operating point


def greedy_action(
    dv_ds: jax.Array, beta_a: jax.Array, gamma: jax.Array, p: jax.Array, a_max: jax.Array
) -> jax.Array:
    """Eq. (42) (eq. (30) for the quadratic reward (41) with diagonal P), then saturation:
    -dR/da = 2 P a = gamma dV/ds beta^P_a  =>  a = 1/2 gamma P^-1 (dV/ds beta^P_a)^T."""
    return jnp.clip(0.5 * gamma * (dv_ds @ beta_a) / p, -a_max, a_max)


def linearised_q(dv_ds, beta_a, a, gamma, p):
    """Eq. (29) up to terms free of a, for the reward (41): -a^T P a + gamma dV/ds beta^P_a a."""
    return -jnp.sum(p * a * a, axis=-1) + gamma * (a @ (dv_ds @ beta_a))


def snap(a: jax.Array, actions: jax.Array) -> jax.Array:
    """The element of a discrete (1-D) action set nearest to a."""
    return actions[jnp.argmin(jnp.abs(actions - a[0]))][None]


def make(static: dict[str, Any], env) -> Agent:
    """Build the VGBP agent (``vgbp-lstd`` or ``vgbp-llr``) for ``env`` from the static settings.

    ``action.selection`` chooses how eq. (26) is maximised: ``linearised``, the paper's eq. (30)
    (eq. (42) in closed form), or ``grid``, eq. (26) itself over a grid of actions, with the
    next state from the model's local fit, s' = s + P(s, a_q) + beta^P_a (a - a_q), the reward
    function and the critic's value at s' (exactly for the RBF critic; from its local fit at
    s'(a_q) for the LLR critic). ``action.set`` non-empty restricts the actions to that discrete
    set (Sarsa's {-3, 0, 3}); exploration then moves to the set element nearest to the noisy action.
    """
    n_a = env.action_dim
    query_action = static["model.query_action"]
    critic, model = make_critic(static, env), process_model(static, env)
    selection = static.get("action.selection", "linearised")
    discrete = tuple(static.get("action.set", ()))
    points = static.get("action.grid_points", 61)

    def init(key, hp):
        del key
        return VGBPState(
            critic=critic.init(hp),
            model=model.init(hp),
            last_action=jnp.zeros(n_a, hp["gamma"].dtype),
        )

    def candidates(s, hp):
        if discrete:
            return jnp.asarray(discrete, s.dtype)[:, None]
        axis = jnp.linspace(-1.0, 1.0, points, dtype=s.dtype)
        mesh = jnp.meshgrid(*([axis] * n_a), indexing="ij")  # a product grid over the dimensions
        return jnp.stack([m.reshape(-1) for m in mesh], -1) * hp["env"].a_max

    def action(state: VGBPState, s, dv_ds, hp):
        """Eq. (42) with beta^P_a queried at (s, a_q), a_q = 0 or a_k (``model.query_action``);
        or eq. (26) over a grid or a discrete set (``action.selection``, ``action.set``)."""
        a_q = state.last_action if query_action == "previous" else jnp.zeros(n_a, s.dtype)
        env_p = hp["env"]
        if selection == "linearised" and not discrete:
            beta_a = model.input_jacobian(state.model, s, a_q, hp)
            return greedy_action(dv_ds, beta_a, hp["gamma"], env_p.p, env_p.a_max)
        cand = candidates(s, hp)
        if selection == "linearised":  # eq. (29) over the discrete set
            beta_a = model.input_jacobian(state.model, s, a_q, hp)
            q = linearised_q(dv_ds, beta_a, cand, hp["gamma"], env_p.p)
            return cand[jnp.argmax(q)]
        s_q, beta_a = model.predict(state.model, s, a_q, hp)
        nexts = jax.vmap(lambda a: s_q + beta_a @ (a - a_q))(cand)
        nexts = wrap_periodic(nexts, jnp.asarray(env.periodic()))
        values = critic.values_near(state.critic, s_q, nexts, hp)
        rewards = jax.vmap(lambda a: env.reward(s, a, env_p))(cand)
        return cand[jnp.argmax(rewards + hp["gamma"] * values)]

    def greedy(state: VGBPState, s, hp):
        return action(state, s, critic.gradient(state.critic, s, hp), hp)

    def draw(key, hp):
        return gaussian_draw(key, n_a, hp["gamma"].dtype)

    def act(state: VGBPState, s, noise, k, hp):
        dv_ds, critic_state = critic.visit(state.critic, s, hp)
        state = state._replace(critic=critic_state)
        x = hp["explore"]
        a = action(state, s, dv_ds, hp)
        a = explore(a, noise["z"], k, x["sigma"], x["every"], hp["env"].a_max)  # eq. (31)
        if discrete:
            a = snap(a, jnp.asarray(discrete, a.dtype))
        return a, state

    def observe(state: VGBPState, tr: Transition, noise, hp):
        """Algorithm 1 line 10 (the model sample) and the critic's per-step learning."""
        critic_state, _ = critic.observe(state.critic, tr, noise["u"], hp)
        mem = model.insert(state.model, tr, noise["u"], hp)
        return VGBPState(critic_state, mem, tr.a)

    def end_of_trial(state: VGBPState, traj: Transition, hp):
        return state._replace(critic=critic.end_of_trial(state.critic, traj, hp))

    return Agent(static["algorithm"], init, draw, act, observe, end_of_trial, greedy)
