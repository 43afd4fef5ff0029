"""Summary statistics of DESIGN.md: convergence trial, confidence intervals, the final window."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from vgbp_jax import results


def convergence_ref(returns_mean, final, window=5):
    """DESIGN.md: the first trial k (1-based) such that the trailing `window`-trial moving average
    of the mean return (fewer trials at the start), from k on, never drops below
    final - 0.05 |final|; None if there is no such trial."""
    r = list(map(float, returns_mean))
    n = len(r)
    moving = [
        sum(r[max(0, k - window + 1) : k + 1]) / (k + 1 - max(0, k - window + 1)) for k in range(n)
    ]
    threshold = final - 0.05 * abs(final)
    for k in range(n):
        if all(m >= threshold for m in moving[k:]):
            return k + 1
    return None


def final_of(r):
    w = max(1, round(0.1 * len(r)))
    return float(np.mean(r[-w:]))


def test_step_function():
    r = np.array([-3000.0] * 10 + [-800.0] * 20)
    final = final_of(r)
    assert final == -800.0
    # the trailing average is above -840 once its window lies past the step: trials 11..15
    assert results.convergence_trial(r, final) == 15
    assert convergence_ref(r, final) == 15


def test_step_function_small_step_converges_earlier():
    # a step smaller than 5%: the moving average is already within the band
    r = np.array([-820.0] * 10 + [-800.0] * 20)
    assert results.convergence_trial(r, -800.0) == 1
    assert convergence_ref(r, -800.0) == 1


def test_curve_that_never_settles():
    r = np.linspace(-3000.0, -800.0, 30)  # still improving at the end
    final = final_of(r)
    assert convergence_ref(r, final) is None
    assert results.convergence_trial(r, final) is None


def test_curve_that_drops_at_the_end():
    r = np.array([-800.0] * 29 + [-5000.0])
    final = final_of(r)
    assert convergence_ref(r, final) == 1  # final itself is poor: the band is wide
    assert results.convergence_trial(r, final) == 1
    # against a good final value the drop at the last trial means no convergence
    assert results.convergence_trial(r, -800.0) is None
    assert convergence_ref(r, -800.0) is None


def test_constant_curve():
    for c in (-1000.0, -749.5, 0.0):
        r = np.full(40, c)
        assert results.convergence_trial(r, final_of(r)) == 1


def test_dip_after_convergence_moves_the_trial():
    r = np.array([-3000.0] * 5 + [-800.0] * 10 + [-2000.0] + [-800.0] * 14)
    final = final_of(r)
    want = convergence_ref(r, final)
    assert want == 21  # the dip at trial 16 lowers the average of trials 16..20
    assert results.convergence_trial(r, final) == want


@pytest.mark.parametrize("seed", range(8))
def test_random_curves_against_reference(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 60))
    r = -4000 * np.exp(-np.arange(n) / rng.uniform(2, 20)) - 800 + rng.normal(0, 150, n)
    final = final_of(r)
    assert results.convergence_trial(r, final) == convergence_ref(r, final)


def test_mean_ci95_matches_student_t():
    rng = np.random.default_rng(1)
    x = rng.normal(-1000, 200, size=(20, 7))
    mean, lo, hi = results.mean_ci95(x, axis=0)
    for j in range(7):
        want = stats.t.interval(0.95, 19, loc=x[:, j].mean(), scale=stats.sem(x[:, j]))
        assert mean[j] == pytest.approx(x[:, j].mean())
        assert (lo[j], hi[j]) == pytest.approx(want, rel=1e-10)
    m1, lo1, hi1 = results.mean_ci95(x[:1], axis=0)
    np.testing.assert_allclose(m1, x[0])
    assert np.all(np.isnan(lo1)) and np.all(np.isnan(hi1))


@pytest.mark.parametrize(
    ("n", "w"), [(200, 20), (30, 3), (3, 1), (1, 1), (10, 1), (100, 10), (25, 3), (35, 4), (15, 2)]
)
def test_final_window_is_the_last_10_percent(n, w):
    assert results.final_window(n) == w


def test_summarize_keys_and_values():
    rng = np.random.default_rng(2)
    returns = -1000 + rng.normal(0, 100, size=(4, 20))
    cfg = {"experiment": "x", "env.name": "pendulum", "algorithm": "vgbp-lstd"}
    s = results.summarize(
        returns, cfg, trial_seconds=3.0, compile_seconds=1.0, run_seconds=2.0, steps=100
    )
    np.testing.assert_allclose(s["returns_mean"], returns.mean(axis=0))
    np.testing.assert_allclose(s["returns_min"], returns.min(axis=0))
    np.testing.assert_allclose(s["returns_max"], returns.max(axis=0))
    assert s["final_return_mean"] == pytest.approx(returns[:, -2:].mean())
    per_seed = returns[:, -2:].mean(axis=1)
    want = stats.t.interval(0.95, 3, loc=per_seed.mean(), scale=stats.sem(per_seed))
    assert tuple(s["final_return_ci95"]) == pytest.approx(want, rel=1e-10)
    assert s["convergence_trial"] == convergence_ref(returns.mean(axis=0), s["final_return_mean"])
    assert s["seed_steps_per_second"] == pytest.approx(4 * 20 * 100 / 2.0)
    assert s["seeds"] == 4 and s["trials"] == 20


def test_greedy_summary_fails_only_where_the_system_has_a_failure_level():
    """Pendulum: the share of seeds below -1600 per trial, None where a seed's greedy return is
    missing; the manipulator has no failure level, so only the mean."""
    g = np.array([[-1000.0, -2000.0, np.nan], [-1700.0, -1500.0, -1200.0]])
    out = results.greedy_summary(g, "pendulum")
    assert out["greedy_test_fail_fraction"] == [0.5, 0.5, None]
    assert out["greedy_test_mean"][:2] == [-1350.0, -1750.0] and out["greedy_test_mean"][2] is None
    assert list(results.greedy_summary(g, "manipulator")) == ["greedy_test_mean"]
