"""Timings of the jitted kernels and of a short experiment (``pytest -m benchmark``), and the
paper-scale learning check (``pytest -m slow``). Neither runs by default."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from llrhelp import spec_of

from vgbp_jax import config, runner
from vgbp_jax.approx import llr, lstd, rbf

SEEDS = 20


def _block(fn):
    return lambda *a: jax.block_until_ready(fn(*a))


@pytest.fixture(scope="module")
def grid():
    return rbf.make_grid([20, 20], [-math.pi, -25.0], [math.pi, 25.0], [True, False])


@pytest.mark.benchmark
def test_bench_rbf_value_gradient(benchmark, grid):
    theta = jax.random.normal(jax.random.PRNGKey(0), (SEEDS, 400))
    s = jax.random.uniform(jax.random.PRNGKey(1), (SEEDS, 2), minval=-3.0, maxval=3.0)
    fn = _block(jax.jit(jax.vmap(lambda t, s: rbf.value_gradient(t, grid, s))))
    fn(theta, s)
    assert benchmark(fn, theta, s).shape == (SEEDS, 2)


@pytest.mark.benchmark
def test_bench_llr_query_full_memory(benchmark):
    key = jax.random.PRNGKey(0)
    n = 2500
    mem = llr.LLRMemory(
        jax.random.normal(key, (SEEDS, 3, n)),
        jax.random.normal(key, (SEEDS, 2, n)),
        jnp.ones((SEEDS, n), bool),
        jnp.full((SEEDS,), n, jnp.int32),
    )
    w = jnp.array([1.0, 0.1, 1.0])
    q = jnp.zeros((SEEDS, 3))
    fn = _block(
        jax.jit(
            jax.vmap(lambda m, q: llr.query(spec_of(m, 30, (True, False, False)), m, q, w, 1e-6))
        )
    )
    fn(mem, q)
    assert benchmark(fn, mem, q).shape == (SEEDS, 2, 4)


@pytest.mark.benchmark
def test_bench_lstd_trial_update(benchmark):
    p, steps = 400, 100
    phi = jax.nn.softmax(jax.random.normal(jax.random.PRNGKey(0), (SEEDS, steps, p)) * 5, -1)
    state = jax.vmap(lambda _: lstd.init(p, jnp.float32(0.5), "woodbury"))(jnp.arange(SEEDS))

    def update(st, ph):
        e, d, eb = lstd.trial_statistics(
            ph, jnp.roll(ph, 1, 0), -jnp.ones(steps), jnp.ones(steps), 0.97, 0.3, jnp.ones(steps)
        )
        return lstd.update(st, e, d, eb, "woodbury")

    fn = _block(jax.jit(jax.vmap(update)))
    fn(state, phi)
    assert benchmark(fn, state, phi).theta.shape == (SEEDS, p)


@pytest.mark.benchmark
def test_bench_short_experiment(benchmark):
    cfg = config.load("pendulum-vgbp-lstd", {"seeds": SEEDS, "trials": 10})
    res = benchmark.pedantic(runner.run, args=(cfg,), rounds=1, iterations=1)
    assert np.all(np.isfinite(res.returns))


@pytest.mark.slow
def test_paper_scale_vgbp_lstd_run():
    """The main job, 20 seeds x 200 trials: the learning-quality levels this implementation
    reaches (README's results table)."""
    res = runner.run(config.load("pendulum-vgbp-lstd", {"devices": 0}))
    mean = res.returns.mean(axis=0)
    assert mean[0] <= -3000
    assert mean[-20:].mean() >= -1200
    assert res.returns.max() < -749  # never better than the optimum (docs/paper-gaps.md)
