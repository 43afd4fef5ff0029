"""VGBP-LSTD on the pendulum (Algorithm 1, Section VI-A.4) as a plain per-step Python loop.

One seed, float64. Per trial: reset to [pi, 0]; choose a_0 at s_0; for k = 0 .. 99 apply a_k,
observe r_{k+1} (eq. (41) on s_k, a_k) and s_{k+1}, accumulate the critic statistics
(eqs. (36)-(38)), insert [s_k, a_k | s_{k+1} - s_k] into the model memory (Algorithm 1 line 10;
the state difference is wrapped), then choose a_{k+1} at s_{k+1} (lines 12-16: the model queried
at [s_{k+1}, 0] for beta^P_a, eq. (42), exploration eq. (31) on steps k + 1 = 0, 3, 6, ...). At the
end of the trial theta = A^-1 b (eq. (39)). The return of a trial is the undiscounted sum of its
rewards.

These are the conventions of ``vgbp_jax.agents.vgbp`` and ``vgbp_jax.loop``, so the two give
statistically comparable learning curves (not the same numbers: the noise streams differ).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np

from vgbp_jax.reference import kernels as K
from vgbp_jax.reference.pendulum import (
    PendulumParams,
    pendulum_reset,
    pendulum_reward,
    pendulum_step,
    wrap_angle,
)


@dataclasses.dataclass(frozen=True)
class Settings:
    """The learning settings of VGBP-LSTD on the pendulum (Tables I-II, Section VI-A)."""

    gamma: float = 0.97  # Table I
    lam: float = 0.3  # lambda, Section VI-A.4
    a0: float = 0.5  # A_0 = a0 I
    rbf_counts: tuple[int, int] = (20, 20)
    rbf_low: tuple[float, float] = (-math.pi, -25.0)
    rbf_high: tuple[float, float] = (math.pi, 25.0)
    memory: int = 2500  # N, Table II
    neighbours: int = 30  # K, Table II
    scaling: tuple[float, float, float] = (1.0, 0.1, 1.0)  # diag(W) over [theta, theta_dot, a]
    ridge: float = 1e-6
    sigma: float = 1.0  # epsilon ~ N(0, sigma^2)
    every: int = 3  # explore on steps 0, 3, 6, ...
    pendulum: PendulumParams = dataclasses.field(default_factory=PendulumParams)


def make_settings(**overrides: Any) -> Settings:
    """Settings with the given fields replaced; pendulum fields (``dt``, ``steps``, ...) may be
    given directly. An unknown name raises TypeError."""
    own = {f.name for f in dataclasses.fields(Settings)}
    env_fields = {f.name for f in dataclasses.fields(PendulumParams)}
    env_over = {k: v for k, v in overrides.items() if k in env_fields and k not in own}
    unknown = set(overrides) - own - env_fields
    if unknown:
        raise TypeError(f"unknown settings: {', '.join(sorted(unknown))}")
    s = dataclasses.replace(Settings(), **{k: v for k, v in overrides.items() if k in own})
    return dataclasses.replace(s, pendulum=dataclasses.replace(s.pendulum, **env_over))


STATE_PERIODIC = np.array([True, False])
MODEL_PERIODIC = np.array([True, False, False])  # over [theta, theta_dot, a]


class VGBPLSTDAgent:
    """The critic (A, b, theta over the RBF grid) and the process model (an LLR memory)."""

    def __init__(self, settings: Settings) -> None:
        self.cfg = settings
        self.grid = K.make_rbf_grid(
            settings.rbf_counts, settings.rbf_low, settings.rbf_high, tuple(STATE_PERIODIC)
        )
        self.a, self.b = K.lstd_init(self.grid.size, settings.a0)
        self.theta = np.zeros(self.grid.size)
        self.model = K.LLRMemory(settings.memory, 3, 2)
        self.w = np.asarray(settings.scaling, dtype=float)

    def model_jacobian(self, s: np.ndarray) -> np.ndarray:
        """beta^P_a (2 x 1) of eq. (32) from the LLR model queried at [s, 0]."""
        q = np.concatenate([s, [0.0]])
        beta = K.llr_query(
            self.model, q, self.w, self.cfg.neighbours, self.cfg.ridge, MODEL_PERIODIC
        )
        return beta[:, 2:3]

    def greedy(self, s: np.ndarray) -> np.ndarray:
        """Eq. (42) with dV/ds from eq. (34), saturated."""
        env = self.cfg.pendulum
        dv_ds = K.value_gradient(self.theta, s, self.grid)
        return K.greedy_action(
            dv_ds, self.model_jacobian(s), self.cfg.gamma, np.asarray(env.p), env.a_max
        )

    def act(self, s: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
        """Algorithm 1 lines 14-16: the greedy action, then exploration eq. (31)."""
        a = self.greedy(s)
        z = rng.standard_normal(1) if k % self.cfg.every == 0 else np.zeros(1)
        return K.explore(a, z, k, self.cfg.sigma, self.cfg.every, self.cfg.pendulum.a_max)

    def observe_model(self, s: np.ndarray, a: np.ndarray, s_next: np.ndarray) -> None:
        """Algorithm 1 line 10: insert [s_k, a_k | s_{k+1} - s_k] (angle difference wrapped)."""
        dy = s_next - s
        dy[0] = float(wrap_angle(dy[0]))
        self.model.insert(np.concatenate([s, a]), dy)

    def end_of_trial(self) -> None:
        """Eq. (39) after every trial (Section VI-A.4)."""
        self.theta = K.lstd_solve(self.a, self.b)


def run_trial(agent: VGBPLSTDAgent, rng: np.random.Generator) -> float:
    """One trial of Algorithm 1; returns the undiscounted sum of its rewards."""
    cfg, env = agent.cfg, agent.cfg.pendulum
    s = pendulum_reset(env)
    a = agent.act(s, 0, rng)
    phi = K.rbf_features(s, agent.grid)
    e = np.zeros(agent.grid.size)  # the trace restarts every trial
    total = 0.0
    for k in range(env.steps):
        a = K.saturate(a, env.a_max)
        r = pendulum_reward(s, a, env)  # eq. (41)
        s_next = pendulum_step(s, a, env)
        phi_next = K.rbf_features(s_next, agent.grid)
        e = K.lstd_trace(e, phi, cfg.gamma, cfg.lam)  # eq. (36)
        K.lstd_accumulate(agent.a, agent.b, e, phi, phi_next, r, cfg.gamma)  # eqs. (37)-(38)
        agent.observe_model(s, a, s_next)
        a = agent.act(s_next, k + 1, rng)
        total += r
        s, phi = s_next, phi_next
    agent.end_of_trial()
    return total


def run_vgbp_lstd(seed: int, trials: int, **settings: Any) -> np.ndarray:
    """Learn for ``trials`` trials from scratch with ``numpy.random.default_rng(seed)``; returns the
    return of every trial (shape (trials,)). ``settings`` override fields of ``Settings`` (or of
    ``PendulumParams``)."""
    agent = VGBPLSTDAgent(make_settings(**settings))
    rng = np.random.default_rng(seed)
    return np.array([run_trial(agent, rng) for _ in range(trials)])


def seed_steps_per_second(trials: int = 20, seed: int = 0, **settings: Any) -> float:
    """Time ``run_vgbp_lstd`` for one seed: interaction steps per second of wall time."""
    steps = make_settings(**settings).pendulum.steps
    t0 = time.perf_counter()
    run_vgbp_lstd(seed, trials, **settings)
    return trials * steps / (time.perf_counter() - t0)
