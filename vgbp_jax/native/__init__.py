"""A compiled k-NN selection for the LLR memories, with ``lax.top_k`` as its exact fallback.

``smallest_k(x, k)`` returns the indices of the k smallest entries of each row of ``x`` in the
order of ``lax.top_k(-x, k)`` (ties by the lower index), so the two give bit for bit the same
runs (tested). The compiled version is an XLA FFI kernel (``smallest_k.cc``): 2.0 us for a row
of 2,500 distances of a real model memory against 3.3 us for XLA:CPU's ``top_k`` (10 rows a
step inside a ``lax.scan``, measured); in the profile of a VGBP-LSTD run the k-NN selection fell
from 23% of the time to 9%, and the whole warm command took a quarter less (README,
Performance).

The kernel is compiled on first use with the system's C++ compiler (``$CXX``, else ``c++``)
against the FFI headers that jaxlib ships, and kept in the user cache (``$VGBP_NATIVE_DIR``, else
``~/.cache/vgbp-jax/native``) under a name that hashes the source, the jaxlib version, the
compiler and the processor, so a later start only loads it (a few milliseconds). Without a
compiler, if compiling fails, or with ``VGBP_NATIVE=0`` the selection is ``lax.top_k``: the same
numbers, only slower.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vgbp_jax import files

SOURCE = Path(__file__).with_name("smallest_k.cc")
_TARGETS = {
    np.dtype(np.float32): "vgbp_smallest_k_f32",
    np.dtype(np.float64): "vgbp_smallest_k_f64",
}
_FLAGS = ["-O3", "-std=c++17", "-shared", "-fPIC", "-w"]


def _compiler() -> list[str] | None:
    """The compiler command: ``$CXX`` (it may carry arguments, ``ccache g++``), else ``c++``."""
    words = shlex.split(os.environ.get("CXX") or "c++")
    found = shutil.which(words[0]) if words else None
    return [found, *words[1:]] if found else None


def build_dir() -> Path:
    """Where the compiled kernel is kept: $VGBP_NATIVE_DIR, else the user cache. Not under the
    store of compiled programs ($VGBP_CACHE_DIR, which ``--no-cache`` leaves alone): the kernel
    is part of the installation, built once, like a compiled extension."""
    if os.environ.get("VGBP_NATIVE_DIR"):
        return Path(os.environ["VGBP_NATIVE_DIR"])
    return files.user_cache() / "native"


def _library_name(compiler: list[str]) -> str:
    """A file name that changes with anything the library depends on: the source, jaxlib (its
    FFI headers), the compiler (its command, and the binary it resolves to with its size and
    time: an upgrade changes them, and asking its version would cost every start a process),
    the flags and the processor."""
    import jaxlib

    from vgbp_jax.executables import machine

    binary = Path(compiler[0]).resolve()
    stat = binary.stat()
    parts = [jaxlib.__version__, *compiler, binary, stat.st_size, stat.st_mtime_ns, *_FLAGS]
    h = hashlib.sha256(SOURCE.read_bytes())
    for part in [*parts, *machine()]:
        h.update(str(part).encode())
    return f"libvgbp_smallest_k-{h.hexdigest()[:16]}.so"


def _compile(compiler: list[str], target: Path) -> None:
    """Compile the kernel to ``target``, through a temporary file beside it: processes that
    compile at once (test workers) each replace it with a complete library."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=".build-", suffix=".so")
    os.close(fd)
    try:
        command = [*compiler, *_FLAGS, f"-I{jax.ffi.include_dir()}", str(SOURCE), "-o", tmp]
        subprocess.run(command, check=True, capture_output=True, timeout=300)
        os.replace(tmp, target)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
    _remove_stale(target)


STALE_DAYS = 30


def _remove_stale(current: Path) -> None:
    """Libraries of other versions (source, jaxlib, compiler) that were built more than
    STALE_DAYS ago: an installation that still uses one builds it again (seconds)."""
    cutoff = time.time() - STALE_DAYS * 86400
    for old in current.parent.glob("libvgbp_smallest_k-*.so"):
        with contextlib.suppress(OSError):
            if old != current and old.stat().st_mtime < cutoff:
                old.unlink()


@functools.cache
def library() -> Path | None:
    """The compiled kernel, built if needed and registered with XLA; None where it cannot be
    (``VGBP_NATIVE=0``, Windows, no compiler, a failed build, no cache folder): then
    ``smallest_k`` is ``lax.top_k``. Never raises: the kernel only makes runs faster."""
    if os.environ.get("VGBP_NATIVE", "1") == "0" or platform.system() == "Windows":
        return None
    try:
        compiler = _compiler()
        if compiler is None:
            return None
        path = build_dir() / _library_name(compiler)
        if not path.exists():
            _compile(compiler, path)
        lib = ctypes.cdll.LoadLibrary(str(path))
        for name in _TARGETS.values():
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, name)), platform="cpu")
    except Exception:  # any failure (no home folder, a broken compiler): fall back
        return None
    return path


def available() -> bool:
    """Whether ``smallest_k`` runs the compiled kernel (compiling it on the first call)."""
    return library() is not None


def smallest_k(x: jax.Array, k: int) -> jax.Array:
    """Indices (int32) of the ``k`` smallest entries along the last axis of ``x``, smallest
    first, ties by the lower index: ``lax.top_k(-x, k)[1]``, computed by the compiled kernel
    where it is available, ``x`` is float32 or float64 and the program runs on the CPU."""
    x = jnp.asarray(x)
    if not (1 <= k <= x.shape[-1]):
        raise ValueError(f"k = {k} must be in 1 .. {x.shape[-1]}")
    target = _TARGETS.get(np.dtype(x.dtype))

    def top_k(x):
        return jax.lax.top_k(-x, k)[1]

    if target is None or not available():
        return top_k(x)
    call = jax.ffi.ffi_call(
        target,
        jax.ShapeDtypeStruct((*x.shape[:-1], k), jnp.int32),
        vmap_method="broadcast_all",  # the kernel takes any leading dimensions as rows
    )
    # Indices have no derivative; without a tangent the call needs no differentiation rule. The
    # kernel is registered for the CPU only: on whichever platform the program is lowered for
    # (not the default one), another gets top_k; XLA folds the unused branch away.
    return jax.lax.platform_dependent(jax.lax.stop_gradient(x), cpu=call, default=top_k)
