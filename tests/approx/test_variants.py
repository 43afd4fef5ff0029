"""The kernels compute the same numbers jitted and not (chex's variants, as rlax runs each of
its functions both ways), and the analytic derivatives are jax.grad's: the RBF value gradient of
eq. (34) and the LLR fit's slopes of eq. (21) on an affine function."""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
from llrhelp import spec_of

from vgbp_jax.approx import llr, rbf

GRID = rbf.make_grid([7, 5], [-math.pi, -5.0], [math.pi, 5.0], [True, False], jnp.float32)


class KernelVariants(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_rbf_value_gradient_is_the_derivative_of_the_value(self):
        theta = jax.random.normal(jax.random.PRNGKey(0), (35,), jnp.float32)
        gradient = self.variant(lambda th, s: rbf.value_gradient(th, GRID, s))
        for s in ([0.3, -1.2], [3.1, 4.0], [-3.1, 0.0]):  # across the wrap at +-pi too
            s = jnp.asarray(s, jnp.float32)
            got = gradient(theta, s)
            chex.assert_shape(got, (2,))
            want = jax.grad(lambda x: rbf.value(theta, GRID, x))(s)
            chex.assert_trees_all_close(got, want, rtol=1e-4, atol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_llr_query_recovers_an_affine_function_and_its_slopes(self):
        rng = np.random.default_rng(3)
        x = rng.uniform(-1.0, 1.0, (3, 200)).astype(np.float32)
        slopes = np.array([[0.5, -2.0, 1.0], [0.1, 0.0, 3.0]], np.float32)
        y = slopes @ x + np.array([[0.2], [-1.0]], np.float32)
        mem = llr.LLRMemory(jnp.asarray(x), jnp.asarray(y), jnp.ones(200, bool), jnp.int32(200))
        spec = spec_of(mem, 20, (False, False, False))
        query = self.variant(lambda q: llr.query(spec, mem, q, jnp.ones(3), jnp.float32(1e-8)))
        q = jnp.asarray([0.1, -0.2, 0.3], jnp.float32)
        beta = query(q)
        chex.assert_shape(beta, (2, 4))
        chex.assert_trees_all_close(beta[:, :3], jnp.asarray(slopes), atol=2e-3)
        prediction = jax.jacfwd(lambda p: llr.predict(beta, p - q))(q)  # eq. (22) around q
        chex.assert_trees_all_close(prediction, beta[:, :3])
        chex.assert_trees_all_close(
            beta[:, 3], jnp.asarray(slopes @ np.asarray(q) + [0.2, -1.0]), atol=1e-4
        )
