"""The straightforward baseline of the speed comparison (docs/performance.md).

VGBP-LSTD on the pendulum written the direct way: ``jit(vmap(run))`` over seeds, where ``run`` scans
trials and steps, the RBF features are evaluated over all 400 centres (eqs. (24)-(25)), A and b get
a rank-one update every step (eqs. (36)-(38)), theta = solve(A, b) after every trial (eq. (39)), and
the LLR model keeps its samples as rows, wraps angle differences with ``jnp.mod`` and takes
``lax.top_k`` over the whole memory before an affine least-squares fit. Same settings and the same
environment as the engine; only the formulation of the loop and the kernels differs.

    python benchmarks/straightforward.py [--seeds 20] [--trials 200]

prints compile and run seconds; time the whole process with ``time`` for the bar.
"""

from __future__ import annotations

import argparse
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from vgbp_jax.envs import pendulum


def build(seeds: int, trials: int):
    """The jitted straightforward program and its input (one key per seed)."""
    params = pendulum.PendulumParams()
    gamma, lam, a0, sigma = 0.97, 0.3, 0.5, 1.0
    n_mem, k_nn, w = 2500, 30, jnp.array([1.0, 0.1, 1.0])
    th_c = -math.pi + 2 * math.pi / 20 * np.arange(20)
    v_c = np.linspace(-25, 25, 20)
    centres = jnp.asarray(np.stack(np.meshgrid(th_c, v_c, indexing="ij"), -1).reshape(-1, 2))
    inv_b = jnp.asarray(
        [2 * math.log(2) / (math.pi / 20) ** 2, 2 * math.log(2) / (25 / 19) ** 2], jnp.float32
    )

    def phi(s):
        d = s - centres
        d = d.at[:, 0].set(jnp.mod(d[:, 0] + math.pi, 2 * math.pi) - math.pi)
        e = jnp.exp(-0.5 * jnp.sum(d * d * inv_b, -1))
        return e / jnp.sum(e)

    def value(theta, s):
        return theta @ phi(s)

    def wrap(x):
        return jnp.mod(x + math.pi, 2 * math.pi) - math.pi

    def llr_insert(mem, x, y):
        xs, ys, valid, count = mem
        slot = count % n_mem
        return xs.at[slot].set(x), ys.at[slot].set(y), valid.at[slot].set(True), count + 1

    def llr_query(mem, q):
        xs, ys, valid, _ = mem
        dx = (xs - q).at[:, 0].set(wrap(xs[:, 0] - q[0]))
        d2 = jnp.where(valid, jnp.sum((dx * w) ** 2, -1), jnp.inf)
        _, idx = jax.lax.top_k(-d2, k_nn)
        x = jnp.concatenate([dx[idx], jnp.ones((k_nn, 1))], -1) * valid[idx][:, None]
        return jnp.linalg.solve(x.T @ x + 1e-6 * jnp.eye(4), x.T @ ys[idx]).T  # eq. (21)

    def run(key):
        def trial(carry, key):
            a_mat, b, theta, mem = carry

            def step(c, xs):
                s, a, e, a_mat, b, mem = c
                k, key = xs
                r = pendulum.reward(s, a, params)
                s2 = pendulum.dynamics(s, a, params)
                e = lam * gamma * e + phi(s)
                a_mat = a_mat + jnp.outer(e, phi(s) - gamma * phi(s2))
                b = b + e * r
                y = (s2 - s).at[0].set(wrap(s2[0] - s[0]))
                mem = llr_insert(mem, jnp.concatenate([s, a]), y)
                beta = llr_query(mem, jnp.concatenate([s2, jnp.zeros(1)]))
                g = jax.grad(value, argnums=1)(theta, s2)
                a2 = jnp.clip(0.5 * gamma * (g @ beta[:, 2:3]), -3, 3)
                eps = jnp.where((k + 1) % 3 == 0, sigma * jax.random.normal(key, (1,)), 0.0)
                a2 = jnp.clip(a2 + eps, -3, 3)
                return (s2, a2, e, a_mat, b, mem), r

            s0 = jnp.array([-math.pi, 0.0])
            a_init = jnp.clip(sigma * jax.random.normal(key, (1,)), -3, 3)
            c0 = (s0, a_init, jnp.zeros(400), a_mat, b, mem)
            xs = (jnp.arange(100), jax.random.split(key, 100))
            (_, _, _, a_mat, b, mem), r = jax.lax.scan(step, c0, xs)
            theta = jnp.linalg.solve(a_mat, b)
            return (a_mat, b, theta, mem), r.sum()

        mem = (jnp.zeros((n_mem, 3)), jnp.zeros((n_mem, 2)), jnp.zeros(n_mem, bool), 0)
        carry = (a0 * jnp.eye(400), jnp.zeros(400), jnp.zeros(400), mem)
        _, returns = jax.lax.scan(trial, carry, jax.random.split(key, trials))
        return returns

    keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(0), s))(
        jnp.arange(seeds, dtype=jnp.uint32)
    )
    return jax.jit(jax.vmap(run)), keys


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--trials", type=int, default=200)
    args = ap.parse_args()
    fn, keys = build(args.seeds, args.trials)
    t0 = time.perf_counter()
    compiled = fn.lower(keys).compile()
    t1 = time.perf_counter()
    returns = np.asarray(jax.block_until_ready(compiled(keys)))
    t2 = time.perf_counter()
    steps = args.seeds * args.trials * 100
    print(
        f"straightforward: compile {t1 - t0:.1f} s, run {t2 - t1:.1f} s, "
        f"{steps / (t2 - t1):,.0f} seed-steps/s; final mean return "
        f"{returns[:, -max(1, args.trials // 10) :].mean():.0f}"
    )


if __name__ == "__main__":
    main()
