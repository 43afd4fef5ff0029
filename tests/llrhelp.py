"""LLR memory specs for the tests that build memories by hand (approx/llr.py)."""

from __future__ import annotations

from vgbp_jax.approx import llr


def spec_of(mem: llr.LLRMemory, k: int, periodic, **rules) -> llr.LLRSpec:
    """The spec of ``mem``'s shapes, with K = ``k``, the inputs ``periodic`` and ``rules``
    (``replace``, ``metric``, ``extrapolate``, ...)."""
    return llr.LLRSpec(mem.valid.shape[0], k, tuple(periodic), mem.y.shape[0], **rules)


def empty(n_slots: int, n_in: int, n_out: int, dtype=None, replace: str = "fifo") -> llr.LLRMemory:
    """An empty memory of N = ``n_slots`` samples (x: n_in, y: n_out), with the per-sample
    measure where ``replace`` keeps one."""
    return llr.init(llr.LLRSpec(n_slots, 1, (False,) * n_in, n_out, replace), dtype)
