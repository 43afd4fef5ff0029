"""The engine's settings: one frozen dataclass per component, the schema and its only defaults.

Each field is one key of an experiment file; its default is the paper's pendulum value, and its
metadata (``schema.setting``) holds its range or choices, whether it is *static* and a line of
documentation. A component used in several places (a learning rate, an LLR memory) is one class
whose defaults each use sets: ``Rate(alpha=0.04)`` is the actor's rate. A top-level component
(``Experiment``, a critic, the model, ...) has a ``prefix``, the table of its keys
(``[critic]``: ``critic.lambda``); ``schema.settings_of`` derives the flat dotted keys. Which
components an algorithm has is its entry in ``vgbp_jax.agents.ALGORITHMS``; the keys of the
environments (``env.*``) are the fields of their parameter dataclasses (``env_settings``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

from vgbp_jax.approx.llr import METRICS, REDUNDANCY_RULES, REPLACEMENT_RULES
from vgbp_jax.approx.lstd import SOLVERS
from vgbp_jax.envs import REGISTRY as ENVS
from vgbp_jax.schema import NONNEGATIVE, POSITIVE, Setting, group, inline, setting

# Declarations that several components share, each taking that component's default


def trace_decay(default: float):
    return setting(default, lo=0.0, hi=1.0, doc="trace decay", key="lambda")


def critic_timing(default: str):
    return setting(default, static=True, choices=("trial", "step"), doc="when the critic learns")


def extrapolate_switch():  # see llr.no_extrapolation
    return setting(True, static=True, doc="an LLR fit may extrapolate beyond its neighbours")


def robust_nearest_switch():  # with extrapolate false: a query outside its neighbours' box
    return setting(False, static=True, doc="a query outside its neighbours updates its nearest")


@dataclasses.dataclass(frozen=True)
class Experiment:
    """The top-level keys: what runs, how often, on which system."""

    prefix: ClassVar[str] = ""
    experiment: str = setting("experiment", static=True, doc="name written to summary.json")
    # its choices are the registered algorithms (config.schema fills them in)
    algorithm: str = setting("vgbp-lstd", static=True, doc="the algorithm")
    seeds: int = setting(20, static=True, lo=1, hi=1_000_000, doc="number of seeds")
    seed: int = setting(0, static=True, lo=0, hi=2**31 - 1, doc="first seed index")
    trials: int = setting(200, static=True, lo=1, hi=1_000_000, doc="trials per run")
    devices: int = setting(1, static=True, lo=0, hi=4096, doc="devices sharing the seeds (0: all)")
    micro_batch: int = setting(
        10,
        static=True,
        lo=0,
        hi=1_000_000,
        doc="runs computed together (0: all of a device's runs; results then depend on it)",
    )
    greedy_test: bool = setting(
        False,
        static=True,
        doc="after every trial, a trial of the greedy policy (no exploration, no learning)",
    )
    gamma: float = setting(0.97, lo=0.0, hi=1.0, hi_open=True, doc="discount factor")
    env_name: str = setting(
        "pendulum", static=True, choices=tuple(ENVS), key="env.name", doc="the system"
    )


@dataclasses.dataclass(frozen=True)
class Rate:
    """The learning rate of one learner, an optax schedule (agents/rates.py): constant
    ``alpha``, or a polynomial decay from ``alpha`` to ``alpha * schedule_end`` over
    ``schedule_steps`` updates."""

    # Up to 2: the TD learners diverge to NaN at 10 (measured; the paper uses 0.04 to 0.5)
    alpha: float = setting(0.1, lo=0.0, lo_open=True, hi=2.0, doc="learning rate")
    schedule: str = setting(
        "constant", static=True, choices=("constant", "polynomial"), doc="learning-rate schedule"
    )
    schedule_steps: int = setting(
        100_000, static=True, lo=1, hi=10**9, doc="updates over which the rate decays"
    )
    schedule_end: float = setting(0.1, lo=0.0, hi=1.0, doc="final rate as a fraction of alpha")
    schedule_power: float = setting(1.0, **POSITIVE, doc="decay exponent")


@dataclasses.dataclass(frozen=True)
class RBF:
    """A normalised RBF grid, eqs. (23)-(25): 20 x 20 over [-pi, pi] x [-25, 25] (Section VI-A)."""

    counts: tuple[int, ...] = setting(
        (20, 20), static=True, lo=1, hi=10_000, doc="RBFs per dimension"
    )
    low: tuple[float, ...] = setting((-math.pi, -25.0), doc="lower corner of the grid")
    high: tuple[float, ...] = setting((math.pi, 25.0), doc="upper corner of the grid")


@dataclasses.dataclass(frozen=True)
class LLRMemory:
    """A fixed-size LLR memory, eqs. (20)-(22): N, K, diag(W), ridge and replacement rule (the
    defaults are the process model's, Table II)."""

    memory: int = setting(2500, static=True, lo=1, hi=10_000_000, doc="N")
    neighbours: int = setting(30, static=True, lo=1, hi=10_000_000, doc="K")
    scaling: tuple[float, ...] = setting((1.0, 0.1, 1.0), **NONNEGATIVE, doc="diag(W)")
    # Not below 1e-8: a smaller ridge is lost in float32 against the offset variance (slopes
    # of 1e7 for collinear neighbours at 1e-9, 1.2 at 1e-8; measured)
    ridge: float = setting(1e-6, lo=1e-8, hi=1e3, doc="ridge of the local least-squares fit")
    replace: str = setting(
        "fifo",
        static=True,
        choices=REPLACEMENT_RULES + REDUNDANCY_RULES,
        doc="which sample a full memory drops",
    )
    # Two details of the LLR of [6]'s code (approx/llr.py): its L1 neighbour distance, and the
    # new sample's neighbours refitted to the local model when it is inserted
    metric: str = setting("euclidean", static=True, choices=METRICS, doc="neighbour distance")
    refit: bool = setting(False, static=True, doc="see llr.refit_neighbours")


def model_kind():
    # Not in the paper: "exact" replaces the learned model by the simulator's own Jacobian, to
    # separate what model learning costs from what critic learning costs (agents/components.py)
    return setting("llr", static=True, choices=("llr", "exact"), doc="learned (LLR) or exact model")


@dataclasses.dataclass(frozen=True)
class Model:
    """The LLR process model of VGBP and MLAC, eq. (32); Table II."""

    prefix: ClassVar[str] = "model"
    llr: LLRMemory = inline(LLRMemory())
    query_action: str = setting(
        "zero",
        static=True,
        choices=("zero", "previous"),
        doc="beta^P_a queried at a = 0, or at the previous action",
    )
    kind: str = model_kind()


@dataclasses.dataclass(frozen=True)
class PlanModel:
    """The process model of ``vgbp-plan``: ``Model`` without ``query_action`` (the planner
    queries the model at the actions it plans)."""

    prefix: ClassVar[str] = "model"
    llr: LLRMemory = inline(LLRMemory())
    kind: str = model_kind()


@dataclasses.dataclass(frozen=True)
class GaussianExploration:
    """Eq. (31) and Section VI-A.2: epsilon ~ N(0, sigma^2) once every three steps."""

    prefix: ClassVar[str] = "explore"
    sigma: float = setting(1.0, **NONNEGATIVE, doc="std of epsilon")
    every: int = setting(3, lo=1, hi=1_000_000, doc="explore once every n steps")


@dataclasses.dataclass(frozen=True)
class VGBPAction:
    """How VGBP maximises eq. (26) (agents/vgbp.py), and over which actions."""

    prefix: ClassVar[str] = "action"
    selection: str = setting(
        "linearised", static=True, choices=("linearised", "grid"), doc="eq. (30) or (26)"
    )
    set_: tuple[float, ...] = setting(
        (), static=True, doc="a discrete action set ([]: [-a, a])", key="set"
    )
    grid_points: int = setting(61, static=True, lo=2, hi=10_000, doc="grid per action dimension")


@dataclasses.dataclass(frozen=True)
class LSTDCritic:
    """The RBF critic with LSTD(lambda), eqs. (23)-(25), (36)-(39)."""

    prefix: ClassVar[str] = "critic"
    lambda_: float = trace_decay(0.3)
    # Not below 0.01: A_0^-1 = I / a0 is carried in float32, and the Woodbury update loses
    # accuracy as a0 shrinks (a value off by 28% at 1e-4, 21% at 1e-3 in a degenerate trial;
    # singular below 1e-7; measured)
    a0: float = setting(0.5, lo=0.01, hi=1e6, doc="A_0 = a0 I")
    solver: str = setting(
        "woodbury",
        static=True,
        choices=SOLVERS,
        doc="rank-one updates of A^-1, or A factorised every trial",
    )
    terminal_init: bool = setting(
        False, static=True, doc="start with a low value at known terminal states"
    )
    # 0.01: measured best of 1, 0.1, 0.01 on the manipulator (1 and 0.1 trap the arm short of
    # the centre, where the prior's slope meets the optimistic interior)
    terminal_weight: float = setting(
        0.01, **POSITIVE, doc="visits the terminal-state prior is worth"
    )
    timing: str = critic_timing("trial")
    rbf: RBF = group(RBF())


@dataclasses.dataclass(frozen=True)
class LLRCritic:
    """The LLR critic of VGBP-LLR and MLAC (Section III-B, eqs. (15)-(17); Table II)."""

    prefix: ClassVar[str] = "critic"
    lambda_: float = trace_decay(0.65)
    rate: Rate = inline(Rate(alpha=0.1))
    llr: LLRMemory = inline(
        LLRMemory(memory=2000, neighbours=20, scaling=(1.0, 0.1), ridge=1e-2, replace="nearest")
    )
    timing: str = critic_timing("step")
    extrapolate: bool = extrapolate_switch()
    robust_nearest: bool = robust_nearest_switch()
    # what a visit stores (components.llr_critic): V + delta, or V + alpha delta as [6]'s code
    insert: str = setting(
        "target", static=True, choices=("target", "eligible"), doc="what a visit stores"
    )


@dataclasses.dataclass(frozen=True)
class MLACActor:
    """MLAC's LLR actor (Section III-B, eq. (19); Table II)."""

    prefix: ClassVar[str] = "actor"
    rate: Rate = inline(Rate(alpha=0.04))
    llr: LLRMemory = inline(
        LLRMemory(memory=2000, neighbours=9, scaling=(1.0, 0.1), ridge=1e-6, replace="nearest")
    )
    gradient_at: str = setting(
        "observed",
        static=True,
        choices=("observed", "predicted"),
        doc="dV/ds at the observed next state, or the predicted",
    )
    # Three details of the MLAC code of [6] that eq. (19) leaves out (agents/mlac.py):
    reward_term: bool = setting(
        False, static=True, doc="add dr/da to the actor's gradient, as [6]'s code"
    )
    saturation_margin: float = setting(
        1.0,
        lo=0.0,
        hi=1.0,
        lo_open=True,
        doc="beta^P_a = 0 beyond this fraction of a_max (1: never)",
    )
    store: str = setting(
        "policy",
        static=True,
        choices=("policy", "applied"),
        doc="a visit moves pi(s_k), or the applied action",
    )
    extrapolate: bool = extrapolate_switch()
    robust_nearest: bool = robust_nearest_switch()  # as critic.robust_nearest


@dataclasses.dataclass(frozen=True)
class Planner:
    """The H-step planner of ``vgbp-plan`` (agents/plan.py, agents/ilqr.py; not in the paper)."""

    prefix: ClassVar[str] = "plan"
    horizon: int = setting(10, static=True, lo=1, hi=1000, doc="H, steps planned")
    iterations: int = setting(
        1, static=True, lo=1, hi=1000, doc="iLQR iterations per step (warm-started)"
    )
    candidates: int = setting(
        7, static=True, lo=0, hi=100_000, doc="perturbed plans tried besides the last"
    )
    search_every: int = setting(
        1, static=True, lo=1, hi=100_000, doc="steps between candidate searches"
    )
    spread: float = setting(0.33, **NONNEGATIVE, doc="their std, in units of a_max")
    step: float = setting(1.0, lo=0.0, hi=1.0, lo_open=True, doc="iLQR step size")
    regularisation: float = setting(0.0, **NONNEGATIVE, doc="mu added to -Q_uu")
    curvature: float = setting(
        0.0, lo=0.0, hi=1.0, doc="weight of V's Hessian in the terminal expansion"
    )


@dataclasses.dataclass(frozen=True)
class SarsaCritic:
    """Sarsa(lambda)'s RBF Q-function, Section III-A and VI-A.3, eqs. (10)-(14)."""

    prefix: ClassVar[str] = "critic"
    lambda_: float = trace_decay(0.85)
    trace: str = setting(
        "accumulating",
        static=True,
        choices=("accumulating", "replacing"),
        doc="eq. (13), or e = max(gamma lambda e, dQ/dtheta)",
    )
    rate: Rate = inline(Rate(alpha=0.5))
    rbf: RBF = group(RBF())


@dataclasses.dataclass(frozen=True)
class DiscreteActions:
    """Sarsa's action set."""

    prefix: ClassVar[str] = ""
    actions: tuple[float, ...] = setting((-3.0, 0.0, 3.0), static=True, doc="the action set")


@dataclasses.dataclass(frozen=True)
class EpsilonGreedy:
    """Sarsa's exploration, eq. (43)."""

    prefix: ClassVar[str] = "explore"
    epsilon_min: float = setting(0.1, lo=0.0, hi=1.0, doc="eq. (43)")
    epsilon_decay: float = setting(0.96, lo=0.0, hi=1.0, doc="eq. (43)")


# The ranges of the environments' parameters, by field name (their defaults and static-ness are
# the fields' own: envs/pendulum.py, envs/manipulator.py)
ENV_BOUNDS = {
    "inertia": POSITIVE,
    "mass": POSITIVE,
    "gravity": NONNEGATIVE,
    "length": POSITIVE,
    "damping": NONNEGATIVE,
    "resistance": POSITIVE,
    "dt": POSITIVE,
    "max_speed": POSITIVE,
    "a_max": POSITIVE,
    "q": NONNEGATIVE,
    "p": POSITIVE,  # eq. (42) divides by P
    "substeps": dict(lo=1, hi=1000),
    "steps": dict(lo=1, hi=100_000),
    "torque_constant": POSITIVE,
    "com": NONNEGATIVE,
    "viscous": NONNEGATIVE,
    "coulomb": NONNEGATIVE,
    "coulomb_speed": POSITIVE,  # a divisor in the smooth Coulomb term
    "angle_limit": POSITIVE,
    "penalty": NONNEGATIVE,
}


def env_settings(name: str) -> dict[str, Setting]:
    """One key ``env.FIELD`` for every field of the environment's parameter dataclass."""
    out = {}
    for f in dataclasses.fields(ENVS[name].params_type):
        default = f.default
        kind = {float: "float", int: "int", tuple: "float[]"}[type(default)]
        default = list(default) if kind == "float[]" else default
        static = bool(f.metadata.get("static"))
        out[f"env.{f.name}"] = Setting(kind, default, static=static, **ENV_BOUNDS.get(f.name, {}))
    return out
