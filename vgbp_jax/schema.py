"""The low-level pieces of the configuration schema, importing nothing of the package.

A setting is declared as a field of a frozen dataclass (``setting``): its default, and in the
field's metadata its range or choices, whether it is static and one line of documentation.
``settings_of`` derives from such a dataclass the flat schema of dotted keys that validation,
TOML files and ``--set KEY=VALUE`` use: ``{"critic.lambda": Setting(...), ...}``. The
dataclasses themselves are in ``vgbp_jax.settings`` (the engine's) and ``vgbp_jax.deeprl``
(rejax's); ``vgbp_jax.config`` validates with the schema.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from typing import Any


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
        value = coerce(key, self.kind, value)
        if self.choices is not None and value not in self.choices:
            raise ConfigError(f"{key}: {value!r} is not one of {', '.join(map(str, self.choices))}")
        if self.kind in ("float", "int"):
            if not math.isfinite(value):
                raise ConfigError(f"{key}: must be finite, got {value!r}")
            if self.lo is not None and (value < self.lo or (self.lo_open and value == self.lo)):
                raise ConfigError(f"{key}: {value!r} is out of range, {self.range()}")
            if self.hi is not None and (value > self.hi or (self.hi_open and value == self.hi)):
                raise ConfigError(f"{key}: {value!r} is out of range, {self.range()}")
        return value

    def range(self) -> str:
        return f"expected a value in {self.interval()}"

    def interval(self) -> str:
        """The allowed values of a number as an interval: ``(0, 2]``."""
        left = "(" if self.lo_open or self.lo is None else "["
        right = ")" if self.hi_open or self.hi is None else "]"
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        return f"{left}{lo}, {hi}{right}"


def coerce(key: str, kind: str, value: Any) -> Any:
    """``value`` as a scalar of ``kind`` (an int is a float too; a bool is neither)."""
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


# --- declaring settings as dataclass fields ---------------------------------------------------

# A field's annotation (a string: the dataclass modules use ``from __future__ import annotations``)
# names its kind; a list setting is a tuple in the dataclass (frozen) and a list in a configuration
KINDS = {
    "float": "float",
    "int": "int",
    "bool": "bool",
    "str": "str",
    "tuple[float, ...]": "float[]",
    "tuple[int, ...]": "int[]",
    "tuple[bool, ...]": "bool[]",
}


def setting(
    default: Any,
    *,
    static: bool = False,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    choices: tuple | None = None,
    doc: str = "",
    key: str | None = None,
) -> Any:
    """A dataclass field declaring one setting; ``key`` replaces the field's name in the dotted
    key where that is not a Python name (``lambda``, ``env.name``)."""
    declared = dict(static=static, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open)
    declared.update(choices=choices, doc=doc)
    return dataclasses.field(default=default, metadata={"setting": declared, "key": key})


def inline(default: Any) -> Any:
    """A field holding a component whose keys join its parent's (``critic.alpha``, not
    ``critic.rate.alpha``); ``default`` sets this use's defaults (``Rate(alpha=0.04)``)."""
    return dataclasses.field(default=default, metadata={"inline": True})


def group(default: Any) -> Any:
    """A field holding a component whose keys take the field's name as one more dotted level
    (``critic.rbf.counts``)."""
    return dataclasses.field(default=default)


def settings_of(component: Any, prefix: str | None = None) -> dict[str, Setting]:
    """The flat schema of a settings dataclass (or an instance, whose values are the defaults),
    in field order; ``prefix`` (default: the class's ``prefix``) starts every key."""
    if isinstance(component, type):
        component = component()
    prefix = component.prefix if prefix is None else prefix
    start = f"{prefix}." if prefix else ""
    out: dict[str, Setting] = {}
    for f in dataclasses.fields(component):
        value = getattr(component, f.name)
        if dataclasses.is_dataclass(value):
            out.update(settings_of(value, prefix if f.metadata.get("inline") else start + f.name))
            continue
        kind = KINDS[f.type]
        default = list(value) if kind.endswith("[]") else value
        out[start + (f.metadata["key"] or f.name)] = Setting(kind, default, **f.metadata["setting"])
    return out


# --- validating against a schema ----------------------------------------------------------------


def unknown_key(key: str, sch: dict[str, Setting], of: str = "") -> ConfigError:
    """The error for a key that ``sch`` lacks, with the nearest one it has."""
    hint = difflib.get_close_matches(key, list(sch), n=1)
    near = f"; did you mean {hint[0]!r}?" if hint else ""
    return ConfigError(f"unknown key {key!r}{of}{near}")


def filled(flat: dict[str, Any], sch: dict[str, Setting]) -> dict[str, Any]:
    """Every key of ``sch``: its value in ``flat`` checked, or its default."""
    return {k: s.check(k, flat[k]) if k in flat else s.default for k, s in sch.items()}
