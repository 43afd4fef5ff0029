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
- ``random``: a uniformly drawn slot;
- ``redundant`` / ``misfit``: the sample with the smallest redundancy measure, kept per sample as
  ``LLRMemory.measure`` (``update_redundancy``), as the LLR of [6]'s public code
  (``LocLinReg::insert`` in ``acrl_loclinreg.cpp`` of libacrl): ``redundant`` with its distance
  measure (``measure = 2``, its critic and actor), ``misfit`` with its model-misfit measure
  (``measure = 1``, its process model).

Until the memory is full every rule fills the next free slot.

Two more details of that code are options here (defaults: off): the neighbour search by the L1
distance sum_j |W_j (x_ij - q_j)| (``metric = "l1"``; its ``gsl_blas_dasum`` over the weighted
offsets), and the outputs of the new sample's neighbours replaced by the local fit at their own
inputs when it is inserted (``refit_neighbours``).

A memory's static description (size, K, which inputs are angles, its rules, and the k-NN
selection to use) is one ``LLRSpec``; the traced hyperparameters, the input scaling W and the
ridge, are passed to each call. The selection is a parameter so that this module needs nothing
but JAX: the agents pass the faster compiled kernel of ``vgbp_jax.native``, which returns the same
indices as the default ``smallest_k``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from vgbp_jax.envs.base import wrap_difference

REPLACEMENT_RULES = ("nearest", "fifo", "random")  # the rules that need only the new sample
REDUNDANCY_RULES = ("redundant", "misfit")  # the rules that keep LLRMemory.measure
METRICS = ("euclidean", "l1")
# [6]'s code: a neighbour's measure moves 5% of the way to its measure against each new sample
REDUNDANCY_DECAY = 0.95


def smallest_k(d: Float[Array, " N"], k: int) -> Int[Array, " k"]:
    """The indices of the k smallest entries of d, smallest first, ties by the lower index: the
    default neighbour selection (``lax.top_k`` of -d)."""
    return jax.lax.top_k(-d, k)[1]


@dataclasses.dataclass(frozen=True)
class LLRSpec:
    """What fixes an LLR memory's program: its shapes, the rules of its memory management and
    the k-NN selection. Static (hashable, closed over by the compiled program); the input
    scaling W and the ridge are traced hyperparameters, passed to each call."""

    slots: int  # N, the samples the memory holds
    neighbours: int  # K, the samples a query fits
    periodic: tuple[bool, ...]  # per input component: an angle, whose offsets are wrapped
    outputs: int  # m, the dimension of y
    replace: str = "fifo"  # what a new sample overwrites once full: REPLACEMENT/REDUNDANCY_RULES
    metric: str = "euclidean"  # the neighbour distance, METRICS
    extrapolate: bool = True  # False: [6]'s constant model outside the neighbours' box
    robust_nearest: bool = False  # with extrapolate False: only the nearest sample is eligible
    refit: bool = False  # a new sample's neighbours take the local fit's outputs (``admit``)
    select: Callable[[Array, int], Array] = smallest_k  # the k-NN selection: smallest_k's indices
    # The whole k-NN search in one call, ``search(x, valid, q, w, k=, periodic=, metric=,
    # default=, token=)``, with the indices of ``default`` (distance_key, then select): the
    # compiled kernel's k-d tree (vgbp_jax.native.nearest); None: distance_key, then select.
    search: Callable | None = None
    # Its preparation of a memory for many searches, ``prepare(x, valid, w, k=, periodic=,
    # metric=) -> token`` or None (vgbp_jax.native.prepare; see ``prepared``).
    prepare: Callable | None = None

    @property
    def inputs(self) -> int:
        return len(self.periodic)

    @property
    def redundancy(self) -> bool:
        """Whether the memory keeps a redundancy measure per sample (``REDUNDANCY_RULES``)."""
        return self.replace in REDUNDANCY_RULES

    @property
    def prepares(self) -> bool:
        """Whether an insertion first updates the new sample's neighbours (``admit``)."""
        return self.refit or self.redundancy


class LLRMemory(NamedTuple):
    """Samples stored column-wise, as the memory matrix M of Section IV-A: x is n x N, y is m x N.

    The column layout keeps every per-sample operation of a query (offsets, distances) a
    vectorised pass over N contiguous values.
    """

    x: Float[Array, "n N"]
    y: Float[Array, "m N"]
    valid: Bool[Array, " N"]
    count: Int[Array, ""]  # samples inserted so far
    # the redundancy measure of each sample (the ``redundant`` and ``misfit`` rules); None else
    measure: Float[Array, " N"] | None = None
    # the search's token for x and valid as they are (``prepared``); None else. Every write
    # builds a new memory without it: x and valid are never changed by ``_replace``.
    token: Int[Array, " 2"] | None = None


def init(spec: LLRSpec, dtype=None) -> LLRMemory:
    """An empty memory, with the per-sample measure where ``spec``'s rule keeps one."""
    dtype = dtype or jnp.result_type(float)
    return LLRMemory(
        jnp.zeros((spec.inputs, spec.slots), dtype),
        jnp.zeros((spec.outputs, spec.slots), dtype),
        jnp.zeros(spec.slots, bool),
        jnp.zeros((), jnp.int32),
        jnp.zeros(spec.slots, dtype) if spec.redundancy else None,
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


def scaled_l1_distance(
    x: Float[Array, "n N"], q: Float[Array, " n"], w: Float[Array, " n"], periodic: Sequence[bool]
) -> Float[Array, " N"]:
    """sum_j |W_j (x_ij - q_j)|, the L1 neighbour metric of [6]'s code (``LocLinReg::getOutput``:
    the weighted, wrapped offsets summed by ``gsl_blas_dasum``); row by row as above."""
    total = None
    for j, per in enumerate(periodic):
        r = x[j] - q[j]
        r = wrap_difference(r) if per else r
        term = jnp.abs(w[j] * r)
        total = term if total is None else total + term
    return total


def distance_key(x, q, w, periodic: Sequence[bool], metric: str = "euclidean"):
    """A key ordered as the distance of each x_i to q under ``metric``: the squared scaled
    Euclidean distance (``scaled_sq_distance``) or the scaled L1 distance."""
    if metric == "euclidean":
        return scaled_sq_distance(x, q, w, periodic)
    if metric == "l1":
        return scaled_l1_distance(x, q, w, periodic)
    raise ValueError(f"unknown metric {metric!r}")


def offset_distance(
    dx: Float[Array, "n K"], w: Float[Array, " n"], metric: str = "euclidean"
) -> Float[Array, " K"]:
    """The distance (not squared) of offsets ``dx`` (already wrapped) under ``metric``."""
    if metric == "euclidean":
        return jnp.sqrt(jnp.sum(jnp.square(w[:, None] * dx), axis=0))
    if metric == "l1":
        return jnp.sum(jnp.abs(w[:, None] * dx), axis=0)
    raise ValueError(f"unknown metric {metric!r}")


def nearest(spec: LLRSpec, mem: LLRMemory, q: Float[Array, " n"], w: Float[Array, " n"]):
    """Indices of the K nearest valid samples and a 0/1 weight (0 for empty slots picked while the
    memory holds fewer than K samples)."""

    def full_search(x, valid, q, w):
        d2 = jnp.where(valid, distance_key(x, q, w, spec.periodic, spec.metric), jnp.inf)
        return spec.select(d2, spec.neighbours)

    if spec.search is None:
        idx = full_search(mem.x, mem.valid, q, w)
    else:
        idx = spec.search(
            mem.x, mem.valid, q, w, **_search_settings(spec), default=full_search, token=mem.token
        )
    return idx, mem.valid[idx].astype(mem.x.dtype)


def prepared(spec: LLRSpec, mem: LLRMemory, w: Float[Array, " n"]) -> LLRMemory:
    """``mem`` with its search's token (``spec.prepare``), for many queries before it changes
    (the planner's hundreds a step): the compiled search then checks the memory against its
    k-d tree once, here, instead of at every call. The same neighbours either way. Without a
    ``spec.prepare`` (or where it does not serve), ``mem`` as it is."""
    if spec.prepare is None:
        return mem
    return mem._replace(token=spec.prepare(mem.x, mem.valid, w, **_search_settings(spec)))


def _search_settings(spec: LLRSpec) -> dict:
    """What ``spec.search`` and ``spec.prepare`` are told of the memory's search."""
    return {"k": spec.neighbours, "periodic": spec.periodic, "metric": spec.metric}


def spd_solve(a: Float[Array, "n n"], b: Float[Array, "n m"]) -> Float[Array, "n m"]:
    """Solve a x = b for a small symmetric positive definite a by an unrolled Cholesky.

    n is the LLR input dimension (3 for the pendulum model), so the factorisation is a handful of
    scalar ops that XLA fuses into the step. A LAPACK call per step costs more, and LAPACK custom
    calls inside the step loop are what made multi-device CPU runs hang (see the README).
    """
    n = a.shape[0]
    chol = [[None] * n for _ in range(n)]
    for j in range(n):
        diag = a[j, j] - sum(chol[j][k] ** 2 for k in range(j))
        # The pivot floored relative to the diagonal (eps^2 |a_jj|): a pivot cancelled to nothing
        # would give 1/sqrt(tiny) ~ 1e19 and infinite slopes (measured with a ridge of 1e-12).
        floor = jnp.finfo(a.dtype).eps ** 2 * jnp.abs(a[j, j]) + jnp.finfo(a.dtype).tiny
        chol[j][j] = jnp.sqrt(jnp.maximum(diag, floor))
        for i in range(j + 1, n):
            chol[i][j] = (a[i, j] - sum(chol[i][k] * chol[j][k] for k in range(j))) / chol[j][j]
    z = [None] * n
    for i in range(n):  # forward substitution, L z = b
        z[i] = (b[i] - sum(chol[i][k] * z[k] for k in range(i))) / chol[i][i]
    x = [None] * n
    for i in reversed(range(n)):  # back substitution, L^T x = z
        x[i] = (z[i] - sum(chol[k][i] * x[k] for k in range(i + 1, n))) / chol[i][i]
    return jnp.stack(x)


def fit(
    dx: Float[Array, "n K"],
    y: Float[Array, "m K"],
    weight: Float[Array, " K"],
    ridge: Float[Array, ""],
) -> Float[Array, "m n1"]:
    """Eq. (21), the affine least-squares fit of Y on X = [dx; 1] (eq. (20)), with a small ridge.

    Solved in centred form: with the weighted neighbour means dx_bar and y_bar,
    beta_x = Yc W Xc^T (Xc W Xc^T + ridge I)^-1 on the centred data and the intercept follows from
    the means. For a full-rank neighbourhood this is exactly eq. (21) (an affine fit does not depend
    on where its inputs are centred); centring makes the intercept orthogonal to the slopes, so the
    n x n system is as well conditioned as the data allow, and a direction with no spread among the
    neighbours (all with the same action, say) gets slope 0 from the ridge instead of an arbitrary
    split with the intercept. The covariance is normalised by the total weight, so ``ridge`` is
    relative to the offsets' variance and an empty neighbourhood gives beta = 0.

    Returns [beta_x | y(q)], the slopes and the prediction at the query (dx = 0).
    """
    n = dx.shape[0]
    total = jnp.maximum(jnp.sum(weight), 1.0)
    dx_bar = (dx @ weight) / total
    y_bar = (y @ weight) / total
    xc = (dx - dx_bar[:, None]) * jnp.sqrt(weight)
    yc = (y - y_bar[:, None]) * jnp.sqrt(weight)
    cov = xc @ xc.T / total + ridge * jnp.eye(n, dtype=dx.dtype)
    slopes = spd_solve(cov, xc @ yc.T / total).T  # m x n
    return jnp.concatenate([slopes, (y_bar - slopes @ dx_bar)[:, None]], axis=1)


def query(
    spec: LLRSpec,
    mem: LLRMemory,
    q: Float[Array, " n"],
    w: Float[Array, " n"],
    ridge: Float[Array, ""],
) -> Float[Array, "m n1"]:
    """Local affine model around q: columns 0..n-1 are dy/dx, the last is the prediction at q."""
    return query_with_neighbours(spec, mem, q, w, ridge)[0]


def query_with_neighbours(
    spec: LLRSpec,
    mem: LLRMemory,
    q: Float[Array, " n"],
    w: Float[Array, " n"],
    ridge: Float[Array, ""],
):
    """``query``, and the neighbours it fitted: (beta, slot indices, 0/1 weights). A learner that
    updates the samples near q (the LLR critic's traces, the MLAC actor) needs them.

    ``spec.extrapolate`` False: a query outside the bounding box of its neighbours' inputs (in
    any component) gets the nearest sample's output and zero slopes instead of the affine fit
    (``no_extrapolation``), as the LLR of [6]'s public code does; with ``spec.robust_nearest``
    such a query also returns the weight 1 for that nearest sample only, so a learner updates it
    alone, as that code makes only the nearest sample of a "robust" query eligible."""
    idx, weight = nearest(spec, mem, q, w)
    dx, y = offsets(mem.x[:, idx], q, spec.periodic), mem.y[:, idx]
    beta = fit(dx, y, weight, ridge)
    if not spec.extrapolate:
        first = nearest_of(dx, weight, w, spec.metric)
        beta = no_extrapolation(beta, dx, weight, y[:, first])
        if spec.robust_nearest:
            only_first = (jnp.arange(spec.neighbours) == first).astype(weight.dtype) * weight
            weight = jnp.where(inside_box(dx, weight), weight, only_first)
    return beta, idx, weight


def nearest_of(dx: Float[Array, "n K"], weight: Float[Array, " K"], w, metric: str = "euclidean"):
    """The position among K neighbours (offsets ``dx``, 0/1 ``weight``) of the nearest valid one."""
    # By its distance, not as top_k's idx[0]: reading one element of top_k's indices made XLA:CPU
    # replace its TopK call by a full sort (25x slower; measured).
    if metric == "euclidean":
        d = jnp.sum(jnp.square(w[:, None] * dx), axis=0)
    else:
        d = offset_distance(dx, w, metric)
    return jnp.argmin(jnp.where(weight > 0, d, jnp.inf))


def inside_box(dx: Float[Array, "n K"], weight: Float[Array, " K"]) -> Bool[Array, ""]:
    """Whether the query (dx = 0) lies strictly inside the bounding box of the valid neighbours'
    offsets ``dx``, in every component (the test of [6]'s "robust" queries)."""
    valid = weight > 0
    low = jnp.min(jnp.where(valid, dx, jnp.inf), axis=1)
    high = jnp.max(jnp.where(valid, dx, -jnp.inf), axis=1)
    return jnp.all((low < 0) & (high > 0))


def no_extrapolation(
    beta: Float[Array, "m n1"],
    dx: Float[Array, "n K"],
    weight: Float[Array, " K"],
    y_nearest: Float[Array, " m"],
) -> Float[Array, "m n1"]:
    """beta where the query (dx = 0) lies strictly inside the bounding box of the valid
    neighbours' offsets ``dx``; else the constant model [0 | y_nearest]."""
    inside = inside_box(dx, weight)
    constant = jnp.concatenate([jnp.zeros_like(beta[:, :-1]), y_nearest[:, None]], axis=1)
    return jnp.where(inside, beta, constant)


def predict(beta: Float[Array, "m n1"], dx: Float[Array, " n"]) -> Float[Array, " m"]:
    """Eq. (22) for an input at offset dx from the query the model was fitted around."""
    return beta[:, :-1] @ dx + beta[:, -1]


def insert_slot(
    spec: LLRSpec,
    mem: LLRMemory,
    x: Float[Array, " n"],
    w: Float[Array, " n"],
    u: Float[Array, ""] | float = 0.0,
) -> Int[Array, ""]:
    """The slot a new sample goes to: the next free one, else the one the replacement rule
    ``spec.replace`` picks (``u`` is a uniform draw in [0, 1), used by the ``random`` rule;
    ``spec.metric`` is the distance of the ``nearest`` rule). The ``redundant`` and ``misfit``
    rules take the sample with the smallest measure, the "most redundant" one of [6]'s
    ``LocLinReg::insert`` (``gsl_vector_min_index`` over its measure column); its neighbours'
    measures must have been updated first (``update_redundancy``)."""
    n_slots, rule = mem.valid.shape[0], spec.replace
    if rule == "fifo":
        victim = mem.count % n_slots
    elif rule == "random":
        u = jnp.asarray(u, x.dtype)
        victim = jnp.minimum(jnp.floor(u * n_slots).astype(jnp.int32), n_slots - 1)
    elif rule == "nearest":
        victim = jnp.argmin(distance_key(mem.x, x, w, spec.periodic, spec.metric))
    elif rule in REDUNDANCY_RULES:
        if mem.measure is None:
            raise ValueError(f"rule {rule!r} needs a memory made with init(..., redundancy=True)")
        victim = jnp.argmin(mem.measure)
    else:
        raise ValueError(f"unknown replacement rule {rule!r}")
    return jnp.where(mem.count < n_slots, mem.count, victim).astype(jnp.int32)


def write(
    mem: LLRMemory,
    slot: Int[Array, ""],
    x: Float[Array, " n"],
    y: Float[Array, " m"],
    enabled: Bool[Array, ""] | bool = True,
    measure: Float[Array, ""] | None = None,
) -> LLRMemory:
    """Store (x | y) in ``slot`` (and its redundancy ``measure``, where the memory keeps one);
    ``enabled`` False leaves the memory unchanged (masked steps)."""
    keep = jnp.asarray(enabled)
    m = mem.measure
    if m is not None and measure is not None:
        m = m.at[slot].set(jnp.where(keep, measure, m[slot]))
    return LLRMemory(
        mem.x.at[:, slot].set(jnp.where(keep, x, mem.x[:, slot])),
        mem.y.at[:, slot].set(jnp.where(keep, y, mem.y[:, slot])),
        mem.valid.at[slot].set(mem.valid[slot] | keep),
        mem.count + keep.astype(jnp.int32),
        m,
    )


def refit_neighbours(
    spec: LLRSpec,
    mem: LLRMemory,
    q: Float[Array, " n"],
    idx: Int[Array, " K"],
    weight: Float[Array, " K"],
    ridge: Float[Array, ""],
    enabled: Bool[Array, ""] | bool = True,
) -> LLRMemory:
    """Replace the outputs of the neighbours ``idx`` (0/1 ``weight``) of a sample about to be
    inserted at q by the local affine fit at q, evaluated at their own inputs, as [6]'s
    ``LocLinReg::insert`` ("replace neighbours' outputs with model output": its ``noutput = X
    localbeta``). Where that code's query is "robust" (``extrapolate`` False and q outside the
    neighbours' bounding box) its only neighbour is the nearest sample and its output is kept, so
    nothing changes. Empty slots and ``enabled`` False change nothing."""
    dx, y = offsets(mem.x[:, idx], q, spec.periodic), mem.y[:, idx]
    beta = fit(dx, y, weight, ridge)
    fitted = beta[:, :-1] @ dx + beta[:, -1:]
    keep = (weight > 0) & jnp.asarray(enabled)
    if not spec.extrapolate:
        keep = keep & inside_box(dx, weight)
    return mem._replace(y=mem.y.at[:, idx].set(jnp.where(keep[None, :], fitted, y)))


def update_redundancy(
    spec: LLRSpec,
    mem: LLRMemory,
    q: Float[Array, " n"],
    y_new: Float[Array, " m"],
    idx: Int[Array, " K"],
    weight: Float[Array, " K"],
    w: Float[Array, " n"],
    ridge: Float[Array, ""],
    enabled: Bool[Array, ""] | bool = True,
):
    """The redundancy measures of [6]'s ``LocLinReg::insert`` for a sample (q | y_new) about to be
    inserted, from its neighbours ``idx`` (0/1 ``weight``) in the memory as it is.

    Each valid neighbour's measure m_i becomes 0.95 m_i + 0.05 n_i, with n_i its distance to q
    under ``metric`` (``redundant``, that code's ``measure = 2``) or its squared residual
    ||y_i - fit(x_i)||^2 against the local fit at q (``misfit``, ``measure = 1``). The new
    sample's measure is the mean of the n_i (``redundant``; the unscaled norm ||q|| in an empty
    memory) or the squared error ||fit(q) - y_new||^2 of the prediction at q (``misfit``). Where
    the query is "robust" (``extrapolate`` False, q outside the neighbours' bounding box) that
    code's only neighbour is the nearest sample, with n = its distance for either measure, and the
    prediction is its output. Returns (memory with the neighbours' measures, the new measure)."""
    k, rule, metric = idx.shape[0], spec.replace, spec.metric
    dx, y = offsets(mem.x[:, idx], q, spec.periodic), mem.y[:, idx]
    dist = offset_distance(dx, w, metric)
    valid = weight > 0
    beta = fit(dx, y, weight, ridge)
    pred = beta[:, -1]
    if rule == "misfit":
        residual = y - (beta[:, :-1] @ dx + beta[:, -1:])
        n_i = jnp.sum(jnp.square(residual), axis=0)
    elif rule == "redundant":
        n_i = dist
    else:
        raise ValueError(f"{rule!r} is not one of {', '.join(REDUNDANCY_RULES)}")
    if not spec.extrapolate:
        outside = ~inside_box(dx, weight) & jnp.any(valid)  # (an empty memory: no nearest)
        first = nearest_of(dx, weight, w, metric)
        valid = jnp.where(outside, valid & (jnp.arange(k) == first), valid)
        n_i = jnp.where(outside, dist, n_i)
        pred = jnp.where(outside, y[:, first], pred)
    if rule == "misfit":
        new = jnp.sum(jnp.square(pred - y_new))
    else:
        n_valid = jnp.sum(valid)
        mean = jnp.sum(jnp.where(valid, n_i, 0.0)) / jnp.maximum(n_valid, 1)
        new = jnp.where(n_valid > 0, mean, jnp.sqrt(jnp.sum(jnp.square(q))))
    old = mem.measure[idx]
    moved = REDUNDANCY_DECAY * old + (1.0 - REDUNDANCY_DECAY) * n_i
    measure = mem.measure.at[idx].set(jnp.where(valid & jnp.asarray(enabled), moved, old))
    return mem._replace(measure=measure), new.astype(mem.x.dtype)


def admit(
    spec: LLRSpec,
    mem: LLRMemory,
    x: Float[Array, " n"],
    y: Float[Array, " m"],
    idx: Int[Array, " K"],
    weight: Float[Array, " K"],
    w: Float[Array, " n"],
    ridge: Float[Array, ""],
    u: Float[Array, ""] | float = 0.0,
    enabled: Bool[Array, ""] | bool = True,
):
    """Where (x | y) goes, as [6]'s ``LocLinReg::insert`` up to the write: given the K neighbours
    of x (``idx``, ``weight``), first the neighbours' redundancy measures (``REDUNDANCY_RULES``)
    and, with ``spec.refit``, their outputs (``refit_neighbours``), both from the memory as it
    was, where the spec asks for them (``spec.prepares``); then the slot (``insert_slot``).
    Returns (memory, slot, the new sample's measure or None) for ``write``. The one insertion
    path of every memory learner: the process model, the LLR critic and the MLAC actor."""
    new_measure, out = None, mem
    if spec.redundancy:
        measured, new_measure = update_redundancy(spec, mem, x, y, idx, weight, w, ridge, enabled)
        out = out._replace(measure=measured.measure)
    if spec.refit:
        out = out._replace(y=refit_neighbours(spec, mem, x, idx, weight, ridge, enabled).y)
    return out, insert_slot(spec, out, x, w, u), new_measure


def insert(
    spec: LLRSpec,
    mem: LLRMemory,
    x: Float[Array, " n"],
    y: Float[Array, " m"],
    w: Float[Array, " n"],
    u: Float[Array, ""] | float = 0.0,
    enabled: Bool[Array, ""] | bool = True,
    ridge: Float[Array, ""] | float | None = None,
) -> LLRMemory:
    """Store (x | y) in the slot ``insert_slot`` picks; ``enabled`` False leaves the memory
    unchanged (masked steps). ``u`` is a uniform draw in [0, 1) for the ``random`` rule. Where
    ``spec.prepares``, the K nearest samples of x (fitted with ``ridge``) are updated first, as
    in [6]'s code (``admit``)."""
    if spec.prepares:
        if ridge is None:
            raise ValueError("refit and the redundancy rules need the ridge of the neighbours' fit")
        idx, weight = nearest(spec, mem, x, w)
        ridge = jnp.asarray(ridge, x.dtype)
        mem, slot, measure = admit(spec, mem, x, y, idx, weight, w, ridge, u, enabled)
        return write(mem, slot, x, y, enabled, measure)
    return write(mem, insert_slot(spec, mem, x, w, u), x, y, enabled)
