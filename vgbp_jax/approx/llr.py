"""Local linear regression over a fixed-size sample memory, eqs. (20)-(22).

The memory holds N samples (x_i | y_i) in fixed-shape arrays with a validity mask, so it can live
inside a jitted, vmapped scan while it fills. A query selects the K nearest valid samples under the
scaled distance ||diag(W) (x_i - q)|| and fits the affine model of eq. (21) by ridge-regularised
least squares. Inputs are expressed relative to the query (x_i - q, angles wrapped), so that

    y ~ beta [x - q; 1],   beta = Y Xw^T (X Xw^T + ridge I)^-1,

with Xw the neighbour inputs weighted by their validity. The prediction at q (eq. (22)) is the last
column of beta, and the other columns are the local Jacobian dy/dx (for the process model, the
blocks beta_s and beta_a of eq. (32)). Centring at the query keeps the normal equations well scaled
and lets the angle be wrapped per neighbour, so a fit across +-pi is as good as anywhere else.

Memory management (the paper leaves it to its reference [6]); ``replace`` chooses what a new
sample overwrites once all N slots are full:

- ``nearest``: the stored sample closest to the new one (scaled distance), which keeps the memory
  spread over every region the system has visited (the "least relevant sample" rule of public LLR
  implementations);
- ``fifo``: the oldest sample;
- ``random``: a uniformly drawn slot.

Until the memory is full every rule fills the next free slot.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from vgbp_jax.envs.base import wrap_difference

REPLACEMENT_RULES = ("nearest", "fifo", "random")


class LLRMemory(NamedTuple):
    """Samples stored column-wise, as the memory matrix M of Section IV-A: x is n x N, y is m x N.

    The column layout keeps every per-sample operation of a query (offsets, distances) a
    vectorised pass over N contiguous values.
    """

    x: Float[Array, "n N"]
    y: Float[Array, "m N"]
    valid: Bool[Array, " N"]
    count: Int[Array, ""]  # samples inserted so far


def init(n_slots: int, n_in: int, n_out: int, dtype=None) -> LLRMemory:
    dtype = dtype or jnp.result_type(float)
    return LLRMemory(
        jnp.zeros((n_in, n_slots), dtype),
        jnp.zeros((n_out, n_slots), dtype),
        jnp.zeros(n_slots, bool),
        jnp.zeros((), jnp.int32),
    )


def offsets(x: Float[Array, "n N"], q: Float[Array, " n"], periodic: Sequence[bool]):
    """x_i - q, with the components flagged in the static ``periodic`` wrapped to [-pi, pi)
    (both x_i and q are assumed wrapped already)."""
    rows = [x[j] - q[j] for j in range(x.shape[0])]
    return jnp.stack(
        [wrap_difference(r) if per else r for r, per in zip(rows, periodic, strict=True)]
    )


def scaled_sq_distance(
    x: Float[Array, "n N"], q: Float[Array, " n"], w: Float[Array, " n"], periodic: Sequence[bool]
) -> Float[Array, " N"]:
    """||diag(W) (x_i - q)||^2, the neighbour-selection metric.

    Summed row by row without materialising the n x N offsets: with the stacked form XLA:CPU
    fused the distance into the following top_k badly (about 10 times slower, measured).
    """
    total = None
    for j, per in enumerate(periodic):
        r = x[j] - q[j]
        r = wrap_difference(r) if per else r
        term = jnp.square(w[j] * r)
        total = term if total is None else total + term
    return total


def nearest(
    mem: LLRMemory, q: Float[Array, " n"], w: Float[Array, " n"], k: int, periodic: Sequence[bool]
):
    """Indices of the K nearest valid samples and a 0/1 weight (0 for empty slots picked while the
    memory holds fewer than K samples)."""
    d2 = jnp.where(mem.valid, scaled_sq_distance(mem.x, q, w, periodic), jnp.inf)
    _, idx = jax.lax.top_k(-d2, k)
    return idx, mem.valid[idx].astype(mem.x.dtype)


def fit(
    dx: Float[Array, "n K"],
    y: Float[Array, "m K"],
    weight: Float[Array, " K"],
    ridge: Float[Array, ""],
) -> Float[Array, "m n1"]:
    """Eq. (21) with a ridge: beta = Y W X^T (X W X^T + ridge I)^-1, with X = [dx; 1] (eq. (20))
    and W = diag(weight) the validity of each neighbour."""
    x = jnp.concatenate([dx, jnp.ones_like(dx[:1])], axis=0)  # (n+1) x K
    xw = x * weight
    gram = xw @ x.T + ridge * jnp.eye(x.shape[0], dtype=x.dtype)
    return jnp.linalg.solve(gram, xw @ y.T).T  # gram is symmetric: beta^T = gram^-1 Xw Y^T


def query(
    mem: LLRMemory,
    q: Float[Array, " n"],
    w: Float[Array, " n"],
    k: int,
    ridge: Float[Array, ""],
    periodic: Sequence[bool],
) -> Float[Array, "m n1"]:
    """Local affine model around q: columns 0..n-1 are dy/dx, the last is the prediction at q."""
    idx, weight = nearest(mem, q, w, k, periodic)
    return fit(offsets(mem.x[:, idx], q, periodic), mem.y[:, idx], weight, ridge)


def predict(beta: Float[Array, "m n1"], dx: Float[Array, " n"]) -> Float[Array, " m"]:
    """Eq. (22) for an input at offset dx from the query the model was fitted around."""
    return beta[:, :-1] @ dx + beta[:, -1]


def insert_slot(
    mem: LLRMemory,
    x: Float[Array, " n"],
    w: Float[Array, " n"],
    periodic: Sequence[bool],
    rule: str,
    key: jax.Array,
) -> Int[Array, ""]:
    """The slot a new sample goes to: the next free one, else the one the replacement rule picks."""
    n_slots = mem.valid.shape[0]
    if rule == "fifo":
        victim = mem.count % n_slots
    elif rule == "random":
        victim = jax.random.randint(key, (), 0, n_slots)
    elif rule == "nearest":
        victim = jnp.argmin(scaled_sq_distance(mem.x, x, w, periodic))
    else:
        raise ValueError(f"unknown replacement rule {rule!r}")
    return jnp.where(mem.count < n_slots, mem.count, victim).astype(jnp.int32)


def insert(
    mem: LLRMemory,
    x: Float[Array, " n"],
    y: Float[Array, " m"],
    w: Float[Array, " n"],
    periodic: Sequence[bool],
    rule: str,
    key: jax.Array,
    enabled: Bool[Array, ""] | bool = True,
) -> LLRMemory:
    """Store (x | y); ``enabled`` False leaves the memory unchanged (masked steps)."""
    slot = insert_slot(mem, x, w, periodic, rule, key)
    keep = jnp.asarray(enabled)
    return LLRMemory(
        mem.x.at[:, slot].set(jnp.where(keep, x, mem.x[:, slot])),
        mem.y.at[:, slot].set(jnp.where(keep, y, mem.y[:, slot])),
        mem.valid.at[slot].set(mem.valid[slot] | keep),
        mem.count + keep.astype(jnp.int32),
    )
