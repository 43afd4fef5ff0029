"""A store of compiled programs on disk, so a repeated run skips tracing and lowering as well.

JAX's persistent compilation cache skips XLA's compilation, but it finds a program by the hash of
its lowered module, so every run still traces and lowers the program first: 0.7 s of a warm
``vgbp run pendulum-vgbp-lstd``, and 0.3 s more for its evaluation program (measured). This store
finds a program by what built it instead: a description of the program from the caller (its
static settings), the shapes and dtypes of one device's share of its inputs (not the devices,
nor how many share the runs), the JAX version and flags, and a hash of this package's source,
and keeps the serialised executable
(``jax.experimental.serialize_executable``) with the pytree structures of its inputs and outputs.

Only programs without host callbacks can be kept (a callback is a Python object inside the
executable); the project builds none (a run's progress is reported between chunks of trials,
see ``experiment.run_batch``). An executable that XLA:CPU loaded
from JAX's cache cannot be serialised again (its kernels are missing when the copy runs: measured,
"Function ... not found"), so a program that is not in the store yet is compiled with JAX's cache
switched off. A store entry that cannot be read or loaded is compiled again and replaced; a
program that cannot be stored (a debug callback inside, a full disk) just runs. Folders of other
versions of the package's source that nothing wrote for a week are removed when a new entry is
written.

The entries are pickles: load only a store you wrote yourself (the default is under the user's
cache directory, like JAX's cache).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import hashlib
import io
import json
import os
import pickle
import platform
import re
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np
from jax._src.lib import xla_client
from jax.experimental import serialize_executable
from jax.experimental.compilation_cache import compilation_cache

from vgbp_jax import native

HIT_EVENT = "/vgbp/executable_store/hits"  # a jax.monitoring event per executable loaded

_root: Path | None = None


def enable(path: str | os.PathLike) -> None:
    """Keep compiled programs under ``path`` (off until called; the command line turns it on)."""
    global _root
    source_hash()  # now: code changed after this point must not be stored as this version's
    _root = Path(path)


def disable() -> None:
    global _root
    _root = None


def enabled() -> Path | None:
    return _root


@functools.cache
def source_hash() -> str:
    """A hash of every Python and C++ file of the package: any change of the code makes a new
    store."""
    h = hashlib.sha256()
    package = Path(__file__).parent
    for path in sorted([*package.rglob("*.py"), *package.rglob("*.cc")]):
        h.update(str(path.relative_to(package)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _signature(args: Any) -> list:
    """The inputs as the executable sees them: tree structure, shapes and dtypes. Not their
    device: an entry is loaded onto whichever device each share is on."""
    leaves, tree = jax.tree.flatten(args)
    dtypes = [x.dtype if hasattr(x, "dtype") else np.result_type(x) for x in leaves]
    avals = [(list(np.shape(x)), str(t)) for x, t in zip(leaves, dtypes, strict=True)]
    return [str(tree), avals]


# JAX settings that cannot change what a program computes: the caches' own, logging, timeouts.
# Every other one (x64, PRNG, precision, optimisation effort, ...) is part of the key.
_HOUSEKEEPING = re.compile(r"cache|log|explain|timeout|profil")


def _jax_settings() -> list:
    values = jax.config.values
    return [(k, str(values[k])) for k in sorted(values) if not _HOUSEKEEPING.search(k)]


@functools.cache
def machine() -> list:
    """The processor the code is compiled for: a store shared between machines (a network home
    folder) must not hand one machine's vector instructions to another."""
    flags = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags = hashlib.sha256(line.encode()).hexdigest()[:16]
                break
    return [platform.machine(), platform.processor(), flags]


def _key(recipe: str, parts: Sequence[Any]) -> str:
    backend = jax.devices()[0]
    described = {
        "recipe": recipe,
        # The distinct share signatures (one: the shares are equal), not one per share: the
        # program of a share does not depend on how many there are, so 10 seeds on one device
        # load the entry of 20 seeds on two.
        "inputs": sorted({json.dumps(_signature(p)) for p in parts}),
        "jax": [jax.__version__, jaxlib.__version__],
        "settings": _jax_settings(),
        "platform": [
            backend.platform,
            backend.device_kind,
            backend.client.platform_version,
            len(jax.devices()),
        ],
        "machine": machine(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        # Which k-NN selection the program calls; computing it registers the compiled one, which
        # a loaded executable needs before it runs.
        "native": native.available(),
    }
    return hashlib.sha256(json.dumps(described, sort_keys=True).encode()).hexdigest()[:32]


@contextlib.contextmanager
def _without_jax_cache():
    """JAX's persistent cache off for the compiles inside (see the module docstring)."""
    was = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    compilation_cache.reset_cache()  # JAX decides once whether to use its cache: ask again
    try:
        yield
    finally:
        jax.config.update("jax_enable_compilation_cache", was)
        compilation_cache.reset_cache()


@functools.cache
def _prepare_kernels() -> None:
    """XLA:CPU's LAPACK kernels are set up when a program with a LAPACK call is first lowered; a
    program loaded without lowering would call them unset (a segmentation fault: measured). Lower
    (not compile) one small solve so that they are (the one set of lazily prepared CPU kernels in
    jaxlib 0.10; one lowering sets up every routine and dtype)."""
    one = np.ones((1, 1), np.float32)
    jax.jit(jnp.linalg.solve).lower(one, one)


class _OntoDevice(serialize_executable._JaxPjrtUnpickler):
    """Unpickles a serialised single-device executable onto ``device``, whichever device it was
    compiled for: its shardings name ``device``, and XLA's device assignment is replaced too (a
    copy with the compiled one was refused at launch: "replica is assigned to device cpu:0")."""

    def __init__(self, file, device):
        super().__init__(file, device.client, [device])
        self.device = device

    def persistent_load(self, pid):
        if pid[0] == "device":
            return self.device
        if pid[0] == "exec":
            options = xla_client.CompileOptions()
            options.device_assignment = xla_client.DeviceAssignment.create(
                np.array([[self.device.id]])
            )
            return self.backend.deserialize_executable(
                pid[1], executable_devices=self.execution_devices, compile_options=options
            )
        return super().persistent_load(pid)


def _onto(serialised: tuple, device) -> jax.stages.Compiled:
    """A serialised executable (the triple ``serialize_executable.serialize`` gives), loaded on
    ``device``."""
    _prepare_kernels()
    blob, in_tree, out_tree = serialised
    unloaded, args_info, no_kwargs = _OntoDevice(io.BytesIO(blob), device).load()
    return jax.stages.Compiled(
        unloaded.load(), [], in_tree.unflatten(args_info), out_tree, no_kwargs=no_kwargs
    )


@functools.cache
def _copies_run(source, target) -> bool:
    """Whether this JAX moves a copy of an executable from device ``source`` onto device
    ``target``: a tiny program's copy is launched there once per process. A JAX that ignored the
    new device assignment would load the copy without complaint and refuse it only at its
    launch ("replica is assigned to device cpu:0": measured), too late to compile instead; its
    ``local_devices()`` names the new device either way."""
    try:
        probe = jax.jit(lambda x: x + 1.0).lower(jax.device_put(np.zeros(2, np.float32), source))
        copy = _onto(serialize_executable.serialize(probe.compile()), target)
        out = copy(jax.device_put(np.zeros(2, np.float32), target))
        return out.devices() == {target} and np.array_equal(np.asarray(out), [1.0, 1.0])
    except Exception:
        return False


def replicate(compiled: jax.stages.Compiled, devices: Sequence[Any]) -> list[jax.stages.Compiled]:
    """Copies of a freshly compiled single-device executable for other ``devices``, without
    compiling again: the machine code is the same for every host device, so a copy computes
    bitwise what a compilation for its device does (tested), and a two-device run compiles
    once instead of twice. Not for an executable loaded from JAX's persistent cache (see the
    module docstring: its copies lack their kernels). Raises where this JAX cannot move a copy
    (``_copies_run``), so that the caller compiles instead."""
    (source,) = compiled._executable.xla_executable.local_devices()
    devices = list(devices)
    if not all(_copies_run(source, d) for d in devices):
        raise RuntimeError("this JAX does not move a copied executable to another device")
    serialised = serialize_executable.serialize(compiled)
    return _onto_each(serialised, devices)


def _onto_each(serialised: tuple, devices: Sequence[Any]) -> list[jax.stages.Compiled]:
    """``_onto`` for each of ``devices``, concurrently: XLA deserialises outside the GIL (two
    devices: 0.20-0.29 s against 0.29-0.45 s one after the other, measured for VGBP-LSTD)."""
    _prepare_kernels()  # here, not in two threads at once
    if len(devices) == 1:
        return [_onto(serialised, devices[0])]
    with concurrent.futures.ThreadPoolExecutor(len(devices)) as pool:
        return list(pool.map(functools.partial(_onto, serialised), devices))


def jax_cache_in_use() -> bool:
    """Whether JAX's persistent cache may have supplied a compilation."""
    cfg = jax.config
    return bool(cfg.jax_enable_compilation_cache and cfg.jax_compilation_cache_dir)


def _load(path: Path, devices: Sequence[Any]) -> list[jax.stages.Compiled]:
    with path.open("rb") as f:
        return _onto_each(pickle.load(f), devices)


STALE_DAYS = 7  # a folder of another source version unused this long is removed


def _remove_stale(root: Path, current: Path) -> None:
    """Remove the folders of other versions of the source that nothing wrote for a week: only
    folders named like a source hash holding only entries (another checkout of the package may
    share the store and still use its own)."""
    cutoff = time.time() - STALE_DAYS * 86400
    for old in root.iterdir():
        if old == current or not old.is_dir() or not _SOURCE_NAME.fullmatch(old.name):
            continue
        files = list(old.iterdir())
        ours = all(f.suffix == ".pkl" or f.name.startswith(".tmp-") for f in files)
        if ours and all(f.stat().st_mtime < cutoff for f in [old, *files]):
            shutil.rmtree(old, ignore_errors=True)


_SOURCE_NAME = re.compile(r"[0-9a-f]{16}")


def _save(path: Path, compiled: jax.stages.Compiled) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale(path.parent.parent, path.parent)
    data = pickle.dumps(serialize_executable.serialize(compiled))
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)  # whole or not at all: a concurrent reader never sees half an entry
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def device_of(part: Any):
    """The device of a share: where its arrays are (host arrays go to the default device)."""
    placed = [x for x in jax.tree.leaves(part) if isinstance(x, jax.Array)]
    if not placed:
        return jax.devices()[0]
    (device,) = placed[0].devices()
    return device


def compile_all(
    compile_fresh: Callable[[], list[jax.stages.Compiled]],
    parts: Sequence[Any],
    recipe: str | None,
) -> list[jax.stages.Compiled]:
    """One executable per device share ``parts`` (each on one device): from the store if it has
    it, else ``compile_fresh()``, kept in the store. ``recipe`` describes the program to the
    store (``None``: it cannot be kept, compile as usual). One entry serves every device: it is
    loaded onto each share's device."""
    if _root is None or recipe is None:
        return compile_fresh()
    path = None
    try:
        path = _root / source_hash() / f"{_key(recipe, parts)}.pkl"
        if path.is_file():
            loaded = _load(path, [device_of(part) for part in parts])
            for _ in loaded:
                jax.monitoring.record_event(HIT_EVENT)
            return loaded
    except Exception:  # unreadable, from an incompatible build, no access: compile it again
        pass
    with _without_jax_cache():
        compiled = compile_fresh()
    try:
        if path is not None:
            _save(path, compiled[0])
    except Exception:  # not serialisable (a debug callback), disk full, no access: not kept
        pass
    return compiled
