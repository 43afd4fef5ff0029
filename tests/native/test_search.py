"""The compiled k-NN search of the planner's model (native.nearest) against the full search of
llr.nearest, whose indices it must reproduce bit for bit: its k-d tree is kept between calls and
patched for the slots that changed, so the tests evolve memories over many calls."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from llrhelp import spec_of
from runhelp import assert_same_run

from vgbp_jax import config, native, runner
from vgbp_jax.approx import llr

compiled = pytest.mark.skipif(not native.available(), reason="the kernel could not be compiled")


def searches(n_in: int, slots: int, k: int, periodic, prepared: bool = False):
    """(kernel, full): jitted searches of a batch of memories (x: S x n x N, valid: S x N) for a
    batch of queries each (S x C x n), with and without the kernel (``prepared``: the memories
    prepared first, llr.prepared, as the planner does)."""
    mem = llr.LLRMemory(jnp.zeros((n_in, slots)), jnp.zeros((1, slots)), jnp.zeros(slots, bool), 0)
    plain = spec_of(mem, k, periodic)
    rules = {"search": native.nearest, "prepare": native.prepare if prepared else None}
    with_kernel = spec_of(mem, k, periodic, **rules)

    def batch(spec):
        def one(x, valid, qs, w):
            m = llr.LLRMemory(x, jnp.zeros((1, x.shape[1]), x.dtype), valid, jnp.int32(0))
            m = llr.prepared(spec, m, w)
            return jax.vmap(lambda q: llr.nearest(spec, m, q, w)[0])(qs)

        return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, None)))

    return batch(with_kernel), batch(plain)


def queries(rng, x, valid, count, spread):
    """Queries near stored samples (the planner's are), and a few far from any."""
    s, n, _ = x.shape
    out = np.empty((s, count, n), np.float32)
    for i in range(s):
        idx = np.flatnonzero(valid[i]) if valid[i].any() else np.arange(x.shape[2])
        out[i] = x[i][:, rng.choice(idx, count)].T + rng.normal(0, spread, (count, n))
    out[:, -1] = rng.uniform(-6, 6, (s, n))  # far away
    out[..., 0] = (out[..., 0] + np.pi) % (2 * np.pi) - np.pi  # the angle wrapped
    return out


@compiled
@pytest.mark.parametrize("prepared", [False, True])
@pytest.mark.parametrize(("n_in", "slots", "k"), [(3, 300, 10), (3, 400, 30), (6, 500, 20)])
def test_the_search_is_the_full_search_as_memories_fill_and_change(rng, n_in, slots, k, prepared):
    """FIFO insertions, one a step (the tree patched, then built again), repeated samples,
    a sample written back bit for bit into its slot, memories with fewer than K samples, and
    two batch sizes in turn (so a memory meets another's tree); with and without a prepared
    memory."""
    periodic = (True,) + (False,) * (n_in - 1)
    kernel, full = searches(n_in, slots, k, periodic, prepared)
    w = jnp.asarray(np.linspace(1.0, 0.2, n_in).astype(np.float32))
    x = np.zeros((3, n_in, slots), np.float32)
    valid = np.zeros((3, slots), bool)
    count = 0
    for step in range(slots + 60):  # past full: slots are overwritten
        for _ in range(1 if step > 20 else 8):
            slot = count % slots
            sample = rng.normal(0, 1, (3, n_in)).astype(np.float32)
            sample[:, 0] = rng.uniform(-np.pi, np.pi, 3)
            if count % 7 == 3 and count > 10:  # a repeat of a stored sample
                sample = x[:, :, (count * 5) % min(count, slots)]
            x[:, :, slot], valid[:, slot] = sample, True
            count += 1
        if step % 9 == 4:  # slot 5 changed, then its sample written back, bit for bit
            saved = x[:, :, 5].copy()
            x[:, :, 5] = rng.normal(0, 1, (3, n_in))
        if step % 9 == 7:
            x[:, :, 5] = saved
        if step % 3 and step < slots:
            continue  # not every step: the tree meets memories several insertions apart
        s = 3 if step % 2 else 2  # the batch's size alternates
        q = jnp.asarray(queries(rng, x[:s], valid[:s], 7, 0.3))
        args = (jnp.asarray(x[:s]), jnp.asarray(valid[:s]), q, w)
        np.testing.assert_array_equal(kernel(*args), full(*args), err_msg=f"step {step}")


@compiled
def test_a_memory_of_ties_and_non_finite_queries_are_the_full_searchs(rng):
    """Many samples at one point (more tied at the K-th key than the fast path keeps), samples
    and a query that are not finite, a zero weight, and K above 32."""
    for k in (10, 40):
        kernel, full = searches(3, 300, k, (True, False, False))
        x = rng.normal(0, 1, (2, 3, 300)).astype(np.float32)
        x[0, :, :200] = x[0, :, :1]  # 200 copies of one sample
        x[1, 1, 7], x[1, 2, 9] = np.inf, np.nan  # stored samples that are not finite
        valid = np.ones((2, 300), bool)
        q = queries(rng, x, valid, 6, 0.1)
        q[0, 1] = x[0, :, 0]  # exactly at the copies
        q[1, 2, 1] = np.nan
        for w in ([1.0, 0.1, 1.0], [0.0, 1.0, 1.0]):
            args = (jnp.asarray(x), jnp.asarray(valid), jnp.asarray(q), jnp.asarray(w, jnp.float32))
            np.testing.assert_array_equal(kernel(*args), full(*args))


@compiled
def test_a_token_is_trusted_only_while_its_tree_is_unchanged(rng):
    """prepare(A), then prepare(B) at the same position (the tree is now B's), then a search of
    A with A's token: the token is stale, so the kernel checks A and gives A's neighbours. And
    the token names x and valid as they were: a write gives a memory without it."""
    periodic, w = (True, False, False), jnp.asarray([1.0, 0.1, 1.0], jnp.float32)

    def memory(seed):
        x = np.random.default_rng(seed).normal(0, 1, (3, 300)).astype(np.float32)
        return llr.LLRMemory(jnp.asarray(x), jnp.zeros((1, 300)), jnp.ones(300, bool), 300)

    a, b = memory(1), memory(2)
    spec = spec_of(a, 10, periodic, search=native.nearest, prepare=native.prepare)
    prepare = jax.jit(lambda m: llr.prepared(spec, m, w))
    search = jax.jit(lambda m, q: llr.nearest(spec, m, q, w)[0])
    full = jax.jit(lambda m, q: llr.nearest(spec_of(a, 10, periodic), m, q, w)[0])
    q = jnp.asarray(np.asarray(a.x[:, 5]) + 0.01)
    a_ready = prepare(a)
    np.testing.assert_array_equal(search(a_ready, q), full(a, q))
    prepare(b)  # the position's tree: B's
    np.testing.assert_array_equal(search(a_ready, q), full(a, q))
    assert llr.write(a_ready, jnp.int32(0), jnp.ones(3), jnp.ones(1)).token is None


@compiled
def test_the_planners_program_calls_the_kernel():
    """Its search, and its preparation of a memory (llr.prepared), as the planner calls them."""
    mem = llr.LLRMemory(jnp.zeros((3, 200)), jnp.zeros((2, 200)), jnp.ones(200, bool), 0)
    spec = spec_of(mem, 10, (True, False, False), search=native.nearest, prepare=native.prepare)
    w = jnp.ones(3)
    text = jax.jit(lambda q: llr.nearest(spec, llr.prepared(spec, mem, w), q, w)[0])
    compiled = text.lower(jnp.zeros(3)).compile().as_text()
    assert "vgbp_nearest_f32" in compiled and "vgbp_prepare_f32" in compiled


def test_without_the_kernel_the_full_search_is_traced(monkeypatch):
    monkeypatch.setattr(native, "available", lambda: False)
    mem = llr.LLRMemory(jnp.zeros((3, 200)), jnp.zeros((2, 200)), jnp.ones(200, bool), 0)
    spec = spec_of(mem, 10, (True, False, False), search=native.nearest, prepare=native.prepare)
    w = jnp.ones(3)
    text = jax.jit(lambda q: llr.nearest(spec, llr.prepared(spec, mem, w), q, w)[0])
    assert "vgbp_" not in text.lower(jnp.zeros(3)).as_text()


@compiled
@pytest.mark.slow
def test_a_planner_run_is_bitwise_the_same_with_the_full_search(monkeypatch):
    """The search changes nothing but the speed: every return and the final agents equal."""
    cfg = config.load("pendulum-vgbp-plan", {"seeds": 2, "trials": 3, "plan.candidates": 3})
    with_kernel = runner.run(cfg)
    jax.clear_caches()
    monkeypatch.setattr(native, "available", lambda: False)
    without = runner.run(cfg)
    jax.clear_caches()
    assert_same_run(with_kernel, without)
