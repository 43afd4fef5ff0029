"""Summary statistics of summary.json: convergence trials, confidence intervals, the final
window."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from vgbp_jax import results

PASSIVE = -4934.8  # the pendulum's R₀


def moving_ref(returns_mean, window=5):
    r = list(map(float, returns_mean))
    return [
        sum(r[max(0, k - window + 1) : k + 1]) / len(r[max(0, k - window + 1) : k + 1])
        for k in range(len(r))
    ]


def first_staying_ref(moving, threshold):
    for k in range(len(moving)):
        if all(m >= threshold for m in moving[k:]):
            return k + 1
    return None


def convergence_ref(returns_mean, final, passive):
    """docs/convergence.md, written out: the first trial k (1-based) from which the trailing
    5-trial average of the mean return (trials k-4 .. k, fewer at the start) stays at or above
    final - 0.10 (final - R₀); None when final <= R₀ or no such trial."""
    if final <= passive:
        return None
    return first_staying_ref(moving_ref(returns_mean), final - 0.10 * (final - passive))


def strict_ref(returns_mean, final):
    """The strict criterion: the same with the band final - 0.05 |final|."""
    return first_staying_ref(moving_ref(returns_mean), final - 0.05 * abs(final))


def final_of(r):
    w = max(1, round(0.1 * len(r)))
    return float(np.mean(r[-w:]))


def test_step_function():
    r = np.array([-3000.0] * 10 + [-800.0] * 20)
    final = final_of(r)
    assert final == -800.0
    # threshold -800 - 0.1 * 4134.8 = -1213.5: the trailing average of trials 8..12 is
    # (3 * -3000 + 2 * -800) / 5 = -2120, of 10..14 is -1240, of 11..15 -800
    assert results.convergence_trial(r, final, PASSIVE) == 15 == convergence_ref(r, final, PASSIVE)
    # the strict band (-840) is also first met at trial 15 on a clean step
    assert results.convergence_trial_strict(r, final) == 15 == strict_ref(r, final)


def test_the_band_is_a_tenth_of_the_gain_over_the_passive_return():
    # a curve that levels off 300 below its final level: inside the band (413.5 wide) but far
    # outside the strict one (40 wide)
    r = np.array([-4900.0] * 5 + [-1100.0] * 20 + [-800.0] * 5)
    final = final_of(r)
    assert final == -800.0
    assert results.convergence_trial(r, final, PASSIVE) == 10 == convergence_ref(r, final, PASSIVE)
    assert results.convergence_trial_strict(r, final) == 30 == strict_ref(r, final)


def test_one_failed_seed_trial_moves_only_the_strict_criterion():
    """20 seeds on a plateau 40 below the final level: one seed's trial 31 at -6000 pulls the
    mean down by 243 and the 5-trial average by 49, out of the strict band (55 at -1100) but
    well inside the criterion's (383)."""
    returns = np.full((20, 60), -1140.0)
    returns[:, :10] = -4500.0
    returns[:, -6:] = -1100.0
    returns[3, 30] = -6000.0
    mean = returns.mean(axis=0)
    final = final_of(mean)
    assert final == -1100.0
    assert results.convergence_trial(mean, final, PASSIVE) == 15
    assert convergence_ref(mean, final, PASSIVE) == 15
    assert results.convergence_trial_strict(mean, final) == 36
    assert results.convergence_trial_strict(mean, final) == strict_ref(mean, final)


def test_no_convergence_when_nothing_was_learned():
    r = np.full(30, -5000.0)  # worse than hanging still
    assert results.convergence_trial(r, final_of(r), PASSIVE) is None
    assert convergence_ref(r, final_of(r), PASSIVE) is None
    r = np.full(30, PASSIVE)  # exactly the passive return: no gain either
    assert results.convergence_trial(r, PASSIVE, PASSIVE) is None


def test_curve_that_rises_only_at_the_end():
    r = np.array([-4900.0] * 27 + [-800.0] * 3)  # the average of the last 5 trials lags behind
    final = final_of(r)
    assert convergence_ref(r, final, PASSIVE) is None
    assert results.convergence_trial(r, final, PASSIVE) is None
    assert results.convergence_trial_strict(r, final) is None


def test_curve_that_drops_at_the_end():
    r = np.array([-800.0] * 29 + [-5000.0])
    final = final_of(r)
    assert final == -2200.0  # the last 10% is poor, so the band is wide
    assert results.convergence_trial(r, final, PASSIVE) == 1 == convergence_ref(r, final, PASSIVE)
    assert strict_ref(r, final) == 1 == results.convergence_trial_strict(r, final)
    # against a good final value the drop at the last trial means no convergence
    assert results.convergence_trial(r, -800.0, PASSIVE) is None
    assert results.convergence_trial_strict(r, -800.0) is None


def test_constant_curve():
    for c in (-1000.0, -749.5, 0.0):
        r = np.full(40, c)
        assert results.convergence_trial(r, final_of(r), PASSIVE) == 1
        assert results.convergence_trial_strict(r, final_of(r)) == 1


def test_nan_in_the_curve_is_not_converged():
    r = np.array([-3000.0] * 5 + [-800.0] * 20)
    r[-1] = np.nan
    assert results.convergence_trial(r, -800.0, PASSIVE) is None


def test_dip_after_convergence_moves_the_trial():
    r = np.array([-4000.0] * 5 + [-800.0] * 10 + [-5000.0, -5000.0] + [-800.0] * 13)
    final = final_of(r)
    want = convergence_ref(r, final, PASSIVE)
    assert want == 22  # the dip at trials 16-17 lowers the average of trials 16..21
    assert results.convergence_trial(r, final, PASSIVE) == want


@pytest.mark.parametrize("seed", range(8))
def test_random_curves_against_reference(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 60))
    r = -4000 * np.exp(-np.arange(n) / rng.uniform(2, 20)) - 800 + rng.normal(0, 400, n)
    final = final_of(r)
    passive = rng.uniform(-6000, -1500)
    assert results.convergence_trial(r, final, passive) == convergence_ref(r, final, passive)
    assert results.convergence_trial_strict(r, final) == strict_ref(r, final)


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
        returns,
        cfg,
        trial_seconds=3.0,
        compile_seconds=1.0,
        run_seconds=2.0,
        steps=100,
        passive_return=PASSIVE,
    )
    np.testing.assert_allclose(s["returns_mean"], returns.mean(axis=0))
    np.testing.assert_allclose(s["returns_min"], returns.min(axis=0))
    np.testing.assert_allclose(s["returns_max"], returns.max(axis=0))
    assert s["final_return_mean"] == pytest.approx(returns[:, -2:].mean())
    per_seed = returns[:, -2:].mean(axis=1)
    want = stats.t.interval(0.95, 3, loc=per_seed.mean(), scale=stats.sem(per_seed))
    assert tuple(s["final_return_ci95"]) == pytest.approx(want, rel=1e-10)
    mean, final = returns.mean(axis=0), s["final_return_mean"]
    assert s["passive_return"] == PASSIVE
    assert s["convergence_trial"] == convergence_ref(mean, final, PASSIVE)
    assert s["convergence_trial_strict"] == strict_ref(mean, final)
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
