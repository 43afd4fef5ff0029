"""Experiment configuration: one schema that checks every key before anything is compiled.

An experiment is a TOML file (``sweeps/NAME.toml``). Its keys are dotted paths into the file:
``gamma`` is top level, ``critic.lambda`` is the key ``lambda`` of the table ``[critic]``. Every key
is declared here with its type, range and whether it is *static*. Static settings change array
shapes or the program itself (numbers of RBFs, memory size N, neighbours K, the algorithm) and
select a compiled program; all the others are traced arrays, so a sweep over them is a vmap axis.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from vgbp_jax.approx.llr import METRICS, REDUNDANCY_RULES, REPLACEMENT_RULES
from vgbp_jax.approx.lstd import SOLVERS, WOODBURY_CHUNK
from vgbp_jax.envs import REGISTRY as ENVS
from vgbp_jax.envs.from_gymnax import FromGymnax, missing_extra

ALGORITHMS = ("vgbp-lstd", "vgbp-llr", "mlac", "mlac-lstd", "sarsa", "vgbp-plan")
BASELINES = ("rejax-sac", "rejax-td3", "rejax-ppo")  # rejax's deep-RL methods: vgbp_jax.deeprl
RATE_SCHEDULES = ("constant", "polynomial")


class ConfigError(ValueError):
    """A bad experiment name, key, type or value; the CLI reports it in one line, status 2."""


@dataclasses.dataclass(frozen=True)
class Setting:
    """Declaration of one configuration key."""

    kind: str  # "float", "int", "bool", "str", or a list of those: "float[]", "int[]", "bool[]"
    default: Any
    static: bool = False
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple | None = None
    doc: str = ""

    def check(self, key: str, value: Any) -> Any:
        """Return ``value`` normalised to its kind, or raise ConfigError naming the key."""
        if self.kind.endswith("[]"):
            if not isinstance(value, list | tuple):
                raise ConfigError(f"{key}: expected a list of {self.kind[:-2]}s, got {value!r}")
            item = dataclasses.replace(self, kind=self.kind[:-2])
            return [item.check(f"{key}[{i}]", v) for i, v in enumerate(value)]
        value = _coerce(key, self.kind, value)
        if self.choices is not None and value not in self.choices:
            raise ConfigError(f"{key}: {value!r} is not one of {', '.join(map(str, self.choices))}")
        if self.kind in ("float", "int"):
            if not math.isfinite(value):
                raise ConfigError(f"{key}: must be finite, got {value!r}")
            if self.lo is not None and (value < self.lo or (self.lo_open and value == self.lo)):
                raise ConfigError(f"{key}: {value!r} is out of range, {self._range()}")
            if self.hi is not None and (value > self.hi or (self.hi_open and value == self.hi)):
                raise ConfigError(f"{key}: {value!r} is out of range, {self._range()}")
        return value

    def _range(self) -> str:
        left = "(" if self.lo_open or self.lo is None else "["
        right = ")" if self.hi_open or self.hi is None else "]"
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        return f"expected a value in {left}{lo}, {hi}{right}"


def _coerce(key: str, kind: str, value: Any) -> Any:
    ok = {
        "float": isinstance(value, int | float) and not isinstance(value, bool),
        "int": isinstance(value, int) and not isinstance(value, bool),
        "bool": isinstance(value, bool),
        "str": isinstance(value, str),
    }[kind]
    if not ok:
        raise ConfigError(f"{key}: expected {'an' if kind == 'int' else 'a'} {kind}, got {value!r}")
    return float(value) if kind == "float" else value


POSITIVE = dict(lo=0.0, lo_open=True)
NONNEGATIVE = dict(lo=0.0)


def _env_settings(name: str) -> dict[str, Setting]:
    """One key ``env.FIELD`` for every field of the environment's parameter dataclass."""
    bounds = {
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
    out = {}
    for f in dataclasses.fields(ENVS[name].params_type):
        default = f.default
        kind = {float: "float", int: "int", tuple: "float[]"}[type(default)]
        default = list(default) if kind == "float[]" else default
        out[f"env.{f.name}"] = Setting(
            kind, default, static=bool(f.metadata.get("static")), **bounds.get(f.name, {})
        )
    return out


def _rate_settings(prefix: str, alpha: float) -> dict[str, Setting]:
    """The learning rate of one learner (``critic`` or ``actor``), an optax schedule
    (agents/rates.py): constant ``alpha``, or a polynomial decay from ``alpha`` to
    ``alpha * schedule_end`` over ``schedule_steps`` updates."""
    return {
        # Up to 2: the TD learners diverge to NaN at 10 (measured; the paper uses 0.04 to 0.5)
        f"{prefix}.alpha": Setting(
            "float", alpha, lo=0.0, lo_open=True, hi=2.0, doc="learning rate"
        ),
        f"{prefix}.schedule": Setting(
            "str", "constant", static=True, choices=RATE_SCHEDULES, doc="learning-rate schedule"
        ),
        f"{prefix}.schedule_steps": Setting(
            "int", 100_000, static=True, lo=1, hi=10**9, doc="updates over which the rate decays"
        ),
        f"{prefix}.schedule_end": Setting(
            "float", 0.1, lo=0.0, hi=1.0, doc="final rate as a fraction of alpha"
        ),
        f"{prefix}.schedule_power": Setting("float", 1.0, **POSITIVE, doc="decay exponent"),
    }


def _rbf_settings() -> dict[str, Setting]:
    """A normalised RBF grid, eqs. (23)-(25): 20 x 20 over [-pi, pi] x [-25, 25] (Section VI-A)."""
    return {
        "critic.rbf.counts": Setting("int[]", [20, 20], static=True, lo=1, hi=10_000),
        "critic.rbf.low": Setting("float[]", [-math.pi, -25.0]),
        "critic.rbf.high": Setting("float[]", [math.pi, 25.0]),
    }


def _llr_settings(
    prefix: str, memory: int, neighbours: int, scaling: list[float], ridge=1e-6, replace="fifo"
):
    """A fixed-size LLR memory, eqs. (20)-(22): N, K, diag(W), ridge and replacement rule."""
    return {
        f"{prefix}.memory": Setting("int", memory, static=True, lo=1, hi=10_000_000, doc="N"),
        f"{prefix}.neighbours": Setting(
            "int", neighbours, static=True, lo=1, hi=10_000_000, doc="K"
        ),
        f"{prefix}.scaling": Setting("float[]", scaling, **NONNEGATIVE, doc="diag(W)"),
        # Not below 1e-8: a smaller ridge is lost in float32 against the offset variance (slopes
        # of 1e7 for collinear neighbours at 1e-9, 1.2 at 1e-8; measured)
        f"{prefix}.ridge": Setting("float", ridge, lo=1e-8, hi=1e3),
        f"{prefix}.replace": Setting(
            "str", replace, static=True, choices=REPLACEMENT_RULES + REDUNDANCY_RULES
        ),
        # Two details of the LLR of [6]'s code (approx/llr.py): its L1 neighbour distance, and the
        # new sample's neighbours refitted to the local model when it is inserted
        f"{prefix}.metric": Setting("str", "euclidean", static=True, choices=METRICS),
        f"{prefix}.refit": Setting("bool", False, static=True, doc="see llr.refit_neighbours"),
    }


def _model_settings() -> dict[str, Setting]:
    """The LLR process model of VGBP and MLAC, eq. (32); Table II."""
    s = _llr_settings("model", 2500, 30, [1.0, 0.1, 1.0])
    s["model.query_action"] = Setting("str", "zero", static=True, choices=("zero", "previous"))
    # Not in the paper: "exact" replaces the learned model by the simulator's own Jacobian, to
    # separate what model learning costs from what critic learning costs (agents/components.py)
    s["model.kind"] = Setting(
        "str", "llr", static=True, choices=("llr", "exact"), doc="learned (LLR) or exact model"
    )
    return s


def _gaussian_exploration() -> dict[str, Setting]:
    """Eq. (31) and Section VI-A.2: epsilon ~ N(0, sigma^2) once every three steps."""
    return {
        "explore.sigma": Setting("float", 1.0, **NONNEGATIVE, doc="std of epsilon"),
        "explore.every": Setting("int", 3, lo=1, hi=1_000_000, doc="explore once every n steps"),
    }


def _timing(default: str) -> dict[str, Setting]:
    return {
        "critic.timing": Setting(
            "str", default, static=True, choices=("trial", "step"), doc="when the critic learns"
        )
    }


def _vgbp_action() -> dict[str, Setting]:
    """How VGBP maximises eq. (26) (agents/vgbp.py), and over which actions."""
    return {
        "action.selection": Setting(
            "str", "linearised", static=True, choices=("linearised", "grid"), doc="eq. (30) or (26)"
        ),
        "action.set": Setting(
            "float[]", [], static=True, doc="a discrete action set ([]: [-a, a])"
        ),
        "action.grid_points": Setting("int", 61, static=True, lo=2, hi=10_000),
    }


def _lstd_critic() -> dict[str, Setting]:
    """The RBF critic with LSTD(lambda), eqs. (23)-(25), (36)-(39)."""
    return {
        "critic.lambda": Setting("float", 0.3, lo=0.0, hi=1.0, doc="trace decay"),
        # Not below 0.01: A_0^-1 = I / a0 is carried in float32, and the Woodbury update loses
        # accuracy as a0 shrinks (a value off by 28% at 1e-4, 21% at 1e-3 in a degenerate trial;
        # singular below 1e-7; measured)
        "critic.a0": Setting("float", 0.5, lo=0.01, hi=1e6, doc="A_0 = a0 I"),
        "critic.solver": Setting("str", "woodbury", static=True, choices=SOLVERS),
        "critic.terminal_init": Setting(
            "bool", False, static=True, doc="start with a low value at known terminal states"
        ),
        # 0.01: measured best of 1, 0.1, 0.01 on the manipulator (1 and 0.1 trap the arm short of
        # the centre, where the prior's slope meets the optimistic interior)
        "critic.terminal_weight": Setting(
            "float", 0.01, **POSITIVE, doc="visits the terminal-state prior is worth"
        ),
        **_timing("trial"),
        **_rbf_settings(),
    }


def _llr_critic() -> dict[str, Setting]:
    """The LLR critic of VGBP-LLR and MLAC (Section III-B, eqs. (15)-(17); Table II)."""
    return {
        "critic.lambda": Setting("float", 0.65, lo=0.0, hi=1.0, doc="trace decay"),
        **_rate_settings("critic", 0.1),
        **_llr_settings("critic", 2000, 20, [1.0, 0.1], 1e-2, "nearest"),
        **_timing("step"),
        "critic.extrapolate": Setting("bool", True, static=True),  # see llr.no_extrapolation
        # with extrapolate false: a query outside its neighbours' box updates its nearest only
        "critic.robust_nearest": Setting("bool", False, static=True),
        # what a visit stores (components.llr_critic): V + delta, or V + alpha delta as [6]'s code
        "critic.insert": Setting("str", "target", static=True, choices=("target", "eligible")),
    }


def _mlac_actor() -> dict[str, Setting]:
    return {
        **_rate_settings("actor", 0.04),
        **_llr_settings("actor", 2000, 9, [1.0, 0.1], 1e-6, "nearest"),
        "actor.gradient_at": Setting(
            "str", "observed", static=True, choices=("observed", "predicted")
        ),
        # Three details of the MLAC code of [6] that eq. (19) leaves out (agents/mlac.py):
        "actor.reward_term": Setting("bool", False, static=True),
        "actor.saturation_margin": Setting("float", 1.0, lo=0.0, hi=1.0, lo_open=True),
        "actor.store": Setting("str", "policy", static=True, choices=("policy", "applied")),
        "actor.extrapolate": Setting("bool", True, static=True),  # see llr.no_extrapolation
        "actor.robust_nearest": Setting("bool", False, static=True),  # as critic.robust_nearest
    }


def _plan_settings() -> dict[str, Setting]:
    """The H-step planner of ``vgbp-plan`` (agents/plan.py, agents/ilqr.py; not in the paper)."""
    return {
        "plan.horizon": Setting("int", 10, static=True, lo=1, hi=1000, doc="H, steps planned"),
        "plan.iterations": Setting(
            "int", 1, static=True, lo=1, hi=1000, doc="iLQR iterations per step (warm-started)"
        ),
        "plan.candidates": Setting(
            "int", 7, static=True, lo=0, hi=100_000, doc="perturbed plans tried besides the last"
        ),
        "plan.search_every": Setting(
            "int", 1, static=True, lo=1, hi=100_000, doc="steps between candidate searches"
        ),
        "plan.spread": Setting("float", 0.33, **NONNEGATIVE, doc="their std, in units of a_max"),
        "plan.step": Setting("float", 1.0, lo=0.0, hi=1.0, lo_open=True, doc="iLQR step size"),
        "plan.regularisation": Setting("float", 0.0, **NONNEGATIVE, doc="mu added to -Q_uu"),
        "plan.curvature": Setting(
            "float", 0.0, lo=0.0, hi=1.0, doc="weight of V's Hessian in the terminal expansion"
        ),
    }


def _algorithm_settings(algorithm: str) -> dict[str, Setting]:
    """The keys of one algorithm, with the paper's pendulum values as defaults."""
    if algorithm == "vgbp-lstd":  # LSTD(lambda) over a normalised RBF grid, eqs. (36)-(39)
        return {
            **_lstd_critic(),
            **_model_settings(),
            **_gaussian_exploration(),
            **_vgbp_action(),
        }
    if algorithm == "vgbp-llr":  # Section V-B: the VGBP action with an LLR critic
        return {**_llr_critic(), **_model_settings(), **_gaussian_exploration(), **_vgbp_action()}
    if algorithm == "mlac":  # Section III-B, Table II
        return {**_llr_critic(), **_mlac_actor(), **_model_settings(), **_gaussian_exploration()}
    if algorithm == "mlac-lstd":  # MLAC's actor with VGBP-LSTD's critic (Section VII ablation)
        return {**_lstd_critic(), **_mlac_actor(), **_model_settings(), **_gaussian_exploration()}
    if algorithm == "vgbp-plan":  # beyond the paper: VGBP-LSTD's learning, H-step planning
        model = {k: v for k, v in _model_settings().items() if k != "model.query_action"}
        return {**_lstd_critic(), **model, **_gaussian_exploration(), **_plan_settings()}
    if algorithm == "sarsa":  # Section III-A and VI-A.3, eqs. (10)-(14), (43)
        return {
            "critic.lambda": Setting("float", 0.85, lo=0.0, hi=1.0, doc="trace decay"),
            "critic.trace": Setting(
                "str", "accumulating", static=True, choices=("accumulating", "replacing")
            ),
            **_rate_settings("critic", 0.5),
            **_rbf_settings(),
            "actions": Setting("float[]", [-3.0, 0.0, 3.0], static=True, doc="the action set"),
            "explore.epsilon_min": Setting("float", 0.1, lo=0.0, hi=1.0, doc="eq. (43)"),
            "explore.epsilon_decay": Setting("float", 0.96, lo=0.0, hi=1.0, doc="eq. (43)"),
        }
    raise ConfigError(f"algorithm: {algorithm!r} is not one of {', '.join(ALGORITHMS)}")


def schema(env_name: str = "pendulum", algorithm: str = "vgbp-lstd") -> dict[str, Setting]:
    """Every key an experiment of ``algorithm`` on ``env_name`` may set, with defaults."""
    s = {
        "experiment": Setting("str", "experiment", static=True, doc="name written to summary.json"),
        "algorithm": Setting("str", "vgbp-lstd", static=True, choices=ALGORITHMS),
        "seeds": Setting("int", 20, static=True, lo=1, hi=1_000_000, doc="number of seeds"),
        "seed": Setting("int", 0, static=True, lo=0, hi=2**31 - 1, doc="first seed index"),
        "trials": Setting("int", 200, static=True, lo=1, hi=1_000_000),
        "devices": Setting(
            "int", 1, static=True, lo=0, hi=4096, doc="devices sharing the seeds (0: all)"
        ),
        "micro_batch": Setting(
            "int",
            10,
            static=True,
            lo=0,
            hi=1_000_000,
            doc="runs computed together (0: all of a device's runs; results then depend on it)",
        ),
        "greedy_test": Setting(
            "bool",
            False,
            static=True,
            doc="after every trial, a trial of the greedy policy (no exploration, no learning)",
        ),
        "gamma": Setting("float", 0.97, lo=0.0, hi=1.0, hi_open=True, doc="discount factor"),
        "env.name": Setting("str", "pendulum", static=True, choices=tuple(ENVS)),
    }
    s.update(_algorithm_settings(algorithm))
    s.update(_env_settings(env_name))
    return s


def flatten(table: dict, prefix: str = "") -> dict[str, Any]:
    """Nested TOML tables to dotted keys; lists stay values."""
    out = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def unflatten(flat: dict[str, Any]) -> dict:
    out: dict = {}
    for key, v in flat.items():
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    return out


def sweeps_dirs() -> list[Path]:
    """Where experiment names are looked up: ./sweeps, then the copy shipped with the package."""
    here = Path(__file__).resolve().parent
    return [Path.cwd() / "sweeps", here / "sweeps", here.parent / "sweeps"]


def resolve(name: str) -> Path:
    """An experiment name (file in sweeps/ without .toml) or a path to a TOML file."""
    path = Path(name)
    if path.suffix == ".toml" or path.parent != Path("."):
        if path.is_file():
            return path
        raise ConfigError(f"experiment file {name} does not exist")
    for d in sweeps_dirs():
        if (d / f"{name}.toml").is_file():
            return d / f"{name}.toml"
    known = sorted({p.stem for d in sweeps_dirs() if d.is_dir() for p in d.glob("*.toml")})
    hint = difflib.get_close_matches(name, known, n=1)
    extra = f"; did you mean {hint[0]!r}?" if hint else f"; known: {', '.join(known) or 'none'}"
    raise ConfigError(f"unknown experiment {name!r}{extra}")


def parse_override(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` with VALUE in TOML syntax (``0.5``, ``[1, 0.1, 1]``, ``true``); anything that
    is not valid TOML is taken as a bare string (``solver=solve``)."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set expects KEY=VALUE, got {text!r}")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key, value


def validate(flat: dict[str, Any]) -> dict[str, Any]:
    """Check keys, types and ranges and fill defaults; returns the complete configuration."""
    if flat.get("algorithm") in BASELINES:
        return _validate_baseline(flat)
    env_name = flat.get("env.name", "pendulum")
    if env_name not in ENVS:
        raise ConfigError(f"env.name: {env_name!r} is not one of {', '.join(ENVS)}")
    _check_extra(env_name)
    algorithm = flat.get("algorithm", "vgbp-lstd")
    if algorithm not in ALGORITHMS:
        known = ", ".join(ALGORITHMS + BASELINES)
        raise ConfigError(f"algorithm: {algorithm!r} is not one of {known}")
    sch = schema(env_name, algorithm)
    for key in flat:
        if key not in sch:
            if any(key in schema(env_name, other) for other in ALGORITHMS):
                raise ConfigError(f"{key}: not a setting of algorithm {algorithm}")
            raise _unknown_key(key, sch)
    cfg = _filled(flat, sch)
    _check_consistency(cfg)
    return cfg


def _unknown_key(key: str, sch: dict[str, Setting], of: str = "") -> ConfigError:
    """The error for a key that ``sch`` lacks, with the nearest one it has."""
    hint = difflib.get_close_matches(key, list(sch), n=1)
    near = f"; did you mean {hint[0]!r}?" if hint else ""
    return ConfigError(f"unknown key {key!r}{of}{near}")


def _filled(flat: dict[str, Any], sch: dict[str, Setting]) -> dict[str, Any]:
    """Every key of ``sch``: its value in ``flat`` checked, or its default."""
    return {k: s.check(k, flat[k]) if k in flat else s.default for k, s in sch.items()}


def _check_extra(env_name: str) -> None:
    """An environment of another library (envs/from_gymnax.py) needs its optional extra."""
    if issubclass(ENVS[env_name], FromGymnax):
        problem = missing_extra()
        if problem:
            raise ConfigError(f"env.name: {env_name} {problem}")


def _validate_baseline(flat: dict[str, Any]) -> dict[str, Any]:
    """``validate`` for rejax's methods (vgbp_jax.deeprl), whose settings are rejax's fields."""
    try:
        from vgbp_jax import deeprl
    except ImportError as err:  # the extra is missing: say what to install
        raise ConfigError(f"{flat['algorithm']}: {err}") from None
    env_name = flat.get("env.name", "pendulum")
    if env_name not in deeprl.ENV_NAMES:
        raise ConfigError(f"env.name: {env_name!r} is not one of {', '.join(deeprl.ENV_NAMES)}")
    sch = deeprl.schema(flat["algorithm"], env_name)
    for key in flat:
        if key not in sch:
            raise _unknown_key(key, sch, f" for {flat['algorithm']}")
    cfg = _filled(flat, sch)
    deeprl.check(cfg)
    return cfg


SEED_LIMIT = 2**31  # every seed index must be below it


def _check_consistency(cfg: dict[str, Any]) -> None:
    env = ENVS[cfg["env.name"]]
    d, a = env.state_dim, env.action_dim
    name = cfg["experiment"]
    if not name or name in (".", "..") or any(c in name for c in "/\\"):
        # it names the default output folder, runs/NAME: a path there could write anywhere
        raise ConfigError(f"experiment: {name!r} must be a plain name, not a path")
    last = cfg["seed"] + cfg["seeds"] - 1
    if last >= SEED_LIMIT:  # stored as int32 in results.nc, used as uint32 in the keys
        raise ConfigError(
            f"seed: the seed indices {cfg['seed']} .. {last} go past {SEED_LIMIT - 1}"
        )
    lengths = {
        "critic.rbf.counts": d,
        "critic.rbf.low": d,
        "critic.rbf.high": d,
        "model.scaling": d + a,
        "critic.scaling": d,
        "actor.scaling": d,
    }
    for f in dataclasses.fields(env.params_type):  # vectors keep their default's length
        if isinstance(f.default, tuple):
            lengths[f"env.{f.name}"] = len(f.default)
    for key, n in lengths.items():
        if key in cfg and len(cfg[key]) != n:
            raise ConfigError(f"{key}: expected {n} values, got {len(cfg[key])}")
    if "actions" in cfg:
        if a != 1:
            raise ConfigError(f"actions: a discrete set needs a 1-D action; {env.name} has {a}")
        if len(cfg["actions"]) < 2:
            raise ConfigError("actions: expected at least two actions")
        if len(set(cfg["actions"])) < len(cfg["actions"]):
            raise ConfigError(f"actions: {cfg['actions']} lists an action twice")
        for i, u in enumerate(cfg["actions"]):
            if abs(u) > cfg["env.a_max"]:
                raise ConfigError(f"actions[{i}]: {u} lies outside [-env.a_max, env.a_max]")
    if "critic.rbf.counts" in cfg:
        _check_rbf(cfg, env)
    if cfg.get("model.kind") == "exact" and not getattr(env, "differentiable", True):
        raise ConfigError(
            f"model.kind: exact needs the derivatives of {env.name}'s step, which it has not; "
            "use llr"
        )
    if cfg.get("critic.terminal_init") and not hasattr(env, "terminal_projection"):
        raise ConfigError(f"critic.terminal_init: {env.name} has no terminal states")
    for prefix in ("critic", "actor"):
        if cfg.get(f"{prefix}.robust_nearest") and cfg.get(f"{prefix}.extrapolate", True):
            raise ConfigError(f"{prefix}.robust_nearest needs {prefix}.extrapolate = false")
    for prefix in ("model", "critic", "actor"):
        n, k = cfg.get(f"{prefix}.memory"), cfg.get(f"{prefix}.neighbours")
        if n is not None and k > n:
            raise ConfigError(
                f"{prefix}.neighbours: K = {k} exceeds the memory size {prefix}.memory = {n}"
            )
    if cfg.get("critic.timing") == "step" and cfg.get("critic.solver") == "solve":
        raise ConfigError("critic.timing=step needs critic.solver=woodbury (a rank-one update)")
    if cfg.get("action.set"):
        if a != 1:
            raise ConfigError(f"action.set: a discrete set needs a 1-D action; {env.name} has {a}")
        if any(abs(u) > cfg["env.a_max"] for u in cfg["action.set"]):
            raise ConfigError("action.set: every action must lie in [-env.a_max, env.a_max]")
        if len(set(cfg["action.set"])) < len(cfg["action.set"]):
            raise ConfigError(f"action.set: {cfg['action.set']} lists an action twice")
    if cfg.get("action.selection") == "grid" and a > 1 and cfg["action.grid_points"] ** a > 10_000:
        raise ConfigError("action.grid_points: the grid over every action dimension exceeds 10000")
    if cfg["devices"] > 1 and cfg.get("critic.solver") == "solve":
        # XLA:CPU hangs when several host devices run the 400 x 400 LAPACK factorisation of the
        # per-trial solve concurrently (see LAPACK_TASK_FLOPS: any batch of them is cut into
        # tasks). The Woodbury solver's 20 x 20 systems run fine in micro-batches of up to 25.
        raise ConfigError("critic.solver=solve cannot run on several devices; use woodbury")
    limit = lapack_batch_limit(cfg)
    together = cfg["micro_batch"] or -(-cfg["seeds"] // max(cfg["devices"], 1))
    if cfg["devices"] > 1 and limit is not None and together > limit:
        raise ConfigError(lapack_problem(cfg, together, limit))


# jaxlib's LAPACK kernels (0.10) cut a batch of factorisations of at least this many flops
# (batch x n^3 for n x n matrices) into tasks for XLA:CPU's thread pool, and wait for them in a
# thread of that pool. When several host devices factorise at once, every thread of the pool
# waits so and none is left to run the tasks: the run hangs, at 1% CPU (found with 100 seeds,
# micro_batch = 0, on two host devices: 50 runs at once per device).
LAPACK_TASK_FLOPS = 200_000


def lapack_batch_limit(cfg: dict[str, Any]) -> int | None:
    """The most runs that a device may compute together (one micro-batch) when several devices
    run at once: as many of the program's LAPACK factorisations as jaxlib never cuts into tasks
    (25 of the LSTD critic's 20 x 20 Woodbury capacitance inverses); None for a program without
    LAPACK calls (the LLR fits are unrolled Choleskys)."""
    if "critic.solver" not in cfg:
        return None
    n = (
        WOODBURY_CHUNK
        if cfg["critic.solver"] == "woodbury"
        else math.prod(cfg["critic.rbf.counts"])
    )
    return max(1, -(-LAPACK_TASK_FLOPS // n**3))


def lapack_problem(cfg: dict[str, Any], together: int, limit: int) -> str:
    """The one-line refusal of ``together`` runs at once per device on several devices."""
    what = f"micro_batch={cfg['micro_batch']}" if cfg["micro_batch"] else "micro_batch=0"
    return (
        f"{what} computes {together} runs at once per device; with {cfg['algorithm']}'s LAPACK "
        f"solves, more than {limit} hang XLA:CPU on several devices: set micro_batch to at most "
        f"{limit} or use one device"
    )


def check_representable(cfg: dict[str, Any], dtype=None) -> None:
    """Every traced number of ``cfg`` must survive the conversion to ``dtype`` (default: JAX's
    float type, float32 without x64): 1e39 would become inf and 1e-50 zero, silently."""
    dtype = np.dtype(dtype or jnp.result_type(float))
    info = np.finfo(dtype)
    sch = schema(cfg["env.name"], cfg["algorithm"])
    for key, value in cfg.items():
        if sch[key].static or not sch[key].kind.startswith("float"):
            continue
        for v in value if isinstance(value, list) else [value]:
            if v != 0 and not float(info.tiny) <= abs(v) <= float(info.max):
                raise ConfigError(
                    f"{key}: {v!r} is outside the range of {dtype.name} "
                    f"({info.tiny:.3g} .. {info.max:.3g} in magnitude); use --x64 for float64"
                )


def _check_rbf(cfg: dict[str, Any], env) -> None:
    bounds = zip(cfg["critic.rbf.low"], cfg["critic.rbf.high"], env().periodic(), strict=True)
    for i, (lo, hi, periodic) in enumerate(bounds):
        if not lo < hi:
            raise ConfigError(f"critic.rbf.low[{i}] must be below critic.rbf.high[{i}]")
        if periodic and abs((hi - lo) - 2 * math.pi) > 1e-6:
            # the grid of an angle wraps around the circle (approx/rbf.py)
            raise ConfigError(
                f"critic.rbf.low[{i}] .. critic.rbf.high[{i}] must span 2 pi: dimension {i} is an "
                "angle"
            )
    p = math.prod(cfg["critic.rbf.counts"])
    if p > 20_000:
        raise ConfigError(f"critic.rbf.counts: {p} basis functions is more than 20000")


def load(name: str, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Read an experiment TOML, apply overrides (dotted keys) and validate."""
    path = resolve(name)
    try:
        table = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    if "sweep" in table:
        raise ConfigError(f"{name}: a sweep file, not an experiment; run it with vgbp sweep")
    flat = flatten(table)
    flat.setdefault("experiment", path.stem)
    flat.update(overrides or {})
    return validate(flat)


def static_part(cfg: dict[str, Any]) -> tuple:
    """The hashable settings that select a compiled program."""
    sch = schema(cfg["env.name"], cfg["algorithm"])
    skip = ("experiment", "seeds", "seed", "devices")  # these never change the per-run program
    return tuple(
        (k, tuple(v) if isinstance(v, list) else v)
        for k, v in sorted(cfg.items())
        if sch[k].static and k not in skip
    )


def static_settings(cfg: dict[str, Any]) -> dict[str, Any]:
    """``static_part`` as the dict ``experiment.build`` takes (lists, not tuples)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in static_part(cfg)}


def traced_part(cfg: dict[str, Any], dtype=None) -> dict:
    """The settings that enter the program as arrays, as a nested dict (env.* excluded: see
    ``env_params``). Host (NumPy) arrays: they become device arrays when the program is called,
    without a small compiled op per setting."""
    dtype = dtype or jnp.result_type(float)
    check_representable(cfg, dtype)
    sch = schema(cfg["env.name"], cfg["algorithm"])
    flat = {}
    for k, v in cfg.items():
        if sch[k].static or k.startswith("env."):
            continue
        kind = sch[k].kind.rstrip("[]")
        flat[k] = np.asarray(v, dtype=np.int32 if kind == "int" else dtype)
    return unflatten(flat)


def env_params(cfg: dict[str, Any], dtype=None):
    """The environment's parameter dataclass with traced fields as arrays."""
    dtype = dtype or jnp.result_type(float)
    env_cls = ENVS[cfg["env.name"]]
    fields = {}
    for f in dataclasses.fields(env_cls.params_type):
        v = cfg[f"env.{f.name}"]
        fields[f.name] = v if f.metadata.get("static") else np.asarray(v, dtype)
    return env_cls.params_type(**fields)
