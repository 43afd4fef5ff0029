"""A store of compiled programs on disk, so that a repeated run skips tracing, lowering and
compiling, and never serves a stale or damaged program.

Why a store of our own: a warm ``vgbp run pendulum-vgbp-lstd`` (20 seeds x 200 trials, two host
devices) spent 0.3-0.5 s getting its programs from this store, against 2.3-2.4 s from JAX's
persistent compilation cache alone, which traces and lowers every program before it can look
it up (measured; docs/caches.md). ``jax.export`` would skip the tracing but not the lowering
and loading of each device's program, and serialises only pytrees of registered types.

Each entry is one device's executable, serialised with the public
``jax.experimental.serialize_executable``, and found by everything that can change the program:

* the caller's description of it (``recipe``: its static settings) and the shapes and dtypes of
  its inputs;
* a hash of this package's source (``source_hash``), and of each traced dependency (jax, jaxlib,
  numpy, optax, ml_dtypes, opt_einsum): its version and a hash of the content hashes that its
  installation recorded, or of its sources' names, sizes and times where it is a development
  checkout (``dependencies``); the Python version;
* JAX's settings (x64, PRNG, precision, ...), ``XLA_FLAGS``, the backend, the device, the
  processor (``machine``), and which k-NN selection and search the programs call (``native``).

An entry is written whole (a temporary file renamed) with the sha256 of its content in its first
line; the sha256 is checked before anything of the entry is unpickled or loaded, so a damaged
entry (a flipped bit, a truncated file) is compiled again and replaced, with one warning line on
stderr, never loaded. JAX's own persistent cache is not used: it would only duplicate the store,
and its zstd-compressed entries (Python 3.14, or with ``zstandard`` installed) carry no checksum.

The entries are pickles: load only a store you wrote yourself (the default is under the user's
cache directory). Folders of other versions of the package's source that nothing wrote for a
week are removed when a new entry is written.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import hashlib
import importlib.metadata
import json
import os
import pickle
import re
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import serialize_executable

from vgbp_jax import files, native, provenance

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


def source_hash() -> str:
    """The package source's hash (``provenance.source_hash``, read once per process), shortened
    to name the store's folder of this version: any change of the code makes a new store."""
    return provenance.source_hash()[:16]


# The distributions whose code runs while a program is traced and lowered.
TRACED = ("jax", "jaxlib", "numpy", "optax", "ml_dtypes", "opt_einsum")


@functools.cache
def dependencies() -> list:
    """Python's version and a fingerprint of each of ``TRACED``: any reinstallation, upgrade or
    edit of a development checkout changes it."""
    return [sys.version, *(_fingerprint(name) for name in TRACED)]


def _fingerprint(name: str) -> list:
    """A distribution's version and the hash of its installation record (RECORD: a sha256 per
    installed file, so a content hash, read in a millisecond). A development (editable) install
    records no sources: there the names, sizes and modification times of its package's files
    are hashed instead."""
    try:
        dist = importlib.metadata.distribution(name)
    except importlib.metadata.PackageNotFoundError:
        return [name, None]
    record = dist.read_text("RECORD") or ""
    h = hashlib.sha256(record.encode())
    if f"{name}/__init__.py" not in record:
        with contextlib.suppress(Exception):
            module = __import__(name)
            root = Path(module.__file__).parent
            for path in sorted(root.rglob("*")):
                st = path.stat()
                h.update(f"{path.relative_to(root)} {st.st_size} {st.st_mtime_ns}\n".encode())
    return [name, dist.version, h.hexdigest()[:16]]


def _signature(args: Any) -> list:
    """The inputs as the executable sees them: tree structure, shapes and dtypes."""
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


def _key(recipe: str, part: Any, device) -> str:
    """The store's name for the program ``recipe`` of inputs like ``part`` on ``device``."""
    described = {
        "recipe": recipe,
        "inputs": _signature(part),
        "dependencies": dependencies(),
        "settings": _jax_settings(),
        "platform": [device.platform, device.device_kind, device.client.platform_version],
        "device": device.id,  # an executable runs on the device it was compiled for
        "devices": len(jax.devices()),
        "machine": provenance.machine(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        # Which k-NN selection the program calls; computing it registers the compiled one, which
        # a loaded executable needs before it runs.
        "native": native.available(),
    }
    return hashlib.sha256(json.dumps(described, sort_keys=True).encode()).hexdigest()[:32]


@functools.cache
def _prepare_kernels() -> None:
    """XLA:CPU's LAPACK kernels are set up when a program with a LAPACK call is first lowered; a
    program loaded without lowering would call them unset (a segmentation fault: measured). Lower
    (not compile) one small solve so that they are (the one set of lazily prepared CPU kernels in
    jaxlib 0.10; one lowering sets up every routine and dtype)."""
    one = np.ones((1, 1), np.float32)
    jax.jit(jnp.linalg.solve).lower(one, one)


class Damaged(Exception):
    """A store entry whose content does not match its checksum."""


def read_entry(path: Path) -> bytes | None:
    """The content of entry ``path``, its checksum verified; None if there is no entry. Raises
    ``Damaged`` if the content does not match."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    digest, _, payload = data.partition(b"\n")
    if hashlib.sha256(payload).hexdigest().encode() != digest:
        raise Damaged(f"{path}: its checksum does not match its content")
    return payload


def write_entry(path: Path, payload: bytes) -> None:
    """Write ``payload`` to ``path`` with its sha256, whole or not at all (a concurrent reader
    never sees half an entry)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha256(payload).hexdigest().encode()
    files.atomic_write(path, lambda tmp: tmp.write_bytes(digest + b"\n" + payload))


def warn(message: str) -> None:
    """One line on stderr: the caches repair themselves, the user should still hear of it."""
    print(f"vgbp: warning: {message}", file=sys.stderr, flush=True)


def _load(path: Path, device) -> jax.stages.Compiled | None:
    """The executable kept at ``path`` loaded onto ``device``; None if there is none or it is
    damaged (then said in one line, and compiled again by the caller)."""
    try:
        payload = read_entry(path)
        if payload is None:
            return None
        blob, in_tree, out_tree = pickle.loads(payload)
        return serialize_executable.deserialize_and_load(
            blob, in_tree, out_tree, backend=device.client, execution_devices=[device]
        )
    except Exception as exc:  # damaged, or written by an incompatible build: compile again
        reason = " ".join(str(exc).split())[:200]  # one line, whatever XLA said
        warn(f"compiled-program store entry unusable, compiling it again ({reason})")
        return None


STALE_DAYS = 7  # a folder of another source version unused this long is removed
_SOURCE_NAME = re.compile(r"[0-9a-f]{16}")
SUFFIX = ".xla"


def _remove_stale(root: Path, current: Path) -> None:
    """Remove the folders of other versions of the source that nothing wrote for a week: only
    folders named like a source hash holding only entries (another checkout of the package may
    share the store and still use its own)."""
    cutoff = time.time() - STALE_DAYS * 86400
    for old in root.iterdir():
        if old == current or not old.is_dir() or not _SOURCE_NAME.fullmatch(old.name):
            continue
        entries = list(old.iterdir())
        ours = all(f.suffix in (SUFFIX, ".pkl") or ".tmp-" in f.name for f in entries)
        if ours and all(f.stat().st_mtime < cutoff for f in [old, *entries]):
            shutil.rmtree(old, ignore_errors=True)


def _save(path: Path, compiled: jax.stages.Compiled) -> None:
    """Keep ``compiled`` at ``path``; a program that cannot be kept (a host callback inside, a
    full disk, no access) just runs."""
    with contextlib.suppress(Exception):
        payload = pickle.dumps(serialize_executable.serialize(compiled))
        path.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale(path.parent.parent, path.parent)
        write_entry(path, payload)


def device_of(part: Any):
    """The device of a share: where its arrays are (host arrays go to the default device)."""
    placed = [x for x in jax.tree.leaves(part) if isinstance(x, jax.Array)]
    if not placed:
        return jax.local_devices()[0]
    (device,) = placed[0].devices()
    return device


def _concurrently(function: Callable, items: Sequence) -> list:
    """``function`` of each item, in threads: XLA compiles and deserialises outside the GIL. The
    main thread polls, so that Ctrl-C or SIGTERM is heard at once, and leaves without waiting
    for a compilation still running (the command line then exits at once)."""
    if len(items) == 1:
        return [function(items[0])]
    pool = concurrent.futures.ThreadPoolExecutor(len(items))
    try:
        futures = [pool.submit(function, item) for item in items]
        while not all(f.done() for f in futures):
            time.sleep(0.01)
        return [f.result() for f in futures]
    finally:
        pool.shutdown(wait=False)


def compile_fresh(fn: Callable, parts: Sequence[Any]) -> list[jax.stages.Compiled]:
    """The jitted ``fn`` compiled for each device share: lowered one after another (the later
    ones reuse the first's trace), compiled concurrently."""
    lowered = [fn.lower(*part) for part in parts]
    return _concurrently(lambda low: low.compile(), lowered)


def compile_all(
    fn: Callable, parts: Sequence[Any], recipe: str | None
) -> list[jax.stages.Compiled]:
    """One executable of the jitted ``fn`` per device share ``parts`` (each on one device): from
    the store where it has it, else compiled and kept. ``recipe`` describes the program to the
    store (``None``: it cannot be kept, compile as usual)."""
    if _root is None or recipe is None:
        return compile_fresh(fn, parts)
    devices = [device_of(part) for part in parts]
    folder = _root / source_hash()
    paths = [folder / f"{_key(recipe, p, d)}{SUFFIX}" for p, d in zip(parts, devices, strict=True)]
    _prepare_kernels()  # here, not in two threads at once
    found = _concurrently(lambda i: _load(paths[i], devices[i]), range(len(parts)))
    missing = [i for i, c in enumerate(found) if c is None]
    if missing:
        fresh = compile_fresh(fn, [parts[i] for i in missing])
        for i, compiled in zip(missing, fresh, strict=True):
            found[i] = compiled
            _save(paths[i], compiled)
    for _ in range(len(parts) - len(missing)):
        jax.monitoring.record_event(HIT_EVENT)
    return found
