"""LSTD(lambda), eqs. (36)-(39), accumulated per trial, against a per-step NumPy loop."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vgbp_jax.approx import lstd


def traces_np(phi, lam_gamma):
    """Eq. (36) step by step: e_k = lambda gamma e_{k-1} + phi_k, e_{-1} = 0."""
    e = np.zeros(phi.shape[1])
    out = []
    for row in phi:
        e = lam_gamma * e + row
        out.append(e.copy())
    return np.array(out)


class LSTDLoop:
    """Eqs. (36)-(39) as written: per-step rank-one updates of A and b within a trial (traces
    restart at every trial), theta = A^-1 b at the end of the trial. A_0 = a0 I, b_0 = 0."""

    def __init__(self, p, a0):
        self.a = a0 * np.eye(p)
        self.b = np.zeros(p)
        self.theta = np.zeros(p)

    def trial(self, phi, phi_next, r, gamma, lam, mask=None, bootstrap=None):
        t = len(r)
        mask = np.ones(t) if mask is None else mask
        bootstrap = np.ones(t) if bootstrap is None else bootstrap
        e = np.zeros(phi.shape[1])
        for k in range(t):
            if mask[k] == 0:  # the trial ended before step k: nothing more happens
                break
            e = lam * gamma * e + phi[k]  # (36)
            self.a += np.outer(e, phi[k] - gamma * bootstrap[k] * phi_next[k])  # (37)
            self.b += e * r[k]  # (38)
        self.theta = np.linalg.solve(self.a, self.b)  # (39)
        return self.theta


def normalised_features(rng, t, p):
    """Random feature rows that sum to 1, like normalised RBFs (a few dominant entries)."""
    z = rng.normal(size=(t, p)) * 3.0
    z = np.exp(z - z.max(axis=1, keepdims=True))
    return z / z.sum(axis=1, keepdims=True)


def random_trial(rng, t, p):
    phi_all = normalised_features(rng, t + 1, p)  # s_0 .. s_T
    r = -rng.uniform(0.0, 50.0, t)
    return phi_all[:-1], phi_all[1:], r


@pytest.mark.parametrize("lam_gamma", [0.0, 0.291, 0.9, 1.0])
def test_traces_eq_36(rng, lam_gamma, x64):
    phi = rng.normal(size=(25, 7))
    got = np.asarray(lstd.traces(jnp.asarray(phi), jnp.asarray(lam_gamma)))
    np.testing.assert_allclose(got, traces_np(phi, lam_gamma), rtol=1e-12, atol=1e-12)


def test_traces_float32(rng):
    phi = normalised_features(rng, 100, 16)
    got = np.asarray(lstd.traces(jnp.asarray(phi, jnp.float32), jnp.float32(0.3 * 0.97)))
    np.testing.assert_allclose(got, traces_np(phi, 0.3 * 0.97), rtol=1e-5, atol=1e-6)


def run_package(trials, p, a0, gamma, lam, solver, dtype, masks=None, bootstraps=None):
    state = lstd.init(p, jnp.asarray(a0, dtype), solver, dtype)
    assert state.matrix.dtype == dtype
    np.testing.assert_array_equal(np.asarray(state.theta), 0.0)
    step = jax.jit(
        lambda st, phi, phin, r, m, bs: lstd.update(
            st,
            *lstd.trial_statistics(
                phi, phin, r, m, jnp.asarray(gamma, dtype), jnp.asarray(lam, dtype), bs
            ),
            solver,
        )
    )
    thetas = []
    for i, (phi, phin, r) in enumerate(trials):
        t = len(r)
        m = np.ones(t) if masks is None else masks[i]
        bs = np.ones(t) if bootstraps is None else bootstraps[i]
        cast = lambda v: jnp.asarray(v, dtype)  # noqa: E731
        state = step(state, cast(phi), cast(phin), cast(r), cast(m), cast(bs))
        thetas.append(np.asarray(state.theta, np.float64))
    return state, thetas


def run_loop(trials, p, a0, gamma, lam, masks=None, bootstraps=None):
    ref = LSTDLoop(p, a0)
    out = []
    for i, (phi, phin, r) in enumerate(trials):
        m = None if masks is None else masks[i]
        bs = None if bootstraps is None else bootstraps[i]
        out.append(ref.trial(phi, phin, r, gamma, lam, m, bs).copy())
    return ref, out


@pytest.mark.parametrize("solver", lstd.SOLVERS)
@pytest.mark.parametrize(
    ("gamma", "lam", "a0"), [(0.97, 0.3, 0.5), (0.9, 0.0, 2.0), (0.97, 1.0, 0.1)]
)
def test_update_matches_per_step_loop_x64(rng, solver, gamma, lam, a0, x64):
    p, t = 25, 40
    trials = [random_trial(rng, t, p) for _ in range(5)]
    state, got = run_package(trials, p, a0, gamma, lam, solver, jnp.float64)
    ref, want = run_loop(trials, p, a0, gamma, lam)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-8, atol=1e-8 * np.abs(w).max())
    np.testing.assert_allclose(np.asarray(state.b), ref.b, rtol=1e-10, atol=1e-10)
    if solver == "solve":
        np.testing.assert_allclose(np.asarray(state.matrix), ref.a, rtol=1e-10, atol=1e-12)
    else:  # woodbury carries A^-1
        np.testing.assert_allclose(
            np.asarray(state.matrix), np.linalg.inv(ref.a), rtol=1e-7, atol=1e-9
        )


def test_trial_statistics_factors_x64(rng, x64):
    p, t, gamma, lam = 10, 30, 0.97, 0.3
    phi, phin, r = random_trial(rng, t, p)
    e, d, eb = lstd.trial_statistics(
        jnp.asarray(phi), jnp.asarray(phin), jnp.asarray(r), jnp.ones(t), gamma, lam, jnp.ones(t)
    )
    e_ref = traces_np(phi, lam * gamma)
    np.testing.assert_allclose(np.asarray(e), e_ref, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(d), phi - gamma * phin, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(eb), e_ref.T @ r, rtol=1e-12)
    # E^T D is the sum of the per-step rank-one terms of eq. (37)
    ref = sum(np.outer(e_ref[k], phi[k] - gamma * phin[k]) for k in range(t))
    np.testing.assert_allclose(np.asarray(e).T @ np.asarray(d), ref, rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("solver", lstd.SOLVERS)
def test_mask_after_termination_contributes_nothing_x64(rng, solver, x64):
    p, t, gamma, lam = 16, 30, 0.97, 0.5
    trials = [random_trial(rng, t, p) for _ in range(4)]
    ends = [30, 12, 1, 25]  # steps that happened in each trial
    masks = [(np.arange(t) < n).astype(float) for n in ends]
    # garbage after the end must not matter
    trials = [
        (np.where(m[:, None] > 0, phi, 7.0), phin, np.where(m > 0, r, -1e6))
        for (phi, phin, r), m in zip(trials, masks, strict=True)
    ]
    _, got = run_package(trials, p, 0.5, gamma, lam, solver, jnp.float64, masks=masks)
    _, want = run_loop(trials, p, 0.5, gamma, lam, masks=masks)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-8, atol=1e-8 * np.abs(w).max())
    # equivalently: the trial truncated to the steps that happened
    truncated = [(phi[:n], phin[:n], r[:n]) for (phi, phin, r), n in zip(trials, ends, strict=True)]
    _, want2 = run_loop(truncated, p, 0.5, gamma, lam)
    np.testing.assert_allclose(got[-1], want2[-1], rtol=1e-8, atol=1e-8 * np.abs(want2[-1]).max())


@pytest.mark.parametrize("solver", lstd.SOLVERS)
def test_bootstrap_zero_drops_the_next_state_term_x64(rng, solver, x64):
    p, t, gamma, lam = 16, 20, 0.97, 0.3
    trials = [random_trial(rng, t, p) for _ in range(3)]
    bootstraps = [np.ones(t) for _ in trials]
    bootstraps[0][-1] = 0.0  # terminal next state at the last step
    bootstraps[1][7] = 0.0  # and in the middle, with the mask cutting the trial there
    masks = [np.ones(t), (np.arange(t) <= 7).astype(float), np.ones(t)]
    _, got = run_package(
        trials, p, 0.5, gamma, lam, solver, jnp.float64, masks=masks, bootstraps=bootstraps
    )
    _, want = run_loop(trials, p, 0.5, gamma, lam, masks=masks, bootstraps=bootstraps)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-8, atol=1e-8 * np.abs(w).max())
    # and it is not the same as bootstrapping everywhere
    _, other = run_loop(trials, p, 0.5, gamma, lam, masks=masks)
    assert not np.allclose(got[0], other[0], rtol=1e-4)


def test_init_a0():
    st = lstd.init(5, jnp.float32(0.5), "solve")
    np.testing.assert_allclose(np.asarray(st.matrix), 0.5 * np.eye(5))
    st = lstd.init(5, jnp.float32(0.5), "woodbury")
    np.testing.assert_allclose(np.asarray(st.matrix), 2.0 * np.eye(5))  # A_0^-1
    assert st.b.shape == (5,) and st.theta.shape == (5,)


def test_woodbury_float32_close_to_solve_after_20_trials(rng):
    """The pendulum's sizes: 400 features, 100 steps per trial, 20 trials, in float32."""
    p, t, gamma, lam = 400, 100, 0.97, 0.3
    trials = [random_trial(rng, t, p) for _ in range(20)]
    _, wood = run_package(trials, p, 0.5, gamma, lam, "woodbury", jnp.float32)
    _, solve = run_package(trials, p, 0.5, gamma, lam, "solve", jnp.float32)
    with jax.enable_x64(True):
        _, exact = run_package(trials, p, 0.5, gamma, lam, "solve", jnp.float64)
    # measured: about 1e-6 of the largest |theta| for both solvers
    for k in (0, 4, 19):
        scale = np.abs(exact[k]).max()
        assert np.abs(solve[k] - exact[k]).max() <= 1e-4 * scale, k
        assert np.abs(wood[k] - exact[k]).max() <= 1e-4 * scale, k
        assert np.abs(wood[k] - solve[k]).max() <= 1e-4 * scale, k


def _sparse_update_script():
    """benchmarks/sparse_update.py, the sparse-feature variant measured and not kept (README)."""
    from toolhelp import benchmark_module

    return benchmark_module("sparse_update")


def test_the_sparse_feature_update_of_the_benchmark_equals_the_shipped_one():
    """The benchmark's variant (traces moved onto the temporal differences, features cut to a
    7 x 7 window) computes the shipped update, so its timing compares like with like; a 1 x 1
    window is visibly different, so the comparison can fail."""
    script = _sparse_update_script()
    c, states, r = script.trajectories(2, steps=30)
    ref = jax.jit(jax.vmap(script.dense_update))(c, states, r)
    scale = float(jnp.max(jnp.abs(ref)))
    for w, close in ((3, True), (0, False)):
        sparse = jax.vmap(lambda c, s, r, w=w: script.sparse_update(c, s, r, w))
        err = float(jnp.max(jnp.abs(jax.jit(sparse)(c, states, r) - ref))) / scale
        assert (err < 1e-5) == close, (w, err)
