"""The LLR details of [6]'s public C++ code (libacrl, ``acrl_loclinreg.cpp``) as options of
approx/llr.py, against NumPy references written here from that code's description: the L1
neighbour distance, the neighbours' outputs refitted at an insertion, and the replacement of the
most redundant sample (distance and misfit measures); and the LLR critic and MLAC actor steps
with them."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from llrhelp import empty, spec_of

from vgbp_jax import agents, config, envs
from vgbp_jax.agents.base import Transition
from vgbp_jax.approx import llr
from vgbp_jax.reference import kernels as ref

PI = math.pi
P3 = (True, False, False)  # [theta, theta_dot, a]
W3 = np.array([1.0, 0.1, 1.0])
P2 = (True, False)
W2 = np.array([1.0, 0.1])


# --- NumPy references ----------------------------------------------------------------------------


def offsets_np(x, q, periodic):
    d = np.asarray(x, np.float64) - np.asarray(q, np.float64)
    return np.where(np.asarray(periodic), np.mod(d + PI, 2 * PI) - PI, d)


def dist_np(x, q, w, periodic, metric):
    d = offsets_np(x, q, periodic) * w
    return np.abs(d).sum(axis=1) if metric == "l1" else np.sqrt((d**2).sum(axis=1))


def fit_np(dx, y, ridge):
    """The centred ridge fit of eq. (21) (the project's NumPy reference), beta m x (n+1)."""
    return ref.llr_fit(dx, y, ridge)


def cpp_insert_np(mem, x, y, w, k, ridge, periodic, metric, rule, refit, extrapolate):
    """One ``LocLinReg::insert`` of [6]'s code on a NumPy memory dict (X N x n, Y N x m, M N,
    count), in place: the K nearest (metric), the fit at x, the neighbours' measures moved 5%
    towards their distance (``redundant``) or squared residual (``misfit``), their outputs
    replaced by the fit (``refit``), a "robust" query (no extrapolation, x outside the box) with
    the nearest sample as the only neighbour; the slot: the next free, else the smallest measure."""
    big_x, big_y, meas, count = mem["X"], mem["Y"], mem["M"], mem["count"]
    n_slots = len(big_x)
    n_valid = min(count, n_slots)
    new_m = np.linalg.norm(x) if rule == "redundant" else float(np.sum(np.square(y)))
    if n_valid > 0:
        dist = dist_np(big_x[:n_valid], x, w, periodic, metric)
        order = np.argsort(dist, kind="stable")[:k]
        dx, yn = offsets_np(big_x[order], x, periodic), big_y[order]
        beta = fit_np(dx, yn, ridge)
        fitted = dx @ beta[:, :-1].T + beta[:, -1]
        inside = np.all((dx.min(axis=0) < 0) & (dx.max(axis=0) > 0))
        robust = (not extrapolate) and not inside
        if robust:
            nb, n_i, pred = order[:1], dist[order[:1]], big_y[order[0]]
        else:
            nb, pred = order, beta[:, -1]
            n_i = dist[order] if rule == "redundant" else np.sum((yn - fitted) ** 2, axis=1)
        if rule in llr.REDUNDANCY_RULES:
            meas[nb] = 0.95 * meas[nb] + 0.05 * n_i
            new_m = n_i.mean() if rule == "redundant" else float(np.sum((pred - y) ** 2))
        if refit and not robust:
            big_y[order] = fitted
    if count < n_slots:
        slot = count
    elif rule in llr.REDUNDANCY_RULES:
        slot = int(np.argmin(meas))
    else:  # nearest
        slot = int(np.argmin(dist_np(big_x, x, w, periodic, metric)))
    big_x[slot], big_y[slot], meas[slot] = x, y, new_m
    mem["count"] = count + 1
    return slot


def random_memory(rng, n=200):
    x = np.stack([rng.uniform(-PI, PI, n), rng.uniform(-20, 20, n), rng.uniform(-3, 3, n)], axis=1)
    y = np.stack([np.sin(x[:, 0]) + 0.05 * x[:, 1] * x[:, 2], np.cos(x[:, 0]) * x[:, 2]], axis=1)
    return x, y


def as_memory(x, y, valid=None, measure=None, dtype=jnp.float32):
    n = x.shape[0]
    valid = np.ones(n, bool) if valid is None else valid
    return llr.LLRMemory(
        jnp.asarray(x.T, dtype),
        jnp.asarray(y.T, dtype),
        jnp.asarray(valid),
        jnp.int32(int(valid.sum())),
        None if measure is None else jnp.asarray(measure, dtype),
    )


# --- the L1 distance -----------------------------------------------------------------------------

QUERIES = [[0.3, 2.0, 0.0], [3.1, 0.0, 1.0], [-3.12, 5.0, -2.0], [2.0, 30.0, 3.0]]


@pytest.mark.parametrize("q", QUERIES)
def test_l1_distance_and_nearest(rng, q):
    x, y = random_memory(rng)
    mem = as_memory(x, y)
    got = np.asarray(llr.scaled_l1_distance(mem.x, jnp.asarray(q, jnp.float32), W3, P3))
    want = dist_np(x, q, W3, P3, "l1")
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    k = 30
    idx, weight = llr.nearest(
        spec_of(mem, k, P3, metric="l1"), mem, jnp.asarray(q, jnp.float32), jnp.asarray(W3)
    )
    order = np.argsort(want)
    assert want[order[k]] - want[order[k - 1]] > 1e-4  # no near-tie at the K-th neighbour
    assert sorted(np.asarray(idx).tolist()) == sorted(order[:k].tolist())
    assert float(jnp.sum(weight)) == k
    euclid = np.argsort(dist_np(x, q, W3, P3, "euclidean"))[:k]
    assert set(euclid.tolist()) != set(order[:k].tolist())  # the metric matters here


def test_l1_query_is_the_fit_on_the_l1_neighbours(rng, x64):
    x, y = random_memory(rng)
    mem = as_memory(x, y, dtype=jnp.float64)
    for q in QUERIES:
        order = np.argsort(dist_np(x, q, W3, P3, "l1"))[:30]
        want = fit_np(offsets_np(x[order], q, P3), y[order], 1e-6)
        got = llr.query(
            spec_of(mem, 30, P3, metric="l1"), mem, jnp.asarray(q), jnp.asarray(W3), 1e-6
        )
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-8, atol=1e-9)


def test_l1_nearest_replacement_and_robust_constant():
    """Sample A = [1, 0] is L1-nearer to the origin than B = [0.6, 6] (scaled: 1.0 vs 1.2), B is
    Euclidean-nearer (1.0 vs 0.85): the ``nearest`` rule and the no-extrapolation constant pick
    by the metric asked for."""
    x = np.array([[1.0, 0.0], [0.6, 6.0], [2.5, -20.0]])
    y = np.array([[10.0], [20.0], [30.0]])
    mem = as_memory(x, y)
    q = jnp.zeros(2, jnp.float32)
    for metric, slot in (("l1", 0), ("euclidean", 1)):
        assert (
            int(
                llr.insert_slot(
                    spec_of(mem, 1, P2, replace="nearest", metric=metric),
                    mem,
                    q,
                    jnp.asarray(W2),
                    0.0,
                )
            )
            == slot
        )
        beta, _, _ = llr.query_with_neighbours(
            spec_of(mem, 2, P2, extrapolate=False, metric=metric), mem, q, jnp.asarray(W2), 1e-6
        )  # q is outside the box of the 2 nearest (all theta > 0): the nearest's output
        np.testing.assert_allclose(np.asarray(beta), [[0.0, 0.0, y[slot, 0]]])


# --- the neighbours refitted ---------------------------------------------------------------------


@pytest.mark.parametrize("n_valid", [7, 200])
def test_refit_neighbours_matches_numpy(rng, x64, n_valid):
    x, y = random_memory(rng)
    valid = np.arange(200) < n_valid
    mem = as_memory(x, y, valid, dtype=jnp.float64)
    q, k, ridge = np.array([0.4, 3.0, -0.5]), 12, 1e-6
    idx, weight = llr.nearest(spec_of(mem, k, P3), mem, jnp.asarray(q), jnp.asarray(W3))
    got = llr.refit_neighbours(spec_of(mem, len(idx), P3), mem, jnp.asarray(q), idx, weight, ridge)
    order = np.argsort(dist_np(x[:n_valid], q, W3, P3, "euclidean"))[:k]
    dx = offsets_np(x[order], q, P3)
    beta = fit_np(dx, y[order], ridge)
    want = y.copy()
    want[order] = dx @ beta[:, :-1].T + beta[:, -1]
    np.testing.assert_allclose(np.asarray(got.y).T, want, rtol=1e-9, atol=1e-9)
    assert np.abs(want - y).max() > 1e-2  # y is not affine: the refit changed the neighbours
    np.testing.assert_array_equal(np.asarray(got.x), np.asarray(mem.x))
    off = llr.refit_neighbours(
        spec_of(mem, len(idx), P3), mem, jnp.asarray(q), idx, weight, ridge, enabled=False
    )
    np.testing.assert_array_equal(np.asarray(off.y), np.asarray(mem.y))


def test_refit_keeps_the_outputs_of_a_robust_query(rng, x64):
    """Outside the neighbours' box, without extrapolation, nothing is refitted; inside, it is."""
    x, y = random_memory(rng)
    mem = as_memory(x, y, dtype=jnp.float64)
    for q, inside in (([0.4, 3.0, -0.5], True), ([0.4, 40.0, -0.5], False)):
        idx, weight = llr.nearest(spec_of(mem, 12, P3), mem, jnp.asarray(q), jnp.asarray(W3))
        got = llr.refit_neighbours(
            spec_of(mem, len(idx), P3, extrapolate=False), mem, jnp.asarray(q), idx, weight, 1e-6
        )
        changed = bool(np.any(np.asarray(got.y) != np.asarray(mem.y)))
        assert changed == inside


# --- the redundancy measures ---------------------------------------------------------------------


@pytest.mark.parametrize("rule", llr.REDUNDANCY_RULES)
@pytest.mark.parametrize("metric", llr.METRICS)
@pytest.mark.parametrize("extrapolate", [True, False])
def test_update_redundancy_matches_numpy(rng, x64, rule, metric, extrapolate):
    x, y = random_memory(rng, 100)
    measure = rng.uniform(0.1, 2.0, 100)
    mem = as_memory(x, y, measure=measure, dtype=jnp.float64)
    k, ridge = 10, 1e-6
    for q in ([0.4, 3.0, -0.5], [0.4, 40.0, -0.5]):  # inside, and outside the neighbours' box
        y_new = np.array([0.3, -1.2])
        q = np.asarray(q)
        idx, weight = llr.nearest(
            spec_of(mem, k, P3, metric=metric), mem, jnp.asarray(q), jnp.asarray(W3)
        )
        spec = spec_of(mem, k, P3, replace=rule, extrapolate=extrapolate, metric=metric)
        got_mem, got_new = llr.update_redundancy(
            spec, mem, jnp.asarray(q), jnp.asarray(y_new), idx, weight, jnp.asarray(W3), ridge
        )
        want = {"X": x.copy(), "Y": y.copy(), "M": measure.copy(), "count": 100}
        big = {**want, "X": np.concatenate([x, np.zeros((1, 3))])}  # room for the new sample
        big["Y"] = np.concatenate([y, np.zeros((1, 2))])
        big["M"] = np.concatenate([measure, [0.0]])
        cpp_insert_np(big, q, y_new, W3, k, ridge, P3, metric, rule, False, extrapolate)
        np.testing.assert_allclose(np.asarray(got_mem.measure), big["M"][:100], rtol=1e-9)
        np.testing.assert_allclose(float(got_new), big["M"][100], rtol=1e-9)
        assert np.sum(np.asarray(got_mem.measure) != measure) >= 1


def test_redundant_slot_is_the_smallest_measure():
    mem = as_memory(np.zeros((5, 2)), np.zeros((5, 1)), measure=[0.5, 0.2, 0.9, 0.1, 0.3])
    q = jnp.zeros(2, jnp.float32)
    assert (
        int(llr.insert_slot(spec_of(mem, 1, P2, replace="redundant"), mem, q, jnp.asarray(W2), 0.0))
        == 3
    )
    partial = mem._replace(count=jnp.int32(2), valid=jnp.arange(5) < 2)
    assert (
        int(
            llr.insert_slot(
                spec_of(partial, 1, P2, replace="misfit"), partial, q, jnp.asarray(W2), 0.0
            )
        )
        == 2
    )
    with pytest.raises(ValueError, match="redundancy=True"):
        llr.insert_slot(
            spec_of(mem._replace(measure=None), 1, P2, replace="redundant"),
            mem._replace(measure=None),
            q,
            jnp.asarray(W2),
            0.0,
        )


# --- the whole insertion, over a stream of samples -----------------------------------------------

STREAMS = [
    ("redundant", False, "l1", False),  # the critic and actor of [6]'s code, without the refit
    ("redundant", True, "l1", False),  # ... with it
    ("misfit", True, "l1", True),  # its process model
    ("redundant", True, "euclidean", True),
    ("nearest", True, "euclidean", True),
]


@pytest.mark.parametrize(("rule", "refit", "metric", "extrapolate"), STREAMS)
def test_insert_stream_matches_numpy(rng, x64, rule, refit, metric, extrapolate):
    """120 insertions into 25 slots (K = 6): every slot, output and measure as NumPy's."""
    n_slots, k, ridge = 25, 6, 1e-6
    redundancy = rule in llr.REDUNDANCY_RULES
    mem = empty(n_slots, 3, 2, jnp.float64, replace="redundant" if redundancy else "fifo")
    ref_mem = {"X": np.zeros((n_slots, 3)), "Y": np.zeros((n_slots, 2))}
    ref_mem |= {"M": np.zeros(n_slots), "count": 0}

    @jax.jit
    def step(mem, x, y):
        rules = dict(replace=rule, refit=refit, extrapolate=extrapolate, metric=metric)
        spec = spec_of(mem, k, P3, **rules)
        return llr.insert(spec, mem, x, y, jnp.asarray(W3), 0.0, True, ridge=ridge)

    xs, ys = random_memory(rng, 120)
    for x, y in zip(xs, ys, strict=True):
        mem = step(mem, jnp.asarray(x), jnp.asarray(y))
        cpp_insert_np(ref_mem, x, y, W3, k, ridge, P3, metric, rule, refit, extrapolate)
    np.testing.assert_allclose(np.asarray(mem.x).T, ref_mem["X"], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(mem.y).T, ref_mem["Y"], rtol=1e-7, atol=1e-9)
    if redundancy:
        np.testing.assert_allclose(np.asarray(mem.measure), ref_mem["M"], rtol=1e-7, atol=1e-12)
    assert int(mem.count) == 120
    # the options matter: without the refit and with fifo the memory ends otherwise
    plain = empty(n_slots, 3, 2, jnp.float64)
    for x, y in zip(xs, ys, strict=True):
        plain = llr.insert(
            spec_of(plain, 1, P3, replace="fifo"),
            plain,
            jnp.asarray(x),
            jnp.asarray(y),
            jnp.asarray(W3),
        )
    assert not np.allclose(np.asarray(plain.y), np.asarray(mem.y))


def test_masked_insert_changes_nothing(rng):
    x, y = random_memory(rng, 30)
    mem = as_memory(x, y, measure=rng.uniform(0, 1, 30))
    spec = spec_of(mem, 5, P3, replace="redundant", refit=True)
    x_new, y_new = jnp.asarray([0.1, 0.2, 0.3], jnp.float32), jnp.asarray([1.0, 2.0], jnp.float32)
    out = llr.insert(spec, mem, x_new, y_new, jnp.asarray(W3), 0.0, jnp.asarray(False), ridge=1e-6)
    for a, b in zip(out, mem, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# --- the learners with these options -------------------------------------------------------------


def setup(name, **overrides):
    cfg = config.load(name, overrides)
    env, _ = envs.make("pendulum")
    agent = agents.make(config.static_settings(cfg), env)
    hp = config.traced_part(cfg, jnp.float64)
    hp["env"] = config.env_params(cfg, jnp.float64)
    return cfg, agent, jax.tree.map(jnp.asarray, hp)


def states(rng, n):
    return np.stack([rng.uniform(-PI, PI, n), rng.uniform(-10, 10, n)], axis=1)


@pytest.mark.parametrize("n_valid", [60, 80])
def test_llr_critic_step_with_the_insertion_of_6(x64, rng, n_valid):
    """One VGBP-LLR step with ``critic.refit``, ``critic.replace = "redundant"``, ``critic.metric
    = "l1"``: the TD error from the memory as it was, the neighbours of s_k refitted and their
    measures moved, the traces and the TD step, and (s_k | V + delta) in the next free slot or in
    place of the most redundant sample."""
    n_slots, k, alpha, lam, gamma, ridge = 80, 20, 0.1, 0.65, 0.97, 1e-2
    opts = {"critic.refit": True, "critic.replace": "redundant", "critic.metric": "l1"}
    cfg, agent, hp = setup(
        "pendulum-vgbp-llr",
        **{"critic.memory": n_slots, "model.memory": 50, "critic.ridge": ridge, **opts},
    )
    w = np.array(cfg["critic.scaling"])
    x = np.zeros((n_slots, 2))
    x[:n_valid] = states(rng, n_valid)
    y = np.where(np.arange(n_slots) < n_valid, -100 - 50 * np.cos(x[:, 0]) + 3 * x[:, 1], 0.0)
    y += rng.normal(0, 5, n_slots) * (np.arange(n_slots) < n_valid)
    meas = rng.uniform(0.2, 1.0, n_slots)
    trace0 = np.where(np.arange(n_slots) < n_valid, rng.uniform(0, 1, n_slots), 0.0)
    mem = llr.LLRMemory(
        jnp.asarray(x.T), jnp.asarray(y[None]), jnp.arange(n_slots) < n_valid,
        jnp.int32(n_valid), jnp.asarray(meas),
    )  # fmt: skip
    state = agent.init(jax.random.PRNGKey(0), hp)
    assert state.critic.memory.measure is not None
    state = state._replace(critic=state.critic._replace(memory=mem, trace=jnp.asarray(trace0)))
    s, s_next = np.array([0.3, 1.0]), np.array([0.35, 1.5])
    noise = agent.draw(jax.random.PRNGKey(1), hp)
    _, state = agent.act(state, jnp.asarray(s), noise, jnp.int32(1), hp)
    r = -37.5
    tr = Transition(
        jnp.asarray(s), jnp.asarray([0.7]), jnp.asarray(r), jnp.asarray(s_next), 0.0, 1.0
    )
    got = agent.observe(state, tr, noise, hp).critic

    def value(q):
        d = dist_np(x[:n_valid], q, w, P2, "l1")
        idx = np.argsort(d)[:k]
        return fit_np(offsets_np(x[idx], q, P2), y[idx, None], ridge), idx, d

    beta, idx, d = value(s)
    v, v_next = beta[0, -1], value(s_next)[0][0, -1]
    delta = r + gamma * v_next - v
    dx = offsets_np(x[idx], s, P2)
    y_ref, m_ref = y.copy(), meas.copy()
    y_ref[idx] = dx @ beta[0, :-1] + beta[0, -1]  # refitted
    m_ref[idx] = 0.95 * m_ref[idx] + 0.05 * d[idx]
    slot = n_valid if n_valid < n_slots else int(np.argmin(m_ref))
    trace = gamma * lam * trace0
    trace[idx] = 1.0
    y_ref += alpha * delta * trace
    y_ref[slot], m_ref[slot], trace[slot] = v + delta, d[idx].mean(), 1.0
    np.testing.assert_allclose(np.asarray(got.memory.y[0]), y_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(got.memory.measure), m_ref, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(got.trace), trace, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(got.memory.x[:, slot]), s)


def test_mlac_actor_step_with_the_insertion_of_6(x64, rng):
    """The MLAC actor step (eq. (18) with an affine critic and model: g = c @ b) with
    ``actor.refit``, ``actor.replace = "redundant"`` and ``actor.metric = "l1"`` on a full
    memory: the K neighbours of s_k refitted, then moved by alpha_a g (clipped); the new sample
    sat(pi(s_k) + alpha_a g) in place of the most redundant one."""
    n_actor, k_a, alpha_a = 40, 9, 0.04
    opts = {"actor.refit": True, "actor.replace": "redundant", "actor.metric": "l1"}
    cfg, agent, hp = setup(
        "pendulum-mlac",
        **{"critic.memory": 300, "model.memory": 300, "actor.memory": n_actor, **opts},
        **{"critic.ridge": 1e-8, "model.ridge": 1e-8},
    )
    c = np.array([[30.0, -4.0]])
    b = np.array([[0.01, 0.02, 0.013], [0.5, 0.9, 0.88]])

    def affine(n_in, coef):
        xs = rng.uniform(-0.5, 0.5, (300, n_in))
        return llr.LLRMemory(
            jnp.asarray(xs.T), jnp.asarray((xs @ coef.T + 1.0).T), jnp.ones(300, bool),
            jnp.int32(300),
        )  # fmt: skip

    x_a = rng.uniform(-0.5, 0.5, (n_actor, 2))
    a_stored = rng.uniform(-2.9, 2.9, n_actor)
    meas = rng.uniform(0.05, 0.5, n_actor)
    actor_mem = llr.LLRMemory(
        jnp.asarray(x_a.T), jnp.asarray(a_stored[None]), jnp.ones(n_actor, bool),
        jnp.int32(n_actor), jnp.asarray(meas),
    )  # fmt: skip
    state = agent.init(jax.random.PRNGKey(0), hp)
    state = state._replace(
        critic=state.critic._replace(memory=affine(2, c)),
        model=affine(3, b),
        actor=state.actor._replace(memory=actor_mem),
    )
    s, a = np.array([0.05, 0.1]), np.array([0.3])
    s_next = s + b @ np.concatenate([s, a]) + 1.0
    noise = agent.draw(jax.random.PRNGKey(3), hp)
    _, state1 = agent.act(state, jnp.asarray(s), noise, jnp.int32(1), hp)
    tr = Transition(
        jnp.asarray(s), jnp.asarray(a), jnp.asarray(-1.0), jnp.asarray(s_next), 0.0, 1.0
    )
    got = agent.observe(state1, tr, noise, hp).actor.memory

    w = np.array(cfg["actor.scaling"])
    d = dist_np(x_a, s, w, P2, "l1")
    idx = np.argsort(d)[:k_a]
    dx = offsets_np(x_a[idx], s, P2)
    beta = fit_np(dx, a_stored[idx, None], 1e-6)
    pi_s = beta[0, -1]
    g = float(c[0] @ b[:, 2])
    want, m_ref = a_stored.copy(), meas.copy()
    m_ref[idx] = 0.95 * m_ref[idx] + 0.05 * d[idx]
    slot = int(np.argmin(m_ref))
    want[idx] = np.clip(dx @ beta[0, :-1] + beta[0, -1] + alpha_a * g, -3, 3)
    want[slot], m_ref[slot] = np.clip(pi_s + alpha_a * g, -3, 3), d[idx].mean()
    assert float(state1.actor.action[0]) == pytest.approx(pi_s, rel=1e-6)
    np.testing.assert_allclose(np.asarray(got.y[0]), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(got.measure), m_ref, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(got.x[:, slot]), s)


def test_options_are_checked():
    cfg = config.load("pendulum-mlac-ref", {"model.metric": "l1", "critic.refit": True})
    assert cfg["model.metric"] == "l1" and cfg["critic.refit"] and not cfg["actor.refit"]
    for key, value in (("critic.metric", "l2"), ("actor.refit", 1), ("model.replace", "least")):
        with pytest.raises(config.ConfigError, match=key):
            config.load("pendulum-mlac-ref", {key: value})
    defaults = config.load("pendulum-mlac")
    assert [defaults[f"{p}.metric"] for p in ("critic", "actor", "model")] == ["euclidean"] * 3
    assert not any(defaults[f"{p}.refit"] for p in ("critic", "actor", "model"))


# --- robust queries update their nearest sample only ---------------------------------------------

PERIODIC3 = (True, False, False)
INSIDE, OUTSIDE = [0.3, 2.0, 0.0], [3.1, 0.0, 3.4]  # for the memory of default_rng(7)


def check_robust_weights(rng, q) -> bool:
    """With ``extrapolate`` false and ``robust_nearest``: inside its neighbours' box the weights of
    all K neighbours, outside it weight 1 for the nearest neighbour alone (NumPy: the K nearest
    by brute force, the box test, the nearest). Returns whether q was inside."""
    x, y = random_memory(rng)
    mem, k = as_memory(x, y), 12
    args = (mem, jnp.asarray(q, jnp.float32), jnp.asarray(W3, jnp.float32), 1e-6)
    robust = spec_of(mem, k, PERIODIC3, extrapolate=False, robust_nearest=True)
    _, idx, weight = llr.query_with_neighbours(robust, *args)
    _, idx_all, weight_all = llr.query_with_neighbours(
        spec_of(mem, k, PERIODIC3, extrapolate=False), *args
    )
    np.testing.assert_array_equal(idx, idx_all)
    np.testing.assert_array_equal(weight_all, np.ones(k))
    d = dist_np(x, q, W3, PERIODIC3, "euclidean")
    near = np.argsort(d)[:k]
    assert set(np.asarray(idx).tolist()) == set(near.tolist())
    dx = offsets_np(x[near], q, PERIODIC3)
    inside = bool(np.all((dx.min(axis=0) < 0) & (dx.max(axis=0) > 0)))
    expected = np.ones(k) if inside else (np.asarray(idx) == near[0]).astype(float)
    np.testing.assert_array_equal(weight, expected)
    return inside


@pytest.mark.parametrize("q", [INSIDE, OUTSIDE, [2.0, 30.0, 3.0], [-3.12, 5.0, -2.0]])
def test_a_robust_query_weights_its_nearest_sample_only(rng, q):
    check_robust_weights(rng, q)


def test_both_kinds_of_robust_queries_are_tested():
    assert check_robust_weights(np.random.default_rng(7), INSIDE)
    assert not check_robust_weights(np.random.default_rng(7), OUTSIDE)


def test_robust_nearest_needs_no_extrapolation():
    with pytest.raises(config.ConfigError, match=r"critic\.robust_nearest"):
        config.load("pendulum-mlac", {"critic.robust_nearest": True})
    cfg = config.load("pendulum-mlac-ref", {"actor.robust_nearest": True})
    assert cfg["actor.robust_nearest"] and not cfg["critic.robust_nearest"]
