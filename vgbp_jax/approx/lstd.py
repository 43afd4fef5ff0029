"""LSTD(lambda), eqs. (36)-(39), accumulated once per trial.

Within a trial the critic's parameters are fixed (the paper updates theta at the end of each trial),
so the T rank-one updates of eqs. (37)-(38) collapse into one matrix product per trial:

    A <- A + E^T (Phi - gamma Phi'),    b <- b + E^T r,

where row k of Phi, Phi' and E holds phi(s_k), phi(s_{k+1}) and the eligibility trace e_k of eq.
(36). The traces restart at every trial: e_k = sum_{j<=k} (lambda gamma)^(k-j) m_j phi(s_j), with
m_j the mask of steps that happened (0 after a terminal state).

Two solvers give theta = A^-1 b (eq. (39)): ``solve`` factorises A anew every trial, as written;
``woodbury`` carries A^-1 and updates it with the Sherman-Morrison-Woodbury identity for the rank-T
change of the trial, which replaces a p x p factorisation by matrix products and a T x T solve.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, Float

SOLVERS = ("woodbury", "solve")


class LSTDState(NamedTuple):
    """``matrix`` is A for the ``solve`` solver and A^-1 for ``woodbury``."""

    matrix: Float[Array, "p p"]
    b: Float[Array, " p"]
    theta: Float[Array, " p"]


def init(p: int, a0: Float[Array, ""], solver: str, dtype=None) -> LSTDState:
    """A_0 = a0 I and b_0 = 0 (Section VI-A.4); theta = A_0^-1 b_0 = 0."""
    eye = jnp.eye(p, dtype=dtype or jnp.result_type(float))
    matrix = a0 * eye if solver == "solve" else eye / a0
    zeros = jnp.zeros(p, eye.dtype)
    return LSTDState(matrix, zeros, zeros)


def trace_matrix(lam_gamma: Float[Array, ""], steps: int, dtype=None) -> Float[Array, "T T"]:
    """L with L[k, j] = (lambda gamma)^(k-j) for j <= k, so that E = L Phi is eq. (36) unrolled."""
    k = jnp.arange(steps)
    lag = k[:, None] - k[None, :]
    return jnp.where(lag >= 0, jnp.power(lam_gamma, jnp.maximum(lag, 0)), 0.0).astype(
        dtype or jnp.result_type(float)
    )


def traces(phi: Float[Array, "T p"], lam_gamma: Float[Array, ""]) -> Float[Array, "T p"]:
    """Eq. (36) over one trial with e_{-1} = 0: e_k = lambda gamma e_{k-1} + phi(s_k)."""
    return trace_matrix(lam_gamma, phi.shape[0], phi.dtype) @ phi


def trial_statistics(
    phi: Float[Array, "T p"],
    phi_next: Float[Array, "T p"],
    r: Float[Array, " T"],
    mask: Float[Array, " T"],
    gamma: Float[Array, ""],
    lam: Float[Array, ""],
    bootstrap: Float[Array, " T"],
):
    """The factors of one trial's eqs. (37)-(38): E (T x p), D = Phi - gamma Phi' (T x p), E^T r.

    ``mask`` zeroes steps after the trial ended; ``bootstrap`` is 0 where s_{k+1} is terminal, so no
    value is bootstrapped from it.
    """
    phi = phi * mask[:, None]
    e = traces(phi, lam * gamma) * mask[:, None]
    d = phi - (gamma * bootstrap * mask)[:, None] * phi_next
    return e, d, e.T @ (r * mask)


def update(state: LSTDState, e, d, eb, solver: str) -> LSTDState:
    """Eqs. (37)-(39) for one trial: add E^T D to A and E^T r to b, then theta = A^-1 b."""
    b = state.b + eb
    if solver == "solve":
        a = state.matrix + e.T @ d  # eq. (37), summed over the trial
        return LSTDState(a, b, jnp.linalg.solve(a, b))  # eq. (39)
    # Woodbury: (A + U V^T)^-1 = C - C U (I + V^T C U)^-1 V^T C with C = A^-1, U = E^T, V = D^T,
    # applied to the trial's rows in chunks: each chunk is an exact rank-c update, and a c x c
    # capacitance system costs c^3 where one of the whole trial would cost T^3 (XLA:CPU's
    # triangular solves dominated the update at T = 100; measured).
    c = state.matrix
    for lo in range(0, e.shape[0], WOODBURY_CHUNK):
        c = woodbury(c, e[lo : lo + WOODBURY_CHUNK].T, d[lo : lo + WOODBURY_CHUNK].T)
    return LSTDState(c, b, c @ b)


# Keep this small: besides the cost, LAPACK factorisations of about 50 x 50 and more, run by two
# XLA:CPU host devices at once, hang (measured: chunks of 50 and 100 hang on two devices, 20 does
# not; the per-trial 400 x 400 solve of the "solve" solver hangs too, see docs/paper-gaps.md).
WOODBURY_CHUNK = 20


def woodbury(c: Float[Array, "p p"], u: Float[Array, "p r"], v: Float[Array, "p r"]):
    """(A + U V^T)^-1 from C = A^-1 by the Sherman-Morrison-Woodbury identity."""
    cu = c @ u
    vc = v.T @ c
    cap = jnp.eye(u.shape[1], dtype=c.dtype) + v.T @ cu
    return c - (cu @ jnp.linalg.inv(cap)) @ vc
