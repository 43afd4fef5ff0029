"""The learning components the model-learning agents share: the LLR process model and the critics.

VGBP and MLAC "differ only in the action selection" (Section VI-A.2), so the process model and the
critics are written once here and combined by the agents:

- ``ProcessModel``: the LLR model of eq. (32), learning from every transition;
- ``Critic``: a value function with its state gradient, in two kinds:
  ``lstd_critic`` (normalised RBFs, LSTD(lambda) once per trial, eqs. (23)-(25), (34)-(39)) and
  ``llr_critic`` (an LLR memory of (s, V) samples learning by TD(lambda) with a learning rate,
  eqs. (15)-(17), eq. (33)).

Each component is a bundle of pure functions over its own state pytree, like the agents.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from vgbp_jax import native
from vgbp_jax.agents import rates
from vgbp_jax.agents.base import Transition
from vgbp_jax.approx import llr, lstd, rbf
from vgbp_jax.envs.base import wrap_periodic


def memory_spec(
    static: dict[str, Any], prefix: str, periodic, outputs: int, **rules
) -> llr.LLRSpec:
    """The LLR memory that the settings ``PREFIX.*`` describe (``model``, ``critic`` or
    ``actor``; Tables II and IV), with the compiled k-NN kernel as its neighbour selection (the
    same indices as ``lax.top_k``, faster); ``rules``: the spec's fields that only some memories
    have settings for (``extrapolate``, ``robust_nearest``)."""
    return llr.LLRSpec(
        slots=static[f"{prefix}.memory"],
        neighbours=static[f"{prefix}.neighbours"],
        periodic=tuple(periodic),
        outputs=outputs,
        replace=static[f"{prefix}.replace"],
        metric=static[f"{prefix}.metric"],
        refit=static[f"{prefix}.refit"],
        select=native.smallest_k,
        **rules,
    )


class ProcessModel(NamedTuple):
    """The LLR process model: s_{k+1} - s_k ~ beta^P [s_k; a_k; 1] (eq. (32)), Table II."""

    init: Callable[[Any], llr.LLRMemory]
    insert: Callable[[llr.LLRMemory, Transition, Any, Any], llr.LLRMemory]
    input_jacobian: Callable[[llr.LLRMemory, jax.Array, jax.Array, Any], jax.Array]
    predict: Callable[[llr.LLRMemory, jax.Array, jax.Array, Any], tuple[jax.Array, jax.Array]]
    # (s_{k+1} predicted, A = d s_{k+1} / d s, B = d s_{k+1} / d a) at (s, a), for the planner
    linearise: Callable[[llr.LLRMemory, jax.Array, jax.Array, Any], tuple]
    # the memory ready for many queries before it changes (llr.prepared), for the planner
    prepared: Callable[[llr.LLRMemory, Any], llr.LLRMemory] = lambda mem, hp: mem


def process_model(static: dict[str, Any], env, search: bool = False) -> ProcessModel:
    """The LLR process model of Table II; or, with ``model.kind = "exact"`` (not in the paper, a
    diagnostic), the simulator's own one-step map: its local fit is the exact Jacobian of
    s_{k+1} - s_k (wrapped) at the query point, and nothing is stored. With it, VGBP-LSTD's
    20-seed pendulum run learned no faster (README): what limits its learning speed is the
    critic, not the model.

    ``search``: the k-NN search by the compiled kernel's k-d tree of the memory
    (``native.nearest``: the same neighbours), for the planner's hundreds of queries a step."""
    if static["model.kind"] == "exact":
        return exact_model(env)
    d, n_a = env.state_dim, env.action_dim
    state_periodic = jnp.asarray(env.periodic())
    # inputs (s, a), the action not an angle; outputs s_{k+1} - s_k
    rules = {"search": native.nearest, "prepare": native.prepare} if search else {}
    spec = memory_spec(static, "model", env.periodic() + (False,) * n_a, d, **rules)

    def init(hp):
        return llr.init(spec, hp["gamma"].dtype)

    def insert(mem, tr: Transition, u, hp):
        """Algorithm 1 line 10: store (s_k, a_k | s_{k+1} - s_k). The model predicts the state
        *difference*, wrapped, so a transition across +-pi is a small step, not a 2 pi jump.
        ``model.refit`` and the redundancy rules update its K neighbours first (llr.admit)."""
        m = hp["model"]
        x = jnp.concatenate([tr.s, tr.a])
        y = wrap_periodic(tr.s_next - tr.s, state_periodic)
        return llr.insert(spec, mem, x, y, m["scaling"], u, tr.mask > 0, ridge=m["ridge"])

    def local_fit(mem, s, a, hp):
        """Eq. (32) around (s, a): [beta^P_s | beta^P_a | predicted s_{k+1} - s_k]."""
        m = hp["model"]
        q = jnp.concatenate([s, a])
        return llr.query(spec, mem, q, m["scaling"], m["ridge"])

    def input_jacobian(mem, s, a, hp):
        """beta^P_a = d s_{k+1} / d a (eq. (32)) of the local fit around (s, a), d x n_a."""
        return local_fit(mem, s, a, hp)[:, d : d + n_a]

    def predict(mem, s, a, hp):
        """(s_{k+1} predicted by eq. (32) at (s, a), beta^P_a there)."""
        beta = local_fit(mem, s, a, hp)
        return wrap_periodic(s + beta[:, -1], state_periodic), beta[:, d : d + n_a]

    def linearise(mem, s, a, hp):
        return local_linear_model(s, local_fit(mem, s, a, hp), state_periodic)

    def prepared(mem, hp):
        return llr.prepared(spec, mem, hp["model"]["scaling"])

    return ProcessModel(init, insert, input_jacobian, predict, linearise, prepared)


def local_linear_model(s, beta, state_periodic):
    """Eq. (32)'s local fit [beta^P_s | beta^P_a | predicted s_{k+1} - s_k] as a model of the
    next state: (s_{k+1} wrapped, A = I + beta^P_s, B = beta^P_a)."""
    d = s.shape[0]
    a = jnp.eye(d, dtype=beta.dtype) + beta[:, :d]
    return wrap_periodic(s + beta[:, -1], state_periodic), a, beta[:, d:-1]


def exact_model(env) -> ProcessModel:
    """The process model as the simulator knows it: [beta^P_s | beta^P_a | s_{k+1} - s_k] at the
    query point, by forward-mode differentiation of ``env.dynamics``, in the layout of the LLR
    model's local fit (eq. (32), the state difference wrapped), so the agents use it unchanged."""
    d = env.state_dim
    state_periodic = jnp.asarray(env.periodic())

    def local_fit(s, a, hp):
        def difference(x):
            return wrap_periodic(env.dynamics(x[:d], x[d:], hp["env"]) - x[:d], state_periodic)

        x = jnp.concatenate([s, a])
        return jnp.concatenate([jax.jacfwd(difference)(x), difference(x)[:, None]], axis=1)

    def init(hp):  # an empty one-slot memory: the agents' state keeps its structure
        return llr.init(llr.LLRSpec(1, 1, (False,) * (d + env.action_dim), d), hp["gamma"].dtype)

    def insert(mem, tr, u, hp):
        return mem

    def input_jacobian(mem, s, a, hp):
        return local_fit(s, a, hp)[:, d:-1]

    def predict(mem, s, a, hp):
        beta = local_fit(s, a, hp)
        return wrap_periodic(s + beta[:, -1], state_periodic), beta[:, d:-1]

    def linearise(mem, s, a, hp):
        return local_linear_model(s, local_fit(s, a, hp), state_periodic)

    return ProcessModel(init, insert, input_jacobian, predict, linearise)


class Critic(NamedTuple):
    """A state-value function V(s) and what it learns from.

    - ``init(hp) -> state``
    - ``visit(state, s, hp) -> (dV/ds, state)``: the gradient at the state the agent acts in; the
      state may cache what the next ``observe`` needs about s (so it is not looked up twice)
    - ``gradient(state, s, hp) -> dV/ds``: the same without the cache (greedy-policy evaluations)
    - ``observe(state, transition, u, hp) -> (state, dV/ds(s_{k+1}))``: per-step learning, with
      the gradient at the next state under the parameters before this step's update (``u`` is a
      uniform draw for a random memory-replacement rule)
    - ``end_of_trial(state, trajectory, hp) -> state``: per-trial learning
    - ``value(state, s, hp) -> V(s)``
    - ``values_near(state, centre, points, hp) -> V(points)``: values at several points near
      ``centre`` (candidate next states), exactly for the RBF critic and from the local fit at
      ``centre`` for the LLR critic (one lookup instead of one per point)
    """

    init: Callable
    visit: Callable
    gradient: Callable
    observe: Callable
    end_of_trial: Callable
    value: Callable
    values_near: Callable


def lstd_critic(static: dict[str, Any], env) -> Critic:
    """V = theta^T phi(s) over a normalised RBF grid (eqs. (23)-(25)), theta from LSTD(lambda)
    at the end of every trial (eqs. (36)-(39); Section VI-A.4).

    ``critic.terminal_init`` (Sections VI-B and VIII: "giving the known terminal states a very low
    initial value"): the critic starts as if it had seen, once, a terminal transition from every
    RBF centre on the edge of the operating range, moved just past it, with the terminal reward
    -penalty and no successor: A_0 += w Phi_T^T Phi_T, b_0 += w Phi_T^T r_T, with w =
    ``critic.terminal_weight`` (the number of such visits the prior is worth). The optimistic
    value 0 stays everywhere else.
    """
    counts = static["critic.rbf.counts"]
    p = math.prod(counts)
    solver = static["critic.solver"]
    terminal_init = static["critic.terminal_init"]
    per_step = static["critic.timing"] == "step"

    def grid(hp):
        c = hp["critic"]["rbf"]
        return rbf.make_grid(counts, c["low"], c["high"], env.periodic(), c["low"].dtype)

    def init(hp):
        state = lstd.init(p, hp["critic"]["a0"], solver, hp["gamma"].dtype)
        if terminal_init:
            state = terminal_prior(state, hp)
        return LSTDStepState(state, jnp.zeros(p, state.b.dtype)) if per_step else state

    def terminal_prior(state, hp):
        g, env_p = grid(hp), hp["env"]
        points, known = env.terminal_projection(g.centres, env_p)
        phi = jax.vmap(lambda s: rbf.features(g, s))(points) * known[:, None]
        phi = phi * jnp.sqrt(hp["critic"]["terminal_weight"])  # how many visits the prior is worth
        r = jnp.full(points.shape[0], -env_p.penalty, phi.dtype)
        return lstd.update(state, phi, phi, phi.T @ r, solver)

    def theta(state):
        return state.lstd.theta if per_step else state.theta

    def gradient(state, s, hp):
        return rbf.value_gradient(theta(state), grid(hp), s)  # eq. (34)

    def visit(state, s, hp):
        return gradient(state, s, hp), state

    def observe(state, tr: Transition, u, hp):
        del u
        grad_next = gradient(state, tr.s_next, hp)
        if per_step:
            state = step_update(state, tr, hp)
        return state, grad_next

    def step_update(state: LSTDStepState, tr: Transition, hp):
        """Eqs. (36)-(39) after every step (``critic.timing = "step"``, the alternative the paper
        found less steady): e_k = lambda gamma e_{k-1} + phi(s_k), a rank-one Sherman-Morrison
        update of A^-1, b += e_k r_{k+1}, theta = A^-1 b."""
        g = grid(hp)
        phi = rbf.features(g, tr.s) * tr.mask
        d = phi - hp["gamma"] * (1.0 - tr.terminal) * tr.mask * rbf.features(g, tr.s_next)
        e = hp["gamma"] * hp["critic"]["lambda"] * state.trace + phi
        c = lstd.woodbury(state.lstd.matrix, e[:, None], d[:, None])
        b = state.lstd.b + e * tr.r
        return LSTDStepState(lstd.LSTDState(c, b, c @ b), e)

    def end_of_trial(state, traj: Transition, hp):
        """Eqs. (36)-(39) over the trial, then theta = A^-1 b (the per-trial critic update)."""
        if per_step:
            return state._replace(trace=jnp.zeros_like(state.trace))  # traces restart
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
        return lstd.update(state, e, dmat, eb, solver)

    def value(state, s, hp):
        return rbf.value(theta(state), grid(hp), s)

    def values_near(state, centre, points, hp):
        del centre
        return jax.vmap(lambda x: value(state, x, hp))(points)

    return Critic(init, visit, gradient, observe, end_of_trial, value, values_near)


class LSTDStepState(NamedTuple):
    """The LSTD critic updated after every step: its statistics and the running trace."""

    lstd: lstd.LSTDState
    trace: Float[Array, " p"]


class LLRCriticState(NamedTuple):
    """The critic memory M^C of samples (s_i | V_i), eligibility traces over its slots, the
    learning-rate state, and the lookup of the state last acted in (its value and neighbours)."""

    memory: llr.LLRMemory
    trace: Float[Array, " N"]
    opt: Any
    value: Float[Array, ""]
    neighbours: jax.Array  # K slot indices of the nearest samples to that state
    weight: Float[Array, " K"]  # 1 for a valid neighbour, 0 for an empty slot


def llr_critic(static: dict[str, Any], env) -> Critic:
    """The LLR critic of [6] (Section V-B): V(s) = beta^C [s; 1] fitted to the K nearest samples
    (eq. (33)), so dV/ds = beta^C_s.

    Per step (eqs. (15)-(17) with samples for parameters): the TD error
    delta = r + gamma V(s_{k+1}) - V(s_k) (eq. (15)); replacing traces over the samples, e <-
    gamma lambda e, then e_i = 1 for the K neighbours of s_k (eq. (16), with dV(s_k)/dV_i taken
    as 1 for each neighbour, as in [6]); the stored values move along delta e with the learning rate
    (eq. (17)); and the visit adds the sample (s_k | V(s_k) + delta) with trace 1, or with
    ``critic.insert = "eligible"`` the sample (s_k | V(s_k)) with trace 1 before the step, which
    moves it to V(s_k) + alpha delta, as the LLR of [6]'s public code and GRL's do
    (docs/paper-gaps.md).
    An empty memory predicts 0: the same optimistic start as LSTD's b_0 = 0, since all rewards are
    negative. Traces restart each trial.
    """
    d = env.state_dim
    schedule, sched_steps = static["critic.schedule"], static["critic.schedule_steps"]
    periodic = env.periodic()
    per_trial = static["critic.timing"] == "trial"
    spec = memory_spec(
        static,
        "critic",
        periodic,
        1,
        extrapolate=static["critic.extrapolate"],
        robust_nearest=static["critic.robust_nearest"],
    )
    # "target": the visit stores V(s_k) + delta; "eligible": it stores V(s_k) as one more
    # eligible sample, so this step's update moves it to V(s_k) + alpha delta ([6]'s code)
    eligible_insert = static["critic.insert"] == "eligible"

    def tx(hp):
        return rates.transformation(hp["critic"], schedule, sched_steps)

    def lookup(mem: llr.LLRMemory, s, hp):
        """(V(s), dV/ds, neighbour slots, weights) of the local fit at s."""
        c = hp["critic"]
        beta, idx, weight = llr.query_with_neighbours(spec, mem, s, c["scaling"], c["ridge"])
        return beta[0, d], beta[0, :d], idx, weight

    def init(hp):
        dtype = hp["gamma"].dtype
        mem = llr.init(spec, dtype)
        return LLRCriticState(
            memory=mem,
            trace=jnp.zeros(spec.slots, dtype),
            opt=tx(hp).init(mem.y),
            value=jnp.zeros((), dtype),
            neighbours=jnp.zeros(spec.neighbours, jnp.int32),
            weight=jnp.zeros(spec.neighbours, dtype),
        )

    def gradient(state: LLRCriticState, s, hp):
        return lookup(state.memory, s, hp)[1]

    def visit(state: LLRCriticState, s, hp):
        v, grad, idx, weight = lookup(state.memory, s, hp)
        return grad, state._replace(value=v, neighbours=idx, weight=weight)

    def observe(state: LLRCriticState, tr: Transition, u, hp):
        if per_trial:  # learn at the end of the trial instead; only look up the next state
            return state, lookup(state.memory, tr.s_next, hp)[1]
        return td_step(state, tr, u, hp)

    def td_step(state: LLRCriticState, tr: Transition, u, hp):
        c = hp["critic"]
        mem = state.memory
        v_next, grad_next, _, _ = lookup(mem, tr.s_next, hp)
        # Eq. (15); state.value is V(s_k), looked up when the agent acted in s_k.
        delta = tr.mask * (tr.r + hp["gamma"] * (1.0 - tr.terminal) * v_next - state.value)
        new_value = (state.value + delta)[None]
        # The visit's slot ([6]'s insertion steps first, where the spec has them: from the
        # memory as it was, with the neighbours of s_k looked up when acting in s_k).
        mem, slot, measure = llr.admit(
            spec,
            mem,
            tr.s,
            new_value,
            state.neighbours,
            state.weight,
            c["scaling"],
            c["ridge"],
            u,
            tr.mask > 0,
        )
        # Eq. (16), replacing traces over the samples near s_k.
        decayed = hp["gamma"] * c["lambda"] * state.trace
        trace = decayed.at[state.neighbours].max(state.weight)
        trace = jnp.where(tr.mask > 0, trace, state.trace)
        if eligible_insert:
            mem = llr.write(mem, slot, tr.s, state.value[None], tr.mask > 0, measure)
            trace = jnp.where(tr.mask > 0, trace.at[slot].set(1.0), trace)
        # Eq. (17) through the learning-rate transformation.
        y, opt = rates.ascend(tx(hp), mem.y, delta * trace[None, :], state.opt)
        mem = mem._replace(y=y)
        if not eligible_insert:
            mem = llr.write(mem, slot, tr.s, new_value, tr.mask > 0, measure)
            trace = jnp.where(tr.mask > 0, trace.at[slot].set(1.0), trace)
        return state._replace(memory=mem, trace=trace, opt=opt), grad_next

    def end_of_trial(state: LLRCriticState, traj: Transition, hp):
        if per_trial:  # ``critic.timing = "trial"``: the trial's TD steps, replayed in order

            def replay(state, tr):
                _, state = visit(state, tr.s, hp)
                return td_step(state, tr, jnp.zeros((), tr.r.dtype), hp)[0], None

            state, _ = jax.lax.scan(replay, state, traj)
        return state._replace(trace=jnp.zeros_like(state.trace))

    def value(state: LLRCriticState, s, hp):
        return lookup(state.memory, s, hp)[0]

    def values_near(state: LLRCriticState, centre, points, hp):
        v, grad, _, _ = lookup(state.memory, centre, hp)
        offsets = jax.vmap(lambda x: llr.offsets(x[:, None], centre, periodic)[:, 0])(points)
        return v + offsets @ grad  # eq. (33) around the centre

    return Critic(init, visit, gradient, observe, end_of_trial, value, values_near)


def make_critic(static: dict[str, Any], env) -> Critic:
    """The critic of the algorithm's registered critic component (agents.ALGORITHMS): the LSTD
    critic's keys include ``critic.solver``, the LLR critic's do not."""
    return lstd_critic(static, env) if "critic.solver" in static else llr_critic(static, env)


__all__ = ["Critic", "ProcessModel", "llr_critic", "lstd_critic", "make_critic", "process_model"]
