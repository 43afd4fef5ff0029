"""VGBP-Plan (``vgbp-plan``, beyond the paper): VGBP-LSTD's critic and process model, with the
one-step action choice of eq. (26) replaced by an H-step plan through the learned model.

At every step the agent improves an H-step action sequence by ``plan.iterations`` iterations of
iLQR (agents/ilqr.py) through the LLR process model's local linear models (eq. (32), queried
along the plan), with the reward eq. (41) along the way and gamma^H V(s_H) from the RBF critic
(eqs. (23), (34)) at the horizon, expanded to second order (its Hessian weighted by
``plan.curvature``). It applies the plan's first action with the paper's exploration, eq. (31),
and keeps the rest, shifted by one step with 0 appended, as the next step's starting plan (a warm
start; each trial starts from the zero plan). Learning is VGBP-LSTD's: the model stores every
transition (Algorithm 1 line 10), the critic learns by LSTD(lambda) once per trial (eqs. (36)-(39)).

The greedy policy plans the same way without exploration, with one fixed draw of the candidate
perturbations: along a greedy test trial it carries its plan from step to step (``greedy_step``),
for a policy map it starts every state from the zero plan.

H = 1, one iteration, ``plan.curvature = 0``: from the zero plan this is eq. (42) with dV/ds taken
at the model's prediction f(s, 0) (VGBP takes it at s; tests/agents/test_plan.py checks the
reduction).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from vgbp_jax.agents import ilqr
from vgbp_jax.agents.base import Agent, Transition, explore, gaussian_draw
from vgbp_jax.agents.components import make_critic, process_model
from vgbp_jax.approx import llr


class PlanState(NamedTuple):
    critic: Any  # lstd.LSTDState
    model: llr.LLRMemory
    plan: jax.Array  # (H, n_a): the warm start of the next step's plan


def shift(actions: jax.Array) -> jax.Array:
    """The plan one step on: its first action applied, 0 appended at the horizon."""
    return jnp.concatenate([actions[1:], jnp.zeros_like(actions[:1])])


def make(static: dict[str, Any], env) -> Agent:
    """Build the planning agent for ``env`` from the static settings (``plan.horizon``,
    ``plan.iterations``, ``plan.candidates`` and VGBP-LSTD's critic and model keys)."""
    n_a, horizon = env.action_dim, static["plan.horizon"]
    iterations = static["plan.iterations"]
    candidates, search_every = static["plan.candidates"], static["plan.search_every"]
    # (C + 1) H model queries a step: their k-NN searches by the compiled kernel's k-d tree
    critic, model = make_critic(static, env), process_model(static, env, search=True)

    def problem(hp) -> ilqr.Problem:
        env_p, c = hp["env"], hp["plan"]
        q, p = jnp.asarray(env_p.q), jnp.asarray(env_p.p)
        return ilqr.Problem(hp["gamma"], q, p, env_p.a_max, c["step"], c["regularisation"])

    def terminal(state: PlanState, hp):
        """V's expansion at s_H: dV/ds by eq. (34), d2V/ds2 (by differentiation) times
        ``plan.curvature``."""

        def expand(s):
            hess = jax.hessian(lambda x: critic.value(state.critic, x, hp))(s)
            return critic.gradient(state.critic, s, hp), hp["plan"]["curvature"] * hess

        return expand

    def planned(state: PlanState, s, start, z, n_iter: int, hp, search: bool = True):
        """The best of ``start`` and C perturbed copies of it, start + spread a_max z (z: C x H x
        n_a standard normal), refined by ``n_iter`` iLQR iterations; without ``search``, ``start``
        alone refined."""

        memory = model.prepared(state.model, hp)  # (C + 1) H queries before it changes

        def linearise(x, u):
            return model.linearise(memory, x, u, hp)

        def value(x):
            return critic.value(state.critic, x, hp)

        pr, a_max = problem(hp), hp["env"].a_max
        if search:
            moved = jnp.clip(start + hp["plan"]["spread"] * a_max * z, -a_max, a_max)
            traj = ilqr.best_of(linearise, value, s, jnp.concatenate([start[None], moved]), pr)
        else:
            traj = ilqr.rollout(linearise, s, start)
        expand = terminal(state, hp)
        actions = ilqr.iteration(traj, expand, pr)
        return ilqr.plan(linearise, expand, s, actions, n_iter - 1, pr)

    def init(key, hp):
        del key
        dtype = hp["gamma"].dtype
        return PlanState(critic.init(hp), model.init(hp), jnp.zeros((horizon, n_a), dtype))

    def act(state: PlanState, s, noise, k, hp):
        def plan_now(search: bool):
            return lambda: planned(state, s, state.plan, noise["plans"], iterations, hp, search)

        if search_every == 1:
            actions = plan_now(True)()
        else:  # the candidates every search_every-th step (k is the same for every run: a branch)
            actions = jax.lax.cond(k % search_every == 0, plan_now(True), plan_now(False))
        x = hp["explore"]
        a = explore(actions[0], noise["z"], k, x["sigma"], x["every"], hp["env"].a_max)  # (31)
        return a, state._replace(plan=shift(actions))

    def greedy_step(state: PlanState, s, hp):
        """The plan's first action without exploration; the candidates one fixed draw, so that
        the greedy policy is a function of (state, s)."""
        actions = planned(state, s, state.plan, fixed_perturbations(s.dtype), iterations, hp)
        return actions[0], state._replace(plan=shift(actions))

    def greedy(state: PlanState, s, hp):  # for policy maps: from the zero plan
        return greedy_step(state._replace(plan=jnp.zeros_like(state.plan)), s, hp)[0]

    def fixed_perturbations(dtype):
        return jax.random.normal(jax.random.PRNGKey(0), (candidates, horizon, n_a), dtype)

    def draw(key, hp):
        k_step, k_plans = jax.random.split(key)
        dtype = hp["gamma"].dtype
        plans = jax.random.normal(k_plans, (candidates, horizon, n_a), dtype)
        return {**gaussian_draw(k_step, n_a, dtype), "plans": plans}

    def observe(state: PlanState, tr: Transition, noise, hp):
        """Algorithm 1 line 10 (the model sample) and the critic's per-step learning, if any."""
        critic_state, _ = critic.observe(state.critic, tr, noise["u"], hp)
        return state._replace(
            critic=critic_state, model=model.insert(state.model, tr, noise["u"], hp)
        )

    def end_of_trial(state: PlanState, traj: Transition, hp):
        critic_state = critic.end_of_trial(state.critic, traj, hp)
        return state._replace(critic=critic_state, plan=jnp.zeros_like(state.plan))

    return Agent(static["algorithm"], init, draw, act, observe, end_of_trial, greedy, greedy_step)
