"""Experiment configuration: one schema that checks every key before anything is compiled.

An experiment is a TOML file (``sweeps/NAME.toml``). Its keys are dotted paths into the file:
``gamma`` is top level, ``critic.lambda`` is the key ``lambda`` of the table ``[critic]``. Every key
is a field of a settings dataclass (vgbp_jax/settings.py: its default, type, range and whether it
is *static*); an algorithm's components are its entry in ``agents.ALGORITHMS``, and ``schema``
joins them into the flat dotted keys this module checks. Static settings change array shapes or
the program itself (numbers of RBFs, memory size N, neighbours K, the algorithm) and select a
compiled program; all the others are traced arrays, so a sweep over them is a vmap axis.
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import math
import tomllib
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from vgbp_jax import agents
from vgbp_jax.approx.lstd import WOODBURY_CHUNK
from vgbp_jax.envs import REGISTRY as ENVS
from vgbp_jax.envs.from_gymnax import FromGymnax, missing_extra
from vgbp_jax.schema import (  # noqa: F401 (ConfigError, Setting and the bounds: public here too)
    NONNEGATIVE,
    POSITIVE,
    ConfigError,
    Setting,
    filled,
    settings_of,
    unknown_key,
)
from vgbp_jax.settings import Experiment, env_settings

ALGORITHMS = tuple(agents.ALGORITHMS)  # the engine's names; their components: agents.ALGORITHMS
BASELINES = ("rejax-sac", "rejax-td3", "rejax-ppo")  # rejax's deep-RL methods: vgbp_jax.deeprl
TOP = Experiment()  # the top-level defaults


def schema(env_name: str = TOP.env_name, algorithm: str = TOP.algorithm) -> dict[str, Setting]:
    """Every key an experiment of ``algorithm`` on ``env_name`` may set, with defaults: the top
    level's, the algorithm's components' (agents.ALGORITHMS) and the environment's."""
    if algorithm not in agents.ALGORITHMS:
        raise ConfigError(f"algorithm: {algorithm!r} is not one of {', '.join(agents.ALGORITHMS)}")
    s = settings_of(Experiment)
    s["algorithm"] = dataclasses.replace(s["algorithm"], choices=tuple(agents.ALGORITHMS))
    for component in agents.ALGORITHMS[algorithm].components:
        s.update(settings_of(component))
    s.update(env_settings(env_name))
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
    env_name = flat.get("env.name", TOP.env_name)
    if env_name not in ENVS:
        raise ConfigError(f"env.name: {env_name!r} is not one of {', '.join(ENVS)}")
    _check_extra(env_name)
    algorithm = flat.get("algorithm", TOP.algorithm)
    if algorithm not in agents.ALGORITHMS:
        known = ", ".join((*agents.ALGORITHMS, *BASELINES))
        raise ConfigError(f"algorithm: {algorithm!r} is not one of {known}")
    sch = schema(env_name, algorithm)
    for key in flat:
        if key not in sch:
            if any(key in schema(env_name, other) for other in agents.ALGORITHMS):
                raise ConfigError(f"{key}: not a setting of algorithm {algorithm}")
            raise unknown_key(key, sch)
    cfg = filled(flat, sch)
    _check_consistency(cfg)
    return cfg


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
    env_name = flat.get("env.name", TOP.env_name)
    if env_name not in deeprl.ENV_NAMES:
        raise ConfigError(f"env.name: {env_name!r} is not one of {', '.join(deeprl.ENV_NAMES)}")
    sch = deeprl.schema(flat["algorithm"], env_name)
    for key in flat:
        if key not in sch:
            raise unknown_key(key, sch, f" for {flat['algorithm']}")
    cfg = filled(flat, sch)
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
        if cfg.get(f"{prefix}.robust_nearest") and cfg[f"{prefix}.extrapolate"]:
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
    """``static_part`` as the dict ``runner.build`` takes (lists, not tuples)."""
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


# --- the reference tables of docs/configuration.md -------------------------------------------


def settings_tables() -> str:
    """Markdown tables of every key, one per component (with the algorithms that have it) and
    per environment: default (TOML syntax, as ``--set`` takes it), allowed values, static or
    traced, meaning. docs/configuration.md holds this text (a test compares)."""
    users: dict[type, list[str]] = {}
    for name, algorithm in agents.ALGORITHMS.items():
        for component in algorithm.components:
            users.setdefault(component, []).append(name)
    top = {key: s for key, s in schema().items() if key in settings_of(Experiment)}
    parts = [_table(f"`Experiment`: {_summary(Experiment)} Every algorithm.", top)]
    for component, names in users.items():
        title = f"`{component.__name__}`: {_summary(component)} {', '.join(names)}."
        parts.append(_table(title, settings_of(component)))
    for name, env in ENVS.items():
        title = f"`env.*` of {name}: the fields of `{env.params_type.__name__}`."
        parts.append(_table(title, env_settings(name)))
    return "\n\n".join(parts) + "\n"


def _summary(component: type) -> str:
    """The first paragraph of a component's docstring, on one line."""
    return " ".join(inspect.cleandoc(component.__doc__).split("\n\n")[0].split())


def _table(title: str, sch: dict[str, Setting]) -> str:
    rows = [title, "", "| key | default | values | static | meaning |", "|---|---|---|---|---|"]
    for key, s in sch.items():
        if s.choices is not None:
            values = ", ".join(map(str, s.choices))
        elif s.kind.rstrip("[]") in ("float", "int") and (s.lo, s.hi) != (None, None):
            values = s.interval()
        else:
            values = ""
        static = "static" if s.static else ""
        rows.append(f"| `{key}` | `{_toml(s.default)}` | {values} | {static} | {s.doc} |")
    return "\n".join(rows)


def _toml(value: Any) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(map(_toml, value)) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    return f'"{value}"' if isinstance(value, str) else repr(value)
