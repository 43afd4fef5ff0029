"""Model Learning Actor-Critic, MLAC (Section III-B; Grondman et al. [6]), with LLR actor, critic
and process model (Table II).

The critic and the process model are VGBP-LLR's (agents/components.py); the difference is the
action: MLAC learns an explicit actor, an LLR memory M^A of samples (s_i | a_i) whose local fit is
the policy pi(s) (eq. (22)). Per step, after the critic's update, the policy gradient of eq. (19),

    d rho / d vartheta ~ dV/ds(s_{k+1}) beta^P_a(s_k, a_k) d pi(s_k) / d vartheta,

moves the stored actions of the K nearest actor samples to s_k by alpha_a times
g = dV/ds beta^P_a (eq. (18), with d pi / d a_i taken as 1 for each neighbour as in [6]), clipped
to the action bounds, and the visit adds the sample (s_k | sat(pi(s_k) + alpha_a g))
(docs/paper-gaps.md).
The actor has no eligibility trace (Table II: lambda = 0). Exploration is VGBP's, eq. (31).

Choices the paper leaves open: dV/ds is the critic's slope at the observed next state, and
beta^P_a comes from the model queried at the applied (s_k, a_k) after this step's sample went in;
eq. (19) is followed as written, without the reward's own action term.

The public MLAC code of [6]'s first author (``acrl_actorcritic.cpp``) differs from eq. (19) in
three details, each a setting (defaults: eq. (19)):

- ``actor.reward_term``: the gradient of the one-step objective r(s, a) + gamma V(s') in a,
  g = dr/da (s_k, pi(s_k)) + gamma dV/ds beta^P_a, instead of dV/ds beta^P_a;
- ``actor.saturation_margin``: beta^P_a taken as 0 when |pi(s_k)| exceeds this fraction of the
  action bound in any component (the code of [6] uses 0.92), so that a saturated policy is moved
  back by the reward term alone instead of being pushed further into the bound;
- ``actor.store = "applied"``: the visit stores the applied action a_k (with its exploration)
  moved by alpha_a g, instead of pi(s_k) moved by alpha_a g.

Together with ``actor.gradient_at = "predicted"`` they are the actor update of [6]'s code, and
with ``actor.extrapolate = critic.extrapolate = false`` (llr.no_extrapolation) its LLR's
"robust" queries (``sweeps/pendulum-mlac-ref.toml``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from vgbp_jax.agents import rates
from vgbp_jax.agents.base import Agent, Transition, explore, gaussian_draw
from vgbp_jax.agents.components import make_critic, memory_spec, process_model
from vgbp_jax.approx import llr


class Actor(NamedTuple):
    memory: llr.LLRMemory  # x: states (d x N), y: actions (n_a x N)
    opt: Any  # the actor's learning-rate state
    action: jax.Array  # pi(s) in the state last acted in
    neighbours: jax.Array  # its K nearest actor samples
    weight: jax.Array


class MLACState(NamedTuple):
    critic: Any  # components.LLRCriticState (mlac) or lstd.LSTDState (mlac-lstd)
    actor: Actor
    model: llr.LLRMemory


def make(static: dict[str, Any], env) -> Agent:
    d, n_a = env.state_dim, env.action_dim
    gradient_at = static["actor.gradient_at"]
    reward_term, store = static["actor.reward_term"], static["actor.store"]
    spec = memory_spec(
        static,
        "actor",
        env.periodic(),
        n_a,
        extrapolate=static["actor.extrapolate"],
        robust_nearest=static["actor.robust_nearest"],
    )
    critic, model = make_critic(static, env), process_model(static, env)

    def tx(hp):
        return rates.transformation(
            hp["actor"], static["actor.schedule"], static["actor.schedule_steps"]
        )

    def policy(mem: llr.LLRMemory, s, hp):
        """pi(s): the actor's local affine fit at s (eq. (22)), saturated; and its neighbours."""
        x = hp["actor"]
        beta, idx, weight = llr.query_with_neighbours(spec, mem, s, x["scaling"], x["ridge"])
        a_max = hp["env"].a_max
        return jnp.clip(beta[:, d], -a_max, a_max), idx, weight

    def policy_gradient(dv_ds, beta_a, s, a, hp):
        """Eq. (19), d rho / d pi ~ dV/ds beta^P_a; with ``actor.reward_term`` the gradient of
        r(s, a) + gamma V(s') in a, dr/da + gamma dV/ds beta^P_a, as in the code of [6]."""
        if not reward_term:
            return dv_ds @ beta_a
        dr_da = jax.grad(env.reward, argnums=1)(s, a, hp["env"])
        return dr_da + hp["gamma"] * (dv_ds @ beta_a)

    def init(key, hp):
        del key
        dtype = hp["gamma"].dtype
        mem = llr.init(spec, dtype)
        params = {"memory": mem.y, "new": jnp.zeros(n_a, dtype)}
        actor = Actor(
            mem,
            tx(hp).init(params),
            jnp.zeros(n_a, dtype),
            jnp.zeros(spec.neighbours, jnp.int32),
            jnp.zeros(spec.neighbours, dtype),
        )
        return MLACState(critic.init(hp), actor, model.init(hp))

    def greedy(state: MLACState, s, hp):
        return policy(state.actor.memory, s, hp)[0]

    def draw(key, hp):
        return gaussian_draw(key, n_a, hp["gamma"].dtype)

    def act(state: MLACState, s, noise, k, hp):
        _, critic_state = critic.visit(state.critic, s, hp)  # remembers V(s) for the TD error
        a, idx, weight = policy(state.actor.memory, s, hp)
        actor = state.actor._replace(action=a, neighbours=idx, weight=weight)
        x = hp["explore"]
        a = explore(a, noise["z"], k, x["sigma"], x["every"], hp["env"].a_max)  # eq. (31)
        return a, state._replace(critic=critic_state, actor=actor)

    def observe(state: MLACState, tr: Transition, noise, hp):
        critic_state, dv_ds = critic.observe(state.critic, tr, noise["u"], hp)
        mem_p = model.insert(state.model, tr, noise["u"], hp)
        actor = state.actor
        a_max = hp["env"].a_max
        if gradient_at == "predicted":  # at s' = f(s_k, pi(s_k)) as in [6]
            s_pred, beta_a = model.predict(mem_p, tr.s, actor.action, hp)
            dv_ds = critic.gradient(critic_state, s_pred, hp)
        else:
            beta_a = model.input_jacobian(mem_p, tr.s, tr.a, hp)
        saturated = jnp.any(jnp.abs(actor.action) > hp["actor"]["saturation_margin"] * a_max)
        beta_a = jnp.where(saturated, 0.0, beta_a)
        g = policy_gradient(dv_ds, beta_a, tr.s, actor.action, hp)
        g = tr.mask * g
        mem = actor.memory
        stored = tr.a if store == "applied" else actor.action
        x = hp["actor"]
        # As [6]'s code: the new sample's slot (and its insertion steps, with the action before
        # its step), then the step, then the write.
        mem, slot, measure = llr.admit(
            spec,
            mem,
            tr.s,
            stored,
            actor.neighbours,
            actor.weight,
            x["scaling"],
            x["ridge"],
            noise["u"],
            tr.mask > 0,
        )
        # Eq. (18): the K neighbours of s_k and the new sample move along g.
        direction = {
            "memory": jnp.zeros_like(mem.y).at[:, actor.neighbours].add(g[:, None] * actor.weight),
            "new": g,
        }
        params = {"memory": mem.y, "new": stored}
        params, opt = rates.ascend(tx(hp), params, direction, actor.opt)
        mem = mem._replace(y=jnp.clip(params["memory"], -a_max, a_max))
        new = jnp.clip(params["new"], -a_max, a_max)
        mem = llr.write(mem, slot, tr.s, new, tr.mask > 0, measure)
        return MLACState(critic_state, actor._replace(memory=mem, opt=opt), mem_p)

    def end_of_trial(state: MLACState, traj: Transition, hp):
        return state._replace(critic=critic.end_of_trial(state.critic, traj, hp))

    return Agent(static["algorithm"], init, draw, act, observe, end_of_trial, greedy)
