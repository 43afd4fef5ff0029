"""Sarsa(lambda) with a linear Q-function over normalised RBFs (Sections III-A and VI-A.3).

Q(s, a) = theta_a^T phi_b(s) for each action a of a discrete set ({-3, 0, 3} V), with one copy of
the 20 x 20 RBF grid per action (p = 3 x 400 = 1200). The TD error eq. (10), accumulating traces
eq. (13) (or, with ``critic.trace = "replacing"``, e = max(gamma lambda e, dQ/dtheta) as in GRL's
Sarsa) and the step eq. (14), with the learning rate as an optax transformation; epsilon-greedy
action selection with epsilon = max(eps_min, decay^(trial - 1)) (eq. (43)).

The update needs a_{k+1}, which is chosen after observing s_{k+1} with the parameters before the
update (the standard Sarsa order). So ``observe`` only stores the transition, and ``act`` in
s_{k+1} first picks a_{k+1} and then applies eqs. (10)-(14) for the stored transition. After the
last step of a trial the loop still calls ``act``, which completes the last update. A terminal
s_{k+1} is not bootstrapped from.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from vgbp_jax.agents import rates
from vgbp_jax.agents.base import Agent, Transition
from vgbp_jax.approx import rbf


class Pending(NamedTuple):
    """The transition waiting for a_{k+1}: phi_b(s_k), the index of a_k, r_{k+1}, and flags."""

    phi: jax.Array
    action: jax.Array
    r: jax.Array
    terminal: jax.Array
    mask: jax.Array  # 0: nothing pending (start of a trial, or a step after a terminal state)


class SarsaState(NamedTuple):
    theta: jax.Array  # (actions, p)
    trace: jax.Array  # (actions, p), eq. (13)
    opt: Any
    pending: Pending
    trial: jax.Array  # trials completed, for eq. (43)


def epsilon(trial: jax.Array, eps_min: jax.Array, decay: jax.Array) -> jax.Array:
    """Eq. (43): epsilon = max(eps_min, decay^(trial - 1)), with ``trial`` counted from 1."""
    return jnp.maximum(eps_min, jnp.power(decay, trial - 1.0))


def td_error(r, q_next, q, gamma, terminal):
    """Eq. (10): delta = r + gamma Q(s', a') - Q(s, a), with no bootstrap from a terminal s'."""
    return r + gamma * (1.0 - terminal) * q_next - q


def make(static: dict[str, Any], env) -> Agent:
    counts = static["critic.rbf.counts"]
    p = math.prod(counts)
    actions = jnp.asarray(static["actions"])
    n_actions = len(static["actions"])
    replacing = static["critic.trace"] == "replacing"

    def grid(hp):
        c = hp["critic"]["rbf"]
        return rbf.make_grid(counts, c["low"], c["high"], env.periodic(), c["low"].dtype)

    def tx(hp):
        c = hp["critic"]
        return rates.transformation(c, static["critic.schedule"], static["critic.schedule_steps"])

    def no_pending(dtype):
        zero = jnp.zeros((), dtype)
        return Pending(jnp.zeros(p, dtype), jnp.zeros((), jnp.int32), zero, zero, zero)

    def init(key, hp):
        del key
        dtype = hp["gamma"].dtype
        theta = jnp.zeros((n_actions, p), dtype)
        return SarsaState(
            theta,
            jnp.zeros_like(theta),
            tx(hp).init(theta),
            no_pending(dtype),
            jnp.zeros((), dtype),
        )

    def q_values(theta, phi):
        """Eq. (23) per action: Q(s, a_j) = theta_j^T phi_b(s)."""
        return theta @ phi

    def greedy(state: SarsaState, s, hp):
        q = q_values(state.theta, rbf.features(grid(hp), s))
        return actions[jnp.argmax(q)][None].astype(s.dtype)

    def draw(key, hp):
        k_u, k_j = jax.random.split(key)
        return {
            "u": jax.random.uniform(k_u, (), hp["gamma"].dtype),
            "j": jax.random.randint(k_j, (), 0, n_actions),
        }

    def update(state: SarsaState, q_next, hp):
        """Eqs. (10), (13), (14) for the pending transition, given Q(s_{k+1}, a_{k+1})."""
        c, pend = hp["critic"], state.pending
        q = state.theta[pend.action] @ pend.phi
        delta = pend.mask * td_error(pend.r, q_next, q, hp["gamma"], pend.terminal)
        grad = jax.nn.one_hot(pend.action, n_actions, dtype=pend.phi.dtype)[:, None] * pend.phi
        decayed = hp["gamma"] * c["lambda"] * state.trace
        # eq. (13) accumulates; a replacing trace (GRL's Sarsa) caps each feature's trace at its
        # current activation, so a state held for many steps cannot build up a trace above 1
        new = jnp.maximum(decayed, grad) if replacing else decayed + grad
        trace = jnp.where(pend.mask > 0, new, state.trace)
        theta, opt = rates.ascend(tx(hp), state.theta, delta * trace, state.opt)
        return state._replace(theta=theta, trace=trace, opt=opt)

    def act(state: SarsaState, s, noise, k, hp):
        del k
        x = hp["explore"]
        phi = rbf.features(grid(hp), s)
        q = q_values(state.theta, phi)
        explore = noise["u"] < epsilon(state.trial + 1.0, x["epsilon_min"], x["epsilon_decay"])
        j = jnp.where(explore, noise["j"], jnp.argmax(q)).astype(jnp.int32)
        state = update(state, q[j], hp)
        state = state._replace(pending=state.pending._replace(phi=phi, action=j))
        return actions[j][None].astype(s.dtype), state

    def observe(state: SarsaState, tr: Transition, noise, hp):
        del noise, hp
        pend = state.pending._replace(r=tr.r, terminal=tr.terminal, mask=tr.mask)
        return state._replace(pending=pend)

    def end_of_trial(state: SarsaState, traj: Transition, hp):
        del traj
        dtype = hp["gamma"].dtype
        return state._replace(
            trace=jnp.zeros_like(state.trace), pending=no_pending(dtype), trial=state.trial + 1.0
        )

    return Agent("sarsa", init, draw, act, observe, end_of_trial, greedy)
