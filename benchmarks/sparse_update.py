"""The per-trial LSTD update with sparse features against the shipped dense one (not kept).

The normalised RBFs are nearly zero beyond a few grid spacings, so each state's feature vector
could be cut to the (2w+1) x (2w+1) window around its largest feature (49 of 400 at w = 3). The
trial's change of A is then sum_j phi_j g_j^T (eqs. (36)-(37) with the traces moved onto the
temporal differences, g_j = sum_{k>=j} (lambda gamma)^(k-j) d_k), and the Woodbury update of
A^-1 needs C Phi^T and Phi C only as gathers of C's columns and rows. This script times both on
random trajectories, 10 runs at once (what each core computes in ``vgbp run``) on one host
device, and prints their relative difference:

    python benchmarks/sparse_update.py [--window 3] [--runs 10]
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import time

if __name__ == "__main__":  # one host device, as each core runs in `vgbp run`
    os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")

import jax
import jax.numpy as jnp
import numpy as np

from vgbp_jax.approx import lstd, rbf

COUNTS, T, GAMMA, LAMBDA = (20, 20), 100, 0.97, 0.3
GRID = rbf.make_grid(COUNTS, [-math.pi, -25.0], [math.pi, 25.0], (True, False), jnp.float32)


def dense_update(c, states, r):
    """The shipped update: E, D and E^T r of the trial, then five rank-20 Woodbury steps."""
    p, t = c.shape[0], r.shape[0]
    feats = jax.vmap(lambda s: rbf.features(GRID, s))
    ones = jnp.ones(t, c.dtype)
    gamma = jnp.asarray(GAMMA, c.dtype)
    e, d, eb = lstd.trial_statistics(
        feats(states[:-1]), feats(states[1:]), r, ones, gamma, LAMBDA, ones
    )
    state = lstd.LSTDState(c, jnp.zeros(p, c.dtype), jnp.zeros(p, c.dtype))
    return lstd.update(state, e, d, eb, "woodbury").matrix


def window(s, w: int):
    """Indices and values of the (2w+1)^2 features around the largest (angle axis periodic)."""
    phi = rbf.features(GRID, s).reshape(COUNTS)
    offsets = jnp.arange(-w, w + 1)
    i = (jnp.argmax(phi.sum(1)) + offsets) % COUNTS[0]
    j = jnp.clip(jnp.argmax(phi.sum(0)), w, COUNTS[1] - 1 - w) + offsets
    return (i[:, None] * COUNTS[1] + j[None, :]).reshape(-1), phi[i][:, j].reshape(-1)


def sparse_update(c, states, r, w: int = 3):
    """The same change of A^-1 from the windows: C Phi^T and Phi C gathered, one T x T solve.
    (b's update is the same in both, so only A^-1 is computed.)"""
    t = r.shape[0]
    gamma = jnp.asarray(GAMMA, c.dtype)
    idx, val = jax.vmap(lambda s: window(s, w))(states)  # (T + 1, (2w+1)^2)
    rows = jnp.einsum("km,kmp->kp", val, c[idx])  # Phi C over s_0 .. s_T
    dc = rows[:-1] - gamma * rows[1:]  # D C
    gc = lstd.trace_matrix(gamma * LAMBDA, t, c.dtype).T @ dc  # G C, g_j = sum_k>=j (lg)^(k-j) d_k
    cu = jnp.einsum("km,kmp->pk", val[:-1], c.T[idx[:-1]])  # C Phi^T, from rows of C^T
    cap = jnp.eye(t, dtype=c.dtype) + jnp.einsum("km,kmj->jk", val[:-1], gc.T[idx[:-1]])
    return c - cu @ jnp.linalg.solve(cap, gc)


def trajectories(runs: int, steps: int = T):
    """Random pendulum-like trajectories (runs, steps + 1, 2), rewards, and A_0^-1 perturbed."""
    p = math.prod(COUNTS)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    angle = jnp.cumsum(jax.random.normal(keys[0], (runs, steps + 1)) * 0.3, -1)
    speed = jax.random.normal(keys[1], (runs, steps + 1)) * 8.0
    states = jnp.stack([(angle % (2 * math.pi)) - math.pi, speed], -1).astype(jnp.float32)
    r = jnp.full((runs, steps), -10.0, jnp.float32)
    a = 0.5 * jnp.eye(p) + 0.01 * jax.random.normal(keys[2], (runs, p, p))
    return jnp.linalg.inv(a).astype(jnp.float32), states, r


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--window", type=int, default=3, help="half-width w of the kept window")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    c, states, r = trajectories(args.runs)
    out = {}
    sparse = functools.partial(sparse_update, w=args.window)
    for name, fn in (("dense (shipped)", dense_update), ("sparse", sparse)):
        f = jax.jit(jax.vmap(fn))
        out[name] = f(c, states, r).block_until_ready()
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            f(c, states, r).block_until_ready()
            times.append(time.perf_counter() - t0)
        print(
            f"{name}: median {np.median(times) * 1e3:.1f} ms, min {min(times) * 1e3:.1f} ms "
            f"a trial of {args.runs} runs"
        )
    ref, other = out.values()
    rel = float(jnp.max(jnp.abs(other - ref)) / jnp.max(jnp.abs(ref)))
    print(f"largest difference of A^-1, relative to its largest entry: {rel:.1e}")


if __name__ == "__main__":
    main()
