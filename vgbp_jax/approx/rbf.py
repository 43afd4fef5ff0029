"""Normalised Gaussian RBF network, eqs. (23)-(25), and its state gradient, eqs. (34)-(35).

Periodic dimensions (the pendulum angle) are treated on the circle: their centres are spaced
equidistantly around it (``n`` centres at ``low + i (high - low) / n``, so -pi and pi are one
centre, not two) and the difference ``s - c_i`` is wrapped to [-pi, pi) before it enters eq. (25).
The value function is then continuous across the wrap at +-pi, where the hanging state lies.
Non-periodic dimensions use ``n`` centres from ``low`` to ``high`` inclusive.

Widths follow Section VI-A.3: the diagonal width B is chosen such that the un-normalised function
(25) is 0.5 halfway between two neighbouring centres, i.e. exp(-(h/2)^2 / (2 b)) = 1/2 with grid
spacing h, so b = (h/2)^2 / (2 ln 2).

Evaluation exploits the grid. With a diagonal B, eq. (25) factorises over dimensions,
phi_bar_i(s) = prod_d g_d(s_d - c_{i,d}), and on a full grid so does the normalising sum of
eq. (24), sum_i phi_bar_i = prod_d sum_j g_d(s_d - c_{j,d}). Hence phi(s) is the Kronecker product
of one normalised 1-D Gaussian vector per dimension: 20 + 20 exponentials instead of 400 for the
pendulum, with the same values (the tests check it against eqs. (24)-(25) evaluated directly).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from vgbp_jax.envs.base import wrap_angle


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RBFGrid:
    """An equidistant grid of normalised RBFs: the centres along each axis and diag(B)^-1.

    ``periodic`` is static: it selects at trace time which axes are wrapped.
    """

    axes: tuple[Float[Array, " n_d"], ...]
    inv_width: Float[Array, " D"]
    periodic: tuple[bool, ...] = dataclasses.field(metadata=dict(static=True))

    @property
    def counts(self) -> tuple[int, ...]:
        return tuple(a.shape[0] for a in self.axes)

    @property
    def size(self) -> int:
        return math.prod(self.counts)

    @property
    def centres(self) -> Float[Array, "p D"]:
        """All centres c_i, one row each, in the order of the feature vector (last axis fastest)."""
        mesh = jnp.meshgrid(*self.axes, indexing="ij")
        return jnp.stack([m.reshape(-1) for m in mesh], axis=-1)


def make_grid(
    counts: Sequence[int],
    low: Sequence[float],
    high: Sequence[float],
    periodic: Sequence[bool],
    dtype=None,
) -> RBFGrid:
    """Equidistant grid of ``prod(counts)`` centres (the last dimension varies fastest)."""
    dtype = dtype or jnp.result_type(float)
    axes, inv_width = [], []
    for n, lo, hi, per in zip(counts, low, high, periodic, strict=True):
        lo, hi = jnp.asarray(lo, dtype), jnp.asarray(hi, dtype)
        h = (hi - lo) / n if per else (hi - lo) / max(n - 1, 1)
        axes.append(lo + h * jnp.arange(n, dtype=dtype))
        inv_width.append(2.0 * math.log(2.0) / (h / 2.0) ** 2)  # phi_bar = 1/2 at h / 2
    return RBFGrid(
        tuple(axes), jnp.stack(inv_width).astype(dtype), tuple(bool(p) for p in periodic)
    )


def _axis_factors(grid: RBFGrid, s: Float[Array, " D"]):
    """Per axis d: the normalised 1-D Gaussians ghat_d and their derivative in s_d.

    ghat_d = softmax(-1/2 u_d (s_d - c_d)) with u_d = B_d^-1 (s_d - c_d) (eq. (25) along one axis,
    as a softmax so it cannot underflow to 0/0 far outside the grid), and by eq. (35) in one
    dimension d ghat_d / d s_d = -ghat_d (u_d - sum_j ghat_dj u_dj).
    """
    out = []
    for d, (c, per) in enumerate(zip(grid.axes, grid.periodic, strict=True)):
        diff = s[d] - c
        diff = wrap_angle(diff) if per else diff
        u = diff * grid.inv_width[d]
        g = jax.nn.softmax(-0.5 * diff * u)
        out.append((g, -g * (u - g @ u)))
    return out


def _kron(vectors: Sequence[jax.Array]) -> jax.Array:
    return functools.reduce(lambda a, b: (a[:, None] * b[None, :]).reshape(-1), vectors)


def features(grid: RBFGrid, s: Float[Array, " D"]) -> Float[Array, " p"]:
    """Eqs. (24)-(25): phi_i(s) = phi_bar_i(s) / sum_j phi_bar_j(s), as a Kronecker product."""
    return _kron([g for g, _ in _axis_factors(grid, s)])


def features_and_jacobian(
    grid: RBFGrid, s: Float[Array, " D"]
) -> tuple[Float[Array, " p"], Float[Array, "p D"]]:
    """phi(s) and d phi / ds (eq. (35)): column d replaces axis d's factor by its derivative."""
    f = _axis_factors(grid, s)
    phi = _kron([g for g, _ in f])
    cols = [_kron([dg if j == d else g for j, (g, dg) in enumerate(f)]) for d in range(len(f))]
    return phi, jnp.stack(cols, axis=-1)


def value(theta: Float[Array, " p"], grid: RBFGrid, s: Float[Array, " D"]) -> Float[Array, ""]:
    """Eq. (23): V(s) = theta^T phi(s)."""
    return theta @ features(grid, s)


def _contract(theta: jax.Array, vectors: Sequence[jax.Array]) -> jax.Array:
    """theta^T (v_1 kron v_2 kron ...), contracting theta as a tensor one axis at a time."""
    t = theta.reshape(tuple(v.shape[0] for v in vectors))
    for v in vectors:
        t = jnp.tensordot(v, t, axes=(0, 0))
    return t


def value_gradient(
    theta: Float[Array, " p"], grid: RBFGrid, s: Float[Array, " D"]
) -> Float[Array, " D"]:
    """Eq. (34), dV/ds = theta^T d phi / ds, contracted factor by factor (no p x D Jacobian)."""
    f = _axis_factors(grid, s)
    return jnp.stack(
        [
            _contract(theta, [dg if j == d else g for j, (g, dg) in enumerate(f)])
            for d in range(len(f))
        ]
    )
