"""Normalised Gaussian RBF network, eqs. (23)-(25), and its state gradient, eqs. (34)-(35)."""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vgbp_jax.approx import rbf

PI = math.pi
PENDULUM = dict(counts=[20, 20], low=[-PI, -25.0], high=[PI, 25.0], periodic=[True, False])


def wrap_np(x):
    return np.mod(np.asarray(x, np.float64) + np.pi, 2.0 * np.pi) - np.pi


def centres_axes_np(counts, low, high, periodic):
    """Section VI-A.3's equidistant grid: a periodic axis has n centres around the circle
    (low + i (high - low) / n), an ordinary axis n centres from low to high inclusive."""
    axes, spacing = [], []
    for n, lo, hi, per in zip(counts, low, high, periodic, strict=True):
        if per:
            h = (hi - lo) / n
            axes.append(lo + h * np.arange(n))
        else:
            axes.append(np.linspace(lo, hi, n))
            h = (hi - lo) / (n - 1)
        spacing.append(h)
    return axes, np.array(spacing)


def features_np(s, counts, low, high, periodic):
    """Eqs. (24)-(25) evaluated directly over all prod(counts) centres, in float64.

    B is diagonal with the un-normalised Gaussian equal to 1/2 halfway between neighbours:
    exp(-(h/2)^2 / (2 b)) = 1/2. Centres are ordered with the last dimension varying fastest.
    """
    axes, h = centres_axes_np(counts, low, high, periodic)
    b = (h / 2) ** 2 / (2 * np.log(2.0))
    centres = np.array(list(itertools.product(*axes)))  # last axis fastest
    diff = np.asarray(s, np.float64)[None, :] - centres
    for d, per in enumerate(periodic):
        if per:
            diff[:, d] = wrap_np(diff[:, d])
    phibar = np.exp(-0.5 * np.sum(diff**2 / b, axis=1))
    return phibar / phibar.sum()


def grid_of(spec, dtype=None):
    return rbf.make_grid(spec["counts"], spec["low"], spec["high"], spec["periodic"], dtype)


def test_pendulum_grid_centres():
    g = grid_of(PENDULUM)
    assert g.counts == (20, 20)
    assert g.size == 400
    np.testing.assert_allclose(
        np.asarray(g.axes[0]), -PI + np.arange(20) * 2 * PI / 20, rtol=0, atol=1e-6
    )
    np.testing.assert_allclose(np.asarray(g.axes[1]), np.linspace(-25, 25, 20), atol=1e-5)
    # -pi and pi are one centre on the circle, not two
    assert np.max(np.asarray(g.axes[0])) < PI - 0.3
    c = np.asarray(g.centres)
    assert c.shape == (400, 2)
    want = np.array(
        list(itertools.product(-PI + np.arange(20) * PI / 10, np.linspace(-25, 25, 20)))
    )
    np.testing.assert_allclose(c, want, atol=1e-5)


def test_width_gives_one_half_halfway_between_neighbours():
    g = grid_of(PENDULUM)
    inv_b = np.asarray(g.inv_width, np.float64)  # diag(B)^-1
    for d, h in enumerate([2 * PI / 20, 50 / 19]):
        assert math.exp(-0.5 * inv_b[d] * (h / 2) ** 2) == pytest.approx(0.5, rel=1e-5)


def test_neighbour_ratio_at_a_centre():
    """At a centre c_j, phi_i / phi_j = phi_bar_i(c_j) = exp(-h^2 / (2 b)) = (1/2)^4 for the next
    centre along either axis (the normalisation cancels in the ratio)."""
    g = grid_of(PENDULUM)
    i0, i1 = 7, 11
    s = jnp.asarray([g.axes[0][i0], g.axes[1][i1]])
    phi = np.asarray(rbf.features(g, s), np.float64).reshape(20, 20)
    assert phi[i0 + 1, i1] / phi[i0, i1] == pytest.approx(1 / 16, rel=1e-4)
    assert phi[i0 - 1, i1] / phi[i0, i1] == pytest.approx(1 / 16, rel=1e-4)
    assert phi[i0, i1 + 1] / phi[i0, i1] == pytest.approx(1 / 16, rel=1e-4)
    assert phi[i0 + 1, i1 + 1] / phi[i0, i1] == pytest.approx(1 / 256, rel=1e-4)
    assert phi.argmax() == i0 * 20 + i1
    # halfway between two neighbours along the angle the two are equal
    s = jnp.asarray([(g.axes[0][i0] + g.axes[0][i0 + 1]) / 2, g.axes[1][i1]])
    phi = np.asarray(rbf.features(g, s)).reshape(20, 20)
    assert phi[i0, i1] == pytest.approx(phi[i0 + 1, i1], rel=1e-5)
    assert phi[i0 + 2, i1] / phi[i0 + 1, i1] == pytest.approx(2.0 ** (-8), rel=1e-4)


def pendulum_states(rng, n=40):
    s = np.stack([rng.uniform(-PI, PI, n), rng.uniform(-30, 30, n)], axis=1)
    extra = [
        [0.0, 40.0],  # outside the velocity range of the grid
        [3.0, -40.0],
        [-1.0, 60.0],
        [-PI, 0.0],  # the hanging state
        [PI, 0.0],
        [PI - 1e-6, 12.0],
        [4.0, 3.0],  # an unwrapped angle: same as 4 - 2 pi
        [-7.0, -3.0],
        [-PI + 2 * PI / 20 * 3, 25.0],  # exactly on a centre
    ]
    return np.concatenate([s, np.array(extra)], axis=0)


def test_features_match_direct_evaluation(rng):
    g = grid_of(PENDULUM)
    feats = jax.jit(jax.vmap(lambda s: rbf.features(g, s)))
    states = pendulum_states(rng)
    got = np.asarray(feats(jnp.asarray(states, jnp.float32)), np.float64)
    assert got.shape == (len(states), 400)
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got.sum(axis=1), 1.0, rtol=1e-5)
    for s, phi in zip(states, got, strict=True):
        want = features_np(s, **PENDULUM)
        np.testing.assert_allclose(phi, want, rtol=2e-4, atol=1e-6, err_msg=f"state {s}")


def test_features_match_direct_evaluation_x64(rng, x64):
    g = grid_of(PENDULUM)
    assert g.inv_width.dtype == jnp.float64
    states = pendulum_states(rng, 20)
    got = np.asarray(jax.vmap(lambda s: rbf.features(g, s))(jnp.asarray(states)))
    for s, phi in zip(states, got, strict=True):
        np.testing.assert_allclose(phi, features_np(s, **PENDULUM), rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize(
    "spec",
    [
        dict(counts=[5, 3], low=[-1.0, -2.0], high=[1.0, 2.0], periodic=[False, False]),
        dict(counts=[3, 7], low=[0.0, -5.0], high=[2.0, 5.0], periodic=[False, False]),
        dict(counts=[8, 5], low=[-PI, -10.0], high=[PI, 10.0], periodic=[True, False]),
        dict(
            counts=[4, 3, 2],
            low=[-PI, -1.0, 0.0],
            high=[PI, 1.0, 3.0],
            periodic=[True, False, False],
        ),
        dict(counts=[6], low=[-2.0], high=[4.0], periodic=[False]),
    ],
    ids=["5x3", "3x7", "8x5-periodic", "4x3x2-mixed", "1d"],
)
def test_features_other_grids(spec, rng, x64):
    g = grid_of(spec)
    assert g.counts == tuple(spec["counts"])
    dim = len(spec["counts"])
    lo, hi = np.array(spec["low"]), np.array(spec["high"])
    span = hi - lo
    states = lo + rng.uniform(-0.3, 1.3, (25, dim)) * span  # includes points outside the grid
    got = np.asarray(jax.vmap(lambda s: rbf.features(g, s))(jnp.asarray(states)))
    for s, phi in zip(states, got, strict=True):
        np.testing.assert_allclose(phi, features_np(s, **spec), rtol=1e-9, atol=1e-14)
    # non-square grids in float32 as well
    g32 = rbf.make_grid(spec["counts"], spec["low"], spec["high"], spec["periodic"], jnp.float32)
    got32 = np.asarray(
        jax.vmap(lambda s: rbf.features(g32, s))(jnp.asarray(states, jnp.float32)), np.float64
    )
    np.testing.assert_allclose(got32, got, rtol=1e-4, atol=1e-6)


def test_features_far_outside_the_grid_are_finite():
    g = grid_of(PENDULUM)
    for s in ([0.0, 500.0], [1.0, -1e4], [100.0, 0.0], [-2.0, 3e4]):
        phi = np.asarray(rbf.features(g, jnp.asarray(s, jnp.float32)))
        assert np.all(np.isfinite(phi)), s
        assert phi.sum() == pytest.approx(1.0, rel=1e-5)
        phi, jac = rbf.features_and_jacobian(g, jnp.asarray(s, jnp.float32))
        assert np.all(np.isfinite(np.asarray(jac))), s
        grad = rbf.value_gradient(jnp.ones(400), g, jnp.asarray(s, jnp.float32))
        assert np.all(np.isfinite(np.asarray(grad))), s


def test_periodicity_across_the_wrap():
    g = grid_of(PENDULUM)
    theta = jnp.asarray(np.random.default_rng(5).normal(size=400), jnp.float32)
    for v in (0.0, -7.3, 18.0):
        a = jnp.asarray([-PI + 1e-6, v], jnp.float32)
        b = jnp.asarray([PI - 1e-6, v], jnp.float32)
        np.testing.assert_allclose(
            np.asarray(rbf.features(g, a)), np.asarray(rbf.features(g, b)), atol=1e-5
        )
        np.testing.assert_allclose(
            np.asarray(rbf.value_gradient(theta, g, a)),
            np.asarray(rbf.value_gradient(theta, g, b)),
            rtol=1e-3,
            atol=1e-3,
        )
    # a full turn changes nothing
    s = jnp.asarray([0.7, 3.0])
    np.testing.assert_allclose(
        np.asarray(rbf.features(g, s)),
        np.asarray(rbf.features(g, s.at[0].add(2 * PI))),
        atol=1e-5,
    )


def test_value_is_theta_dot_features(rng):
    g = grid_of(PENDULUM)
    theta = rng.normal(size=400)
    for s in pendulum_states(rng, 5):
        v = float(rbf.value(jnp.asarray(theta, jnp.float32), g, jnp.asarray(s, jnp.float32)))
        assert v == pytest.approx(theta @ features_np(s, **PENDULUM), rel=1e-4, abs=1e-4)


def _fd_jacobian(fun, s, eps=1e-6):
    s = np.asarray(s, np.float64)
    cols = []
    for d in range(len(s)):
        e = np.zeros_like(s)
        e[d] = eps
        cols.append((np.asarray(fun(s + e)) - np.asarray(fun(s - e))) / (2 * eps))
    return np.stack(cols, axis=-1)


GRADIENT_GRIDS = [
    PENDULUM,
    dict(counts=[5, 3], low=[-1.0, -2.0], high=[1.0, 2.0], periodic=[False, False]),
    dict(
        counts=[4, 3, 2], low=[-PI, -1.0, 0.0], high=[PI, 1.0, 3.0], periodic=[True, False, False]
    ),
]


@pytest.mark.parametrize("spec", GRADIENT_GRIDS, ids=["20x20", "5x3", "4x3x2"])
def test_jacobian_and_value_gradient_x64(spec, rng, x64):
    g = grid_of(spec)
    dim = len(spec["counts"])
    p = math.prod(spec["counts"])
    lo, hi = np.array(spec["low"]), np.array(spec["high"])
    states = lo + rng.uniform(-0.2, 1.2, (12, dim)) * (hi - lo)
    if spec is PENDULUM:
        states = np.concatenate([states, [[0.0, 40.0], [PI - 1e-3, -30.0], [-PI, 0.0]]])
    theta = jnp.asarray(rng.normal(size=p))
    jac_fd = jax.jit(lambda s: rbf.features_and_jacobian(g, s))
    vgrad = jax.jit(lambda s: rbf.value_gradient(theta, g, s))
    auto_jac = jax.jit(jax.jacobian(lambda s: rbf.features(g, s)))
    auto_grad = jax.jit(jax.grad(lambda s: rbf.value(theta, g, s)))
    for s in states:
        s = jnp.asarray(s)
        phi, jac = jac_fd(s)
        assert jac.shape == (p, dim)
        np.testing.assert_allclose(
            np.asarray(phi), features_np(np.asarray(s), **spec), rtol=1e-9, atol=1e-14
        )
        np.testing.assert_allclose(np.asarray(jac), np.asarray(auto_jac(s)), rtol=1e-7, atol=1e-12)
        fd = _fd_jacobian(lambda x: features_np(x, **spec), s)
        np.testing.assert_allclose(np.asarray(jac), fd, rtol=1e-5, atol=1e-8)
        grad = np.asarray(vgrad(s))
        assert grad.shape == (dim,)
        np.testing.assert_allclose(grad, np.asarray(auto_grad(s)), rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(grad, np.asarray(theta) @ np.asarray(jac), rtol=1e-7, atol=1e-10)
        fd = _fd_jacobian(lambda x: np.asarray(theta) @ features_np(x, **spec), s)
        np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-7)


def test_jacobian_float32_close_to_x64(rng):
    g = grid_of(PENDULUM)
    theta = rng.normal(size=400)
    states = pendulum_states(rng, 10)
    got = np.stack(
        [
            np.asarray(
                rbf.value_gradient(jnp.asarray(theta, jnp.float32), g, jnp.asarray(s, jnp.float32))
            )
            for s in states
        ]
    )
    want = np.stack(
        [_fd_jacobian(lambda x: theta @ features_np(x, **PENDULUM), s, 1e-6) for s in states]
    )
    scale = np.abs(want).max(axis=0)
    assert np.all(np.abs(got - want) <= 1e-3 * scale)


def test_features_are_jittable_and_vmappable():
    g = grid_of(PENDULUM)
    s = jnp.asarray([[0.1, 1.0], [2.0, -3.0]])
    eager = np.stack([np.asarray(rbf.features(g, x)) for x in s])
    jitted = np.asarray(jax.jit(jax.vmap(lambda x: rbf.features(g, x)))(s))
    np.testing.assert_allclose(jitted, eager, rtol=1e-6, atol=1e-9)
