"""Local linear regression memory, eqs. (20)-(22): k-NN selection, affine fit, memory management."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from llrhelp import empty, spec_of

from vgbp_jax.approx import llr

PI = math.pi
PERIODIC = (True, False, False)  # [theta, theta_dot, a], as the pendulum's process model
W = np.array([1.0, 0.1, 1.0])  # Table II's diag(W) of the model
RIDGE = 1e-6


# --- the memory layout, in one place -------------------------------------------------------------
# LLRMemory holds x as (n_in, N) and y as (n_out, N): one column per sample (Section IV-A's M).


def make_memory(x, y, valid=None, count=None):
    """A memory from samples given one per row: x (N, n_in), y (N, n_out)."""
    x = np.asarray(x, np.float32)
    y = np.asarray(y, np.float32)
    n = x.shape[0]
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
    count = int(valid.sum()) if count is None else count
    return llr.LLRMemory(jnp.asarray(x.T), jnp.asarray(y.T), jnp.asarray(valid), jnp.int32(count))


def samples_of(mem):
    """(x (N, n_in), y (N, n_out), valid (N,), count) of a memory, one sample per row."""
    return (
        np.asarray(mem.x).T.copy(),
        np.asarray(mem.y).T.copy(),
        np.asarray(mem.valid).copy(),
        int(mem.count),
    )


# --- NumPy references ----------------------------------------------------------------------------


def wrap_np(x):
    return np.mod(np.asarray(x, np.float64) + np.pi, 2.0 * np.pi) - np.pi


def offsets_np(x, q, periodic):
    d = np.asarray(x, np.float64) - np.asarray(q, np.float64)[None, :]
    for j, per in enumerate(periodic):
        if per:
            d[:, j] = wrap_np(d[:, j])
    return d


def scaled_dist_np(x, q, w, periodic):
    return np.linalg.norm(offsets_np(x, q, periodic) * np.asarray(w)[None, :], axis=1)


def lstsq_beta(dx, y):
    """Eq. (21) by plain least squares: beta (m, n+1) minimising ||Y - beta [dx; 1]||."""
    xa = np.concatenate([dx, np.ones((dx.shape[0], 1))], axis=1)  # K x (n+1)
    sol, *_ = np.linalg.lstsq(xa, np.asarray(y, np.float64), rcond=None)
    return sol.T


def random_memory(rng, n=200, m=2):
    x = np.stack([rng.uniform(-PI, PI, n), rng.uniform(-20, 20, n), rng.uniform(-3, 3, n)], axis=1)
    y = np.stack(
        [
            np.sin(x[:, 0]) + 0.05 * x[:, 1] + 0.3 * x[:, 2],
            np.cos(x[:, 0]) * x[:, 2] - 0.01 * x[:, 1],
        ],
        axis=1,
    )[:, :m]
    return x, y


def as32(v):
    return jnp.asarray(v, jnp.float32)


# --- fit -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(("k", "n", "m"), [(30, 3, 2), (9, 2, 1), (20, 2, 1), (12, 4, 3)])
def test_fit_matches_lstsq(rng, k, n, m):
    dx = rng.normal(size=(k, n))
    y = rng.normal(size=(k, m)) + dx @ rng.normal(size=(n, m))
    beta = np.asarray(llr.fit(as32(dx.T), as32(y.T), jnp.ones(k, jnp.float32), as32(RIDGE)))
    assert beta.shape == (m, n + 1)
    np.testing.assert_allclose(beta, lstsq_beta(dx, y), rtol=1e-4, atol=1e-4)


def test_fit_weights_drop_samples(rng):
    k, n, m = 15, 3, 2
    dx = rng.normal(size=(k, n))
    y = rng.normal(size=(k, m))
    weight = np.ones(k)
    weight[[2, 5, 11]] = 0.0
    dx_bad, y_bad = dx.copy(), y.copy()
    dx_bad[[2, 5, 11]] = 1e3  # garbage in the dropped samples must not matter
    y_bad[[2, 5, 11]] = -1e3
    beta = np.asarray(llr.fit(as32(dx_bad.T), as32(y_bad.T), as32(weight), as32(RIDGE)))
    keep = weight > 0
    np.testing.assert_allclose(beta, lstsq_beta(dx[keep], y[keep]), rtol=1e-4, atol=1e-4)


def test_fit_x64_tight(rng, x64):
    dx = rng.normal(size=(30, 3))
    y = rng.normal(size=(30, 2))
    beta = np.asarray(llr.fit(jnp.asarray(dx.T), jnp.asarray(y.T), jnp.ones(30), 1e-12))
    np.testing.assert_allclose(beta, lstsq_beta(dx, y), rtol=1e-9, atol=1e-10)


def test_predict_eq_22(rng):
    beta = rng.normal(size=(2, 4))
    dx = rng.normal(size=3)
    got = np.asarray(llr.predict(as32(beta), as32(dx)))
    np.testing.assert_allclose(got, beta @ np.append(dx, 1.0), rtol=1e-5)


# --- query ---------------------------------------------------------------------------------------

QUERIES = [
    [0.3, 2.0, 0.0],
    [-1.2, -10.0, 1.5],
    [3.1, 0.0, 0.0],  # near +pi: neighbours on both sides of the wrap
    [-3.12, 5.0, -2.0],  # near -pi
    [-PI, 0.0, 0.0],  # the hanging state
    [2.0, 30.0, 3.0],  # outside the sampled velocity range
]


@pytest.mark.parametrize("q", QUERIES)
def test_nearest_are_the_k_nearest_under_scaled_wrapped_distance(rng, q):
    k = 30
    x, y = random_memory(rng)
    mem = make_memory(x, y)
    d = scaled_dist_np(x, q, W, PERIODIC)
    order = np.argsort(d)
    assert d[order[k]] - d[order[k - 1]] > 1e-4  # no near-tie at the K-th neighbour
    idx, weight = llr.nearest(spec_of(mem, k, PERIODIC), mem, as32(q), as32(W))
    assert sorted(np.asarray(idx).tolist()) == sorted(order[:k].tolist())
    np.testing.assert_array_equal(np.asarray(weight), np.ones(k))
    # the wrap matters for queries near +-pi: the unwrapped metric would pick other samples
    if abs(q[0]) > 3.0:
        raw = np.linalg.norm((x - np.asarray(q)) * W, axis=1)
        assert set(np.argsort(raw)[:k].tolist()) != set(order[:k].tolist())


@pytest.mark.parametrize("q", QUERIES)
def test_query_equals_lstsq_on_the_k_nearest(rng, q):
    k = 30
    x, y = random_memory(rng)
    mem = make_memory(x, y)
    order = np.argsort(scaled_dist_np(x, q, W, PERIODIC))[:k]
    want = lstsq_beta(offsets_np(x[order], q, PERIODIC), y[order])
    spec = spec_of(mem, k, PERIODIC)  # static: it fixes the program
    query = jax.jit(llr.query, static_argnums=0)
    beta = np.asarray(query(spec, mem, as32(q), as32(W), as32(RIDGE)))
    assert beta.shape == (2, 4)
    scale = np.abs(want).max()
    np.testing.assert_allclose(beta, want, rtol=1e-3, atol=1e-4 * scale)


def test_query_x64_tight(rng, x64):
    k = 30
    x, y = random_memory(rng)
    mem = llr.LLRMemory(jnp.asarray(x.T), jnp.asarray(y.T), jnp.ones(200, bool), jnp.int32(200))
    for q in QUERIES:
        order = np.argsort(scaled_dist_np(x, q, W, PERIODIC))[:k]
        want = lstsq_beta(offsets_np(x[order], q, PERIODIC), y[order])
        beta = np.asarray(
            llr.query(spec_of(mem, k, PERIODIC), mem, jnp.asarray(q), jnp.asarray(W), 1e-12)
        )
        np.testing.assert_allclose(beta, want, rtol=1e-7, atol=1e-9)


def test_scaling_changes_the_neighbours(rng):
    x, y = random_memory(rng)
    mem = make_memory(x, y)
    q = [0.5, 1.0, 0.0]
    w2 = np.array([1.0, 1.0, 1.0])
    idx_w = set(
        np.asarray(llr.nearest(spec_of(mem, 10, PERIODIC), mem, as32(q), as32(W))[0]).tolist()
    )
    idx_1 = set(
        np.asarray(llr.nearest(spec_of(mem, 10, PERIODIC), mem, as32(q), as32(w2))[0]).tolist()
    )
    assert idx_1 == set(np.argsort(scaled_dist_np(x, q, w2, PERIODIC))[:10].tolist())
    assert idx_w != idx_1


def affine_samples(rng, n, theta_lo, theta_hi, anchor):
    """Samples of y = B [wrap(theta - anchor), theta_dot, a] + c (affine in the wrapped offset)."""
    bmat = np.array([[0.7, -0.05, 0.3], [-1.5, 0.2, 2.0]])
    c = np.array([0.25, -1.0])
    theta = wrap_np(rng.uniform(theta_lo, theta_hi, n))
    x = np.stack([theta, rng.uniform(-10, 10, n), rng.uniform(-3, 3, n)], axis=1)
    u = x.copy()
    u[:, 0] = wrap_np(x[:, 0] - anchor)
    return x, u @ bmat.T + c, bmat, c


def test_exact_recovery_of_an_affine_function(rng):
    x, y, bmat, c = affine_samples(rng, 300, -PI, PI, 0.0)
    mem = make_memory(x, y)
    for q in ([0.1, 0.5, 0.0], [-1.0, 4.0, 2.0], [1.5, -8.0, -1.0]):
        beta = np.asarray(llr.query(spec_of(mem, 30, PERIODIC), mem, as32(q), as32(W), as32(RIDGE)))
        np.testing.assert_allclose(beta[:, :3], bmat, atol=2e-3)
        np.testing.assert_allclose(beta[:, 3], bmat @ np.asarray(q) + c, atol=2e-3)


@pytest.mark.parametrize(
    "q", [[PI - 0.05, 1.0, 0.5], [-PI + 0.05, -2.0, 0.0], [-PI, 0.0, 0.0], [PI - 1e-4, 3.0, -1.0]]
)
def test_exact_recovery_across_the_wrap(rng, q):
    # samples within 0.4 rad of the hanging state on both sides of the wrap at +-pi
    x, y, bmat, c = affine_samples(rng, 200, PI - 0.4, PI + 0.4, PI)
    assert (x[:, 0] > 2.5).any() and (x[:, 0] < -2.5).any()
    mem = make_memory(x, y)
    k = 30
    order = np.argsort(scaled_dist_np(x, q, W, PERIODIC))[:k]
    assert (x[order, 0] > 0).any() and (x[order, 0] < 0).any()  # neighbours on both sides
    beta = np.asarray(llr.query(spec_of(mem, k, PERIODIC), mem, as32(q), as32(W), as32(RIDGE)))
    u = np.array(q, np.float64)
    u[0] = wrap_np(u[0] - PI)
    np.testing.assert_allclose(beta[:, :3], bmat, atol=2e-3)
    np.testing.assert_allclose(beta[:, 3], bmat @ u + c, atol=2e-3)


@pytest.mark.parametrize("n_valid", [0, 1, 2, 5, 9])
def test_partially_filled_memory(rng, n_valid):
    n_slots, k = 50, 10
    x, y = random_memory(rng, n_slots)
    valid = np.zeros(n_slots, bool)
    slots = rng.choice(n_slots, n_valid, replace=False)
    valid[slots] = True
    q = np.array([0.2, 1.0, 0.0])
    # the invalid slots hold garbage right at the query; it must be ignored
    x_bad, y_bad = x.copy(), y.copy()
    x_bad[~valid] = q + 1e-3
    y_bad[~valid] = 1e3
    mem = make_memory(x_bad, y_bad, valid)
    idx, weight = llr.nearest(spec_of(mem, k, PERIODIC), mem, as32(q), as32(W))
    idx, weight = np.asarray(idx), np.asarray(weight)
    assert weight.sum() == n_valid
    assert set(idx[weight > 0].tolist()) == set(slots.tolist())
    assert np.all(~valid[idx[weight == 0]])
    beta = np.asarray(llr.query(spec_of(mem, k, PERIODIC), mem, as32(q), as32(W), as32(RIDGE)))
    assert beta.shape == (2, 4)
    assert np.all(np.isfinite(beta))
    if n_valid == 0:
        np.testing.assert_array_equal(beta, 0.0)
    if n_valid >= 5:  # overdetermined: the fit on the valid samples alone
        want = lstsq_beta(offsets_np(x[slots], q, PERIODIC), y[slots])
        np.testing.assert_allclose(beta, want, rtol=1e-2, atol=1e-2 * np.abs(want).max())
    if n_valid >= 1:
        assert np.abs(beta).max() < 1e2  # the garbage of size 1e3 did not leak in


def test_empty_memory_from_init_is_finite():
    mem = empty(100, 3, 2)
    x, y, valid, count = samples_of(mem)
    assert x.shape == (100, 3) and y.shape == (100, 2)
    assert not valid.any() and count == 0
    beta = np.asarray(
        llr.query(spec_of(mem, 30, PERIODIC), mem, as32([0.0, 0.0, 0.0]), as32(W), as32(RIDGE))
    )
    assert np.all(np.isfinite(beta))


def test_identical_actions_are_finite(rng):
    n = 60
    x, y = random_memory(rng, n)
    q = as32([0.1, 0.0, 0.0])
    # every action identical (saturated): the action column is collinear with the ones row
    x_same = x.copy()
    x_same[:, 2] = 3.0
    beta = np.asarray(
        llr.query(
            spec_of(make_memory(x_same, y), 30, PERIODIC),
            make_memory(x_same, y),
            q,
            as32(W),
            as32(RIDGE),
        )
    )
    assert np.all(np.isfinite(beta))
    # the state part of the fit is still well determined: compare it with least squares on the
    # state inputs alone (the action carries no information)
    order = np.argsort(scaled_dist_np(x_same, np.asarray(q), W, PERIODIC))[:30]
    dx = offsets_np(x_same[order], np.asarray(q), PERIODIC)
    want = lstsq_beta(dx[:, :2], y[order])
    np.testing.assert_allclose(beta[:, :2], want[:, :2], rtol=1e-2, atol=1e-2)


DUPLICATED = [
    [0.1, 0.5, 1.0],
    [-2.0, 3.0, 0.0],
    [1.41239685, 1.64907422, -1.33865278],
    [2.23195691, 14.45133985, 2.25922258],
    [1.08988061, 16.76354479, 1.96095198],
    [-0.77761643, -3.16314422, 0.98990548],
]


@pytest.mark.parametrize("sample", DUPLICATED)
def test_duplicate_samples_are_finite(sample):
    """K copies of one sample (rank-one X X^T): the ridge must keep the fit finite."""
    x = np.repeat(np.array([sample]), 60, axis=0)
    y = np.repeat(np.array([[0.3, -0.2]]), 60, axis=0)
    mem = make_memory(x, y)
    beta = np.asarray(
        llr.query(spec_of(mem, 30, PERIODIC), mem, as32([0.1, 0.0, 0.0]), as32(W), as32(RIDGE))
    )
    assert np.all(np.isfinite(beta)), beta
    # a query exactly on the duplicated sample predicts its output
    beta = np.asarray(
        llr.query(spec_of(mem, 30, PERIODIC), mem, as32(sample), as32(W), as32(RIDGE))
    )
    assert np.all(np.isfinite(beta)), beta
    np.testing.assert_allclose(beta[:, 3], [0.3, -0.2], rtol=1e-4, atol=1e-5)


# --- insert --------------------------------------------------------------------------------------

P2 = (True, False)
W2 = as32([1.0, 0.1])


def insert(mem, x, y, rule, key=0, enabled=True, w=W2):
    """Insert with the uniform draw for the random rule made from an integer seed."""
    u = jax.random.uniform(jax.random.PRNGKey(key))
    return llr.insert(spec_of(mem, 1, P2, replace=rule), mem, as32(x), as32(y), w, u, enabled)


def filled(rule, n_slots=4):
    mem = empty(n_slots, 2, 1)
    xs = [[-2.0 + i, 2.0 * i] for i in range(n_slots)]
    for i, x in enumerate(xs):
        mem = insert(mem, x, [float(i)], rule, key=i)
    return mem, np.array(xs)


@pytest.mark.parametrize("rule", llr.REPLACEMENT_RULES)
def test_insert_fills_slots_in_order(rule):
    mem = empty(4, 2, 1)
    for i in range(4):
        mem = insert(mem, [0.1 * i, float(i)], [10.0 + i], rule, key=i)
        x, y, valid, count = samples_of(mem)
        assert count == i + 1
        np.testing.assert_array_equal(valid, np.arange(4) <= i)
        np.testing.assert_allclose(x[i], [0.1 * i, float(i)], rtol=1e-6)
        assert y[i, 0] == pytest.approx(10.0 + i)
    x, _, _, _ = samples_of(mem)
    np.testing.assert_allclose(x[:, 1], [0.0, 1.0, 2.0, 3.0])


def test_fifo_replaces_the_oldest_cycling():
    mem, _ = filled("fifo")
    expected_slots = [0, 1, 2, 3, 0, 1, 2]
    for j, slot in enumerate(expected_slots):
        before = samples_of(mem)
        mem = insert(mem, [0.5, 100.0 + j], [-float(j)], "fifo")
        x, y, valid, count = samples_of(mem)
        assert count == 5 + j
        assert valid.all()
        changed = np.nonzero(np.any(x != before[0], axis=1))[0].tolist()
        assert changed == [slot]
        assert x[slot, 1] == 100.0 + j and y[slot, 0] == -float(j)


def test_nearest_replaces_the_closest_stored_sample():
    mem, xs = filled("nearest")  # x: [-2, 0], [-1, 2], [0, 4], [1, 6]
    new = [-0.9, 2.5]  # closest to slot 1
    mem2 = insert(mem, new, [42.0], "nearest")
    x, y, valid, count = samples_of(mem2)
    assert count == 5 and valid.all()
    np.testing.assert_allclose(x[1], new, rtol=1e-6)
    assert y[1, 0] == 42.0
    np.testing.assert_array_equal(np.delete(x, 1, axis=0), np.delete(xs, 1, axis=0))
    # the scaled distance decides: with diag(W) = [1, 0.1] a 5 rad/s difference counts as 0.5 rad
    # sample [0.3, 4 + 5]: raw distance to slot 2 ([0, 4]) is 5.0, to slot 3 ([1, 6]) 3.08;
    # scaled: 0.58 to slot 2, 0.76 to slot 3
    mem3 = insert(mem, [0.3, 9.0], [7.0], "nearest")
    x = samples_of(mem3)[0]
    np.testing.assert_allclose(x[2], [0.3, 9.0], rtol=1e-6)
    np.testing.assert_array_equal(x[3], xs[3])


def test_nearest_replacement_uses_the_wrapped_angle():
    mem = empty(3, 2, 1)
    for i, x in enumerate([[-PI + 0.01, 0.0], [PI - 0.6, 0.0], [0.0, 0.0]]):
        mem = insert(mem, x, [float(i)], "nearest")
    mem = insert(mem, [PI - 0.01, 0.0], [9.0], "nearest")
    x, y, _, _ = samples_of(mem)
    # across the wrap, slot 0 (0.02 rad away) is nearest, not slot 1 (0.59 rad away)
    assert y[:, 0].tolist() == [9.0, 1.0, 2.0]
    assert x[0, 0] == pytest.approx(PI - 0.01, abs=1e-6)


def test_random_replaces_some_slot():
    mem, xs = filled("random")
    seen = set()
    for key in range(40):
        m2 = insert(mem, [0.5, 77.0], [5.0], "random", key=key)
        x, y, valid, count = samples_of(m2)
        assert count == 5 and valid.all()
        changed = np.nonzero(np.any(x != xs, axis=1))[0]
        assert len(changed) == 1
        slot = int(changed[0])
        assert x[slot, 1] == 77.0 and y[slot, 0] == 5.0
        seen.add(slot)
    assert seen == {0, 1, 2, 3}  # uniformly drawn: 40 draws hit every one of 4 slots


def test_random_slot_follows_the_uniform_draw():
    mem, _ = filled("random")
    for u, slot in [(0.0, 0), (0.24, 0), (0.26, 1), (0.74, 2), (0.999999, 3)]:
        assert (
            int(
                llr.insert_slot(
                    spec_of(mem, 1, P2, replace="random"), mem, as32([0.0, 0.0]), W2, jnp.float32(u)
                )
            )
            == slot
        )


@pytest.mark.parametrize("rule", llr.REPLACEMENT_RULES)
@pytest.mark.parametrize("full", [False, True])
def test_insert_disabled_leaves_memory_unchanged(rule, full):
    if full:
        mem, _ = filled(rule)
    else:
        mem = insert(empty(4, 2, 1), [0.1, 0.2], [0.3], rule)
    for enabled in (False, jnp.asarray(False), jnp.asarray(0.0) > 0):
        m2 = insert(mem, [1.5, -3.0], [9.0], rule, key=3, enabled=enabled)
        for a, b in zip(samples_of(m2), samples_of(mem), strict=True):
            np.testing.assert_array_equal(a, b)


def test_insert_jits_with_traced_enabled():
    fn = jax.jit(
        lambda mem, x, y, e: llr.insert(spec_of(mem, 1, P2, replace="fifo"), mem, x, y, W2, 0.5, e)
    )
    mem = empty(3, 2, 1)
    mem = fn(mem, as32([0.0, 1.0]), as32([2.0]), jnp.asarray(True))
    mem = fn(mem, as32([5.0, 5.0]), as32([5.0]), jnp.asarray(False))
    x, _, valid, count = samples_of(mem)
    assert count == 1
    np.testing.assert_array_equal(valid, [True, False, False])
    np.testing.assert_array_equal(x[0], [0.0, 1.0])


@pytest.mark.parametrize(("n", "m"), [(1, 1), (2, 3), (3, 2), (4, 1), (5, 2)])
def test_spd_solve_matches_numpy(n, m, rng, x64):
    if not hasattr(llr, "spd_solve"):
        pytest.skip("no llr.spd_solve")
    for _ in range(5):
        g = rng.normal(size=(n, n + 2))
        a = g @ g.T / (n + 2) + 1e-3 * np.eye(n)
        b = rng.normal(size=(n, m))
        got = np.asarray(llr.spd_solve(jnp.asarray(a), jnp.asarray(b)))
        np.testing.assert_allclose(got, np.linalg.solve(a, b), rtol=1e-9, atol=1e-11)
        got32 = np.asarray(llr.spd_solve(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))
        want = np.linalg.solve(a, b)
        np.testing.assert_allclose(got32, want, rtol=1e-3, atol=1e-3 * np.abs(want).max())


# --- no extrapolation (the "robust" queries of [6]'s code) ---------------------------------------


def test_no_extrapolation_inside_the_box_is_the_fit_and_outside_the_nearest_sample(rng):
    """Inside the bounding box of its neighbours a query gets the affine fit, as with
    extrapolation; outside it (here: beyond every sample in theta_dot) the output of the nearest
    sample (NumPy, scaled wrapped distance) with zero slopes."""
    x = rng.uniform([-PI, -5.0, -3.0], [PI, 5.0, 3.0], (300, 3))
    y = rng.normal(size=(300, 2))
    mem = make_memory(x, y)
    k = 20
    q_in = jnp.asarray([0.3, 0.5, 0.2], jnp.float32)
    fit, _, _ = llr.query_with_neighbours(
        spec_of(mem, k, PERIODIC), mem, q_in, jnp.asarray(W), RIDGE
    )
    robust, _, _ = llr.query_with_neighbours(
        spec_of(mem, k, PERIODIC, extrapolate=False), mem, q_in, jnp.asarray(W), RIDGE
    )
    np.testing.assert_array_equal(np.asarray(robust), np.asarray(fit))
    q_out = np.array([0.3, 40.0, 0.2])
    robust, _, _ = llr.query_with_neighbours(
        spec_of(mem, k, PERIODIC, extrapolate=False),
        mem,
        jnp.asarray(q_out, jnp.float32),
        jnp.asarray(W),
        RIDGE,
    )
    d = x - q_out
    d[:, 0] = (d[:, 0] + PI) % (2 * PI) - PI
    nearest = np.argmin(np.sum((W * d) ** 2, axis=1))
    np.testing.assert_array_equal(np.asarray(robust)[:, :-1], 0.0)
    np.testing.assert_allclose(np.asarray(robust)[:, -1], y[nearest], rtol=1e-6)


def test_no_extrapolation_ignores_empty_slots(rng):
    """While the memory fills, empty slots among the K picked do not count as neighbours: with
    3 samples the constant is the nearest valid sample's output, never an empty slot's 0."""
    x = np.zeros((50, 3))
    y = np.zeros((50, 1))
    x[:3] = [[0.1, 1.0, 0.0], [0.2, 2.0, 0.0], [0.3, 3.0, 0.0]]
    y[:3, 0] = [5.0, 6.0, 7.0]
    mem = make_memory(x, y, valid=np.arange(50) < 3)
    q = jnp.asarray([0.0, 0.0, 0.0], jnp.float32)  # outside the 3 samples' box, next to the empties
    beta, _, weight = llr.query_with_neighbours(
        spec_of(mem, 10, PERIODIC, extrapolate=False), mem, q, jnp.asarray(W), RIDGE
    )
    assert float(jnp.sum(weight)) == 3.0
    np.testing.assert_allclose(np.asarray(beta), [[0.0, 0.0, 0.0, 5.0]])
