"""What made a result: the versions of the software, a hash of the package's source and the
precision of the computation.

Every result file records this identity (``summary.json``, ``index.json``, the attributes of
``results.nc``, a sweep's chunk files; see docs/provenance.md), so a result can be told from one
made by other code or in another precision, and a resumed sweep reuses only chunks that match.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.metadata
import platform
from pathlib import Path
from typing import Any

PACKAGE = Path(__file__).resolve().parent
SOURCE_SUFFIXES = (".py", ".cc")  # the files whose change can change the numbers
# The distributions whose versions a result records (None: not installed).
DISTRIBUTIONS = ("jax", "jaxlib", "numpy", "optax", "xarray", "scipy")


@functools.cache
def source_hash() -> str:
    """SHA-256 of the package's Python and C++ sources, each file's path and contents, in the
    order of their paths: any edit of the code changes it."""
    digest = hashlib.sha256()
    for path in sorted(p for p in PACKAGE.rglob("*") if p.suffix in SOURCE_SUFFIXES):
        if "__pycache__" in path.parts or not path.is_file():
            continue
        digest.update(path.relative_to(PACKAGE).as_posix().encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


@functools.cache
def machine() -> list:
    """The processor code is compiled for: a store of compiled programs or kernels shared between
    machines (a network home folder) must not hand one machine's vector instructions to another."""
    flags = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags = hashlib.sha256(line.encode()).hexdigest()[:16]
                break
    return [platform.machine(), platform.processor(), flags]


def _version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


@functools.cache
def versions() -> dict[str, str | None]:
    """The versions of the package, Python and the libraries the numbers depend on."""
    from vgbp_jax import __version__

    found = {"vgbp_jax": __version__, "python": platform.python_version()}
    return {**found, **{name: _version(name) for name in DISTRIBUTIONS}}


def precision() -> str:
    """The floating-point precision JAX computes in now: float64 under ``--x64``, else float32."""
    import jax

    return "float64" if jax.config.jax_enable_x64 else "float32"


def identity(precision_: str | None = None) -> dict[str, Any]:
    """The identity of a computation made now (``precision_`` if given, else JAX's current one):
    precision, source hash and versions. Two results with equal identities and configurations
    hold the same numbers."""
    return {
        "precision": precision_ or precision(),
        "source_hash": source_hash(),
        "versions": versions(),
    }


def differences(recorded: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """What differs between two identities, in words: ``["precision float32, now float64"]``."""
    out = []
    for key in ("precision", "source_hash"):
        if recorded.get(key) != current.get(key):
            was, now = recorded.get(key), current.get(key)
            if key == "source_hash":
                was, now = (str(v)[:12] for v in (was, now))
                out.append(f"package source {was}, now {now}")
            else:
                out.append(f"{key} {was}, now {now}")
    old, new = recorded.get("versions") or {}, current.get("versions") or {}
    for name in sorted(set(old) | set(new)):
        if old.get(name) != new.get(name):
            out.append(f"{name} {old.get(name)}, now {new.get(name)}")
    return out
