"""The passive return R₀ of the convergence criterion, against an independent computation."""

from __future__ import annotations

import numpy as np
import pytest

from vgbp_jax import config, runner
from vgbp_jax.reference import pendulum as ref


def test_pendulum_passive_return_matches_the_numpy_simulator():
    """100 steps of zero voltage from hanging, simulated in NumPy float64: 100 * 5 pi^2 up to
    the drift that sin(pi) != 0 gives in floating point."""
    s, total = ref.pendulum_reset(), 0.0
    for _ in range(100):
        total += ref.pendulum_reward(s, 0.0)
        s = ref.pendulum_step(s, 0.0)
    (got,) = runner.passive_returns([config.load("pendulum-vgbp-lstd")])
    assert got == pytest.approx(total, rel=1e-6)
    assert got == pytest.approx(-500 * np.pi**2, rel=1e-6)


def test_manipulator_passive_return_is_the_corners_at_rest():
    """Without gravity an arm at rest stays at rest under zero torque: each corner pays its
    reward on all 200 steps; R₀ is their mean (all four corners cost the same)."""
    cfg = config.load("manipulator-vgbp-lstd")
    corners = np.reshape(cfg["env.s0"], (4, 4))
    q = np.asarray(cfg["env.q"], float)
    want = np.mean([-(q * c * c).sum() * cfg["env.steps"] for c in corners])
    (got,) = runner.passive_returns([cfg])
    assert got == pytest.approx(want, rel=1e-6)
    assert got == pytest.approx(-50000.0, rel=1e-6)


def test_passive_return_follows_traced_reward_weights_in_one_batch():
    """Sweep points that change the reward share one program and each get their own R₀; the
    order of the answers is the order of the configurations."""
    base = config.load("pendulum-vgbp-lstd")
    doubled = config.load("pendulum-vgbp-lstd", {"env.q": [10.0, 0.1]})
    manip = config.load("manipulator-vgbp-lstd")
    got = runner.passive_returns([base, manip, doubled])
    assert got[1] == pytest.approx(-50000.0, rel=1e-6)
    assert got[2] == pytest.approx(2 * got[0], rel=1e-6)
