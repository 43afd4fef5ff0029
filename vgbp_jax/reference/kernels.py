"""The approximators and the action rule of VGBP-LSTD in plain NumPy, one equation per function.

- RBF critic features: eqs. (23)-(25), their state gradient eqs. (34)-(35), evaluated directly
  over every centre (no factorisation over the grid axes).
- LLR process model: eqs. (20)-(22) and (32), K nearest neighbours under the scaled distance
  ||diag(W) (x_i - q)||, a fixed memory of N samples with FIFO replacement once full.
- LSTD(lambda): eqs. (36)-(39) as per-step rank-one updates, theta = A^-1 b at the end of a trial.
- Action: eq. (42) (eq. (30) for the reward (41)) and exploration eq. (31).

Periodic state components (the pendulum angle) are handled on the circle: angle differences are
wrapped to [-pi, pi) wherever they occur (RBF offsets s - c_i, LLR offsets x_i - q).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from vgbp_jax.reference.pendulum import saturate, wrap_angle

# ----------------------------------------------------------------------------------------------
# Normalised Gaussian RBF network, Section IV-B
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RBFGrid:
    """Centres c_i (one row each, the last state component varying fastest), the diagonal of
    B^-1 (the same B for every centre) and which state components are angles."""

    centres: np.ndarray  # (p, D)
    inv_width: np.ndarray  # (D,), diag(B)^-1
    periodic: np.ndarray  # (D,) bool

    @property
    def size(self) -> int:
        return self.centres.shape[0]


def make_rbf_grid(
    counts: Sequence[int] = (20, 20),
    low: Sequence[float] = (-math.pi, -25.0),
    high: Sequence[float] = (math.pi, 25.0),
    periodic: Sequence[bool] = (True, False),
) -> RBFGrid:
    """The equidistant grid of Section VI-A.3 (20 x 20 over [-pi, pi] x [-25, 25] by default).

    A periodic axis has ``n`` centres ``low + i (high - low) / n`` around the circle (-pi and pi are
    the same point, so it holds one centre, not two); any other axis ``n`` centres from ``low`` to
    ``high`` inclusive. The width: the un-normalised function (25) is 1/2 halfway between two
    neighbours at spacing h, exp(-(h/2)^2 / (2 b)) = 1/2, so b = (h/2)^2 / (2 ln 2).
    """
    axes, inv_width = [], []
    for n, lo, hi, per in zip(counts, low, high, periodic, strict=True):
        if per:
            h = (hi - lo) / n
            axes.append(lo + h * np.arange(n))
        else:
            h = (hi - lo) / max(n - 1, 1)
            axes.append(np.linspace(lo, hi, n))
        inv_width.append(2.0 * math.log(2.0) / (h / 2.0) ** 2)
    mesh = np.meshgrid(*axes, indexing="ij")
    centres = np.stack([m.reshape(-1) for m in mesh], axis=-1)
    return RBFGrid(centres, np.array(inv_width), np.array(periodic, dtype=bool))


def rbf_offsets(s: np.ndarray, grid: RBFGrid) -> np.ndarray:
    """s - c_i for every centre (p x D), periodic components wrapped to [-pi, pi)."""
    diff = np.asarray(s, dtype=float)[None, :] - grid.centres
    return np.where(grid.periodic[None, :], wrap_angle(diff), diff)


def rbf_unnormalised(s: np.ndarray, grid: RBFGrid) -> np.ndarray:
    """Eq. (25): phi_bar_i(s) = exp(-1/2 (s - c_i)^T B^-1 (s - c_i)) for every centre i."""
    diff = rbf_offsets(s, grid)
    return np.exp(-0.5 * np.sum(diff * diff * grid.inv_width, axis=1))


def rbf_features(s: np.ndarray, grid: RBFGrid | None = None) -> np.ndarray:
    """Eq. (24): phi_i(s) = phi_bar_i(s) / sum_i' phi_bar_i'(s).

    Far outside the grid every phi_bar_i underflows; the exponents are then shifted by their
    maximum before the exponential (the ratio (24) does not change)."""
    grid = grid or DEFAULT_GRID
    bar = rbf_unnormalised(s, grid)
    total = bar.sum()
    if total < 1e-200:  # only far outside the grid
        diff = rbf_offsets(s, grid)
        expo = -0.5 * np.sum(diff * diff * grid.inv_width, axis=1)
        bar = np.exp(expo - expo.max())
        total = bar.sum()
    return bar / total


def rbf_value(theta: np.ndarray, s: np.ndarray, grid: RBFGrid | None = None) -> float:
    """Eq. (23): V(s) = theta^T phi(s)."""
    return float(theta @ rbf_features(s, grid))


def rbf_gradient(s: np.ndarray, grid: RBFGrid | None = None) -> np.ndarray:
    """Eq. (35), the Jacobian d phi / d s (p x D) for a diagonal B:

    d phi_i / d s = -phi_i (B^-1 (s - c_i) + sum_j (d phi_bar_j / d s) / sum_j phi_bar_j),
    with d phi_bar_j / d s = -phi_bar_j B^-1 (s - c_j) (the derivative of eq. (25)), so that
    sum_j (d phi_bar_j / d s) / sum_j phi_bar_j = -sum_j phi_j B^-1 (s - c_j).
    """
    grid = grid or DEFAULT_GRID
    phi = rbf_features(s, grid)
    u = rbf_offsets(s, grid) * grid.inv_width  # rows B^-1 (s - c_i)
    dbar_over_total = -(phi[:, None] * u).sum(axis=0)  # sum_j d phi_bar_j/ds / sum_j phi_bar_j
    return -phi[:, None] * (u + dbar_over_total[None, :])


def value_gradient(theta: np.ndarray, s: np.ndarray, grid: RBFGrid | None = None) -> np.ndarray:
    """Eq. (34): dV/ds = theta^T d phi / d s (a row of length D)."""
    return theta @ rbf_gradient(s, grid)


DEFAULT_GRID = make_rbf_grid()

# ----------------------------------------------------------------------------------------------
# Local linear regression process model, Section IV-A and V-A
# ----------------------------------------------------------------------------------------------


class LLRMemory:
    """The memory M^P of N samples [x_i | y_i], one row each; FIFO replacement once full."""

    def __init__(self, n_slots: int, n_in: int, n_out: int) -> None:
        self.x = np.zeros((n_slots, n_in))
        self.y = np.zeros((n_slots, n_out))
        self.count = 0  # samples inserted so far

    @property
    def n_valid(self) -> int:
        return min(self.count, self.x.shape[0])

    def insert(self, x: np.ndarray, y: np.ndarray) -> None:
        """Store (x | y) in the next free slot, or over the oldest sample once all are full."""
        slot = self.count % self.x.shape[0]
        self.x[slot] = x
        self.y[slot] = y
        self.count += 1


def llr_offsets(x: np.ndarray, q: np.ndarray, periodic: np.ndarray) -> np.ndarray:
    """x_i - q for every row x_i, periodic components wrapped to [-pi, pi)."""
    d = np.asarray(x, dtype=float) - np.asarray(q, dtype=float)
    return np.where(periodic, wrap_angle(d), d)


def llr_nearest(
    x: np.ndarray, q: np.ndarray, w: np.ndarray, k: int, periodic: np.ndarray
) -> np.ndarray:
    """Indices of the K samples nearest to q under ||diag(W) (x_i - q)|| (all if fewer)."""
    d2 = np.sum((llr_offsets(x, q, periodic) * w) ** 2, axis=1)
    if len(d2) <= k:
        return np.arange(len(d2))
    return np.argpartition(d2, k - 1)[:k]


def llr_fit(dx: np.ndarray, y: np.ndarray, ridge: float) -> np.ndarray:
    """Eq. (21), beta = Y X^T (X X^T)^-1 with X = [dx; 1] (eq. (20)), for K neighbours given as rows
    (dx: K x n inputs relative to the query, y: K x m outputs), solved in centred form with a ridge.

    With the neighbour means dx_bar, y_bar and the centred data Xc, Yc:
    beta_x = (Yc^T Xc / K) (Xc^T Xc / K + ridge I)^-1 and the intercept y_bar - beta_x dx_bar.
    For ridge -> 0 and a full-rank neighbourhood this is exactly eq. (21). No neighbours: beta = 0.

    Returns beta = [beta_x | beta_b] (m x (n + 1)); beta_b is the prediction at the query.
    """
    k, n = dx.shape
    m = y.shape[1]
    if k == 0:
        return np.zeros((m, n + 1))
    dx_bar, y_bar = dx.mean(axis=0), y.mean(axis=0)
    xc, yc = dx - dx_bar, y - y_bar
    cov = xc.T @ xc / k + ridge * np.eye(n)
    slopes = np.linalg.solve(cov, xc.T @ yc / k).T  # m x n (cov is symmetric)
    return np.concatenate([slopes, (y_bar - slopes @ dx_bar)[:, None]], axis=1)


def llr_query(
    mem: LLRMemory,
    q: np.ndarray,
    w: np.ndarray,
    k: int,
    ridge: float,
    periodic: Sequence[bool],
) -> np.ndarray:
    """The local affine model (eq. (32) for the process model) around the query q.

    Returns beta (m x (n + 1)) in coordinates relative to q: y(x) ~ beta [x - q; 1] (eq. (22)), so
    columns 0..n-1 are dy/dx (beta^P_s, beta^P_a) and the last column is the prediction at q.
    """
    periodic = np.asarray(periodic, dtype=bool)
    n_valid = mem.n_valid
    x, y = mem.x[:n_valid], mem.y[:n_valid]
    idx = llr_nearest(x, q, np.asarray(w, dtype=float), k, periodic)
    return llr_fit(llr_offsets(x[idx], q, periodic), y[idx], ridge)


def llr_predict(beta: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """Eq. (22) at the offset dx = x - q from the query the model was fitted around."""
    return beta[:, :-1] @ dx + beta[:, -1]


# ----------------------------------------------------------------------------------------------
# LSTD(lambda), Section V-B
# ----------------------------------------------------------------------------------------------


def lstd_init(p: int, a0: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A_0 = a0 I and b_0 = 0 (Section VI-A.4)."""
    return a0 * np.eye(p), np.zeros(p)


def lstd_trace(e: np.ndarray, phi: np.ndarray, gamma: float, lam: float) -> np.ndarray:
    """Eq. (36): e_k = lambda gamma e_{k-1} + phi(s_k), with e_{-1} = 0 at the start of a trial."""
    return lam * gamma * e + phi


def lstd_accumulate(
    a: np.ndarray,
    b: np.ndarray,
    e: np.ndarray,
    phi: np.ndarray,
    phi_next: np.ndarray,
    r: float,
    gamma: float,
) -> None:
    """Eqs. (37)-(38) in place: A += e (phi(s_k) - gamma phi(s_{k+1}))^T, b += e r_{k+1}."""
    a += np.outer(e, phi - gamma * phi_next)
    b += e * r


def lstd_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Eq. (39): theta = A^-1 b."""
    return np.linalg.solve(a, b)


def lstd_trial(
    a: np.ndarray,
    b: np.ndarray,
    phi: np.ndarray,
    phi_next: np.ndarray,
    r: np.ndarray,
    gamma: float,
    lam: float,
) -> np.ndarray:
    """One trial of eqs. (36)-(38) step by step (A and b updated in place; the trace restarts),
    then eq. (39). Rows k of phi / phi_next are phi(s_k) / phi(s_{k+1}); returns theta."""
    e = np.zeros(phi.shape[1])
    for k in range(len(r)):
        e = lstd_trace(e, phi[k], gamma, lam)
        lstd_accumulate(a, b, e, phi[k], phi_next[k], float(r[k]), gamma)
    return lstd_solve(a, b)


# ----------------------------------------------------------------------------------------------
# Action selection, Section V
# ----------------------------------------------------------------------------------------------


def greedy_action(
    dv_ds: np.ndarray, beta_a: np.ndarray, gamma: float, p: np.ndarray, a_max: float
) -> np.ndarray:
    """Eq. (42), a = 1/2 gamma P^-1 (dV/ds beta^P_a)^T for a diagonal P = diag(p) (eq. (30) with
    the reward (41): -dR/da = 2 P a), then saturation to [-a_max, a_max]."""
    a = 0.5 * gamma * (np.asarray(dv_ds) @ np.asarray(beta_a)) / np.asarray(p)
    return saturate(a, a_max)


def explore(
    a: np.ndarray, z: np.ndarray, k: int, sigma: float, every: int, a_max: float
) -> np.ndarray:
    """Eq. (31), a <- sat(a + epsilon) with epsilon = sigma z, z ~ N(0, I), on the steps
    k = 0, every, 2 every, ... of a trial and epsilon = 0 on the others (Section VI-A.2)."""
    eps = sigma * np.asarray(z) if k % every == 0 else 0.0
    return saturate(np.asarray(a) + eps, a_max)
