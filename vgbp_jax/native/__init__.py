"""A compiled k-NN selection and search for the LLR memories, with the JAX path as their exact
fallback.

``smallest_k(x, k)`` returns the indices of the k smallest entries of each row of ``x`` in the
order of ``lax.top_k(-x, k)`` (ties by the lower index), so the two give bit for bit the same
runs (tested). The compiled version is an XLA FFI kernel (``smallest_k.cc``): 2.0 us for a row
of 2,500 distances of a real model memory against 3.3 us for XLA:CPU's ``top_k`` (10 rows a
step inside a ``lax.scan``, measured); in the profile of a VGBP-LSTD run the k-NN selection fell
from 23% of the time to 9%, and the whole warm command took a quarter less (README,
Performance).

``nearest(x, valid, q, w, ...)`` is the whole k-NN search of a memory in one call (llr.nearest's
indices, bit for bit), for the planner (agents/plan.py), whose (C + 1) H model queries a step
were four fifths of its time (measured): the library keeps a k-d tree of each memory it is asked
about, patched for the few samples inserted since it was built, so a query reads a few hundred
of the 2,500 samples (``smallest_k.cc``; float32, K <= 64, at most 8 inputs; elsewhere the JAX
path). ``prepare`` checks a memory against its tree once for the many searches that follow (a
token they carry; a stale one is never trusted). Exactness rests on computing each key as
XLA:CPU does (the same operations, fused multiply-adds where XLA fuses them); the library's
self-test, tests/native/test_search.py and a planner run compared bitwise with the JAX path
check it.

The kernels are compiled on first use with the system's C++ compiler (``$CXX``, else ``c++``)
against the FFI headers that jaxlib ships, and kept in the user cache (``$VGBP_NATIVE_DIR``, else
``~/.cache/vgbp-jax/native``) under a name that hashes the source, the jaxlib version, the
compiler and the processor, so a later start only loads it (a few milliseconds). Without a
compiler, if compiling fails, or with ``VGBP_NATIVE=0`` the selection is ``lax.top_k``: the same
numbers, only slower.

A library is trusted only as built here: a fresh build is first tested against ``lax.top_k`` in
a process of its own (``check``: a kernel that crashes kills only that process; a build that
fails is not installed), then installed with its sha256 beside it (``<library>.sha256``), and
every start checks that sha256 before it loads the library (loading a damaged one can kill the
process by a signal, which no exception handler sees). A damaged, truncated or foreign library,
or a lost checksum, is rebuilt with one warning line on stderr. Builds take a lock in the folder,
so concurrent processes (test workers) build once.

Why at first use and not at installation: the package is a pure-Python wheel, installable
without a compiler and without jaxlib's headers at build time (a build backend with a compiled
extension would need both, and jaxlib in its isolated build environment), and the library must
match the jaxlib it is loaded into, which an upgrade of jaxlib after installation would break;
the one-off cost is a few seconds (compile and self-test, docs/caches.md), and the kernel is
optional (``lax.top_k`` gives the same numbers).
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import functools
import hashlib
import itertools
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vgbp_jax import files, provenance

SOURCE = Path(__file__).with_name("smallest_k.cc")
_TARGETS = {
    np.dtype(np.float32): "vgbp_smallest_k_f32",
    np.dtype(np.float64): "vgbp_smallest_k_f64",
}
_SEARCH_TARGET, _PREPARE_TARGET = "vgbp_nearest_f32", "vgbp_prepare_f32"
# -march=native: the processor's vector units and fused multiply-add, as XLA:CPU uses them in the
# distance keys (``nearest`` computes them the same way); -ffp-contract=off: no fused operation
# where the source has none.
_FLAGS = ["-O3", "-march=native", "-ffp-contract=off", "-std=c++17", "-shared", "-fPIC", "-w"]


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

    binary = Path(compiler[0]).resolve()
    stat = binary.stat()
    parts = [jaxlib.__version__, *compiler, binary, stat.st_size, stat.st_mtime_ns, *_FLAGS]
    h = hashlib.sha256(SOURCE.read_bytes())
    for part in [*parts, *provenance.machine()]:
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
    STALE_DAYS ago, with their checksums: an installation that still uses one builds it again
    (seconds)."""
    cutoff = time.time() - STALE_DAYS * 86400
    for old in current.parent.glob("libvgbp_smallest_k-*.so"):
        with contextlib.suppress(OSError):
            if old != current and old.stat().st_mtime < cutoff:
                old.unlink()
                _checksum_file(old).unlink(missing_ok=True)


def _checksum_file(library: Path) -> Path:
    return library.with_name(library.name + ".sha256")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _verified(path: Path, quiet: bool = False) -> bool:
    """Whether ``path`` is the library that was built and tested there: its sha256 is the one
    recorded at the build. Checked before the library is loaded, since loading a damaged one
    can kill the process (a signal, no exception). A mismatch (a flipped bit, a truncated or
    foreign file, a lost checksum) is said in one line, unless ``quiet``."""
    checksum = _checksum_file(path)
    if not (path.exists() or checksum.exists()):
        return False  # never built here
    with contextlib.suppress(OSError):
        if checksum.read_text().strip() == _sha256(path):
            return True
    if not quiet:
        print(
            f"vgbp: warning: the k-NN kernel {path} does not match its checksum; building it again",
            file=sys.stderr,
            flush=True,
        )
    return False


def _build(compiler: list[str], path: Path) -> None:
    """Compile, test and install the library at ``path`` with its checksum, one process at a
    time (the others wait, then find it built). Raises if it cannot be built or fails its
    test."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.parent / ".lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if _verified(path, quiet=True):
            return  # built by another process meanwhile
        staging = path.with_name(f".staging-{os.getpid()}-{path.name}")
        try:
            _compile(compiler, staging)
            _self_test(staging)
            digest = _sha256(staging)
            os.replace(staging, path)
        finally:
            staging.unlink(missing_ok=True)
        files.atomic_write(_checksum_file(path), lambda p: Path(p).write_text(digest + "\n"))


def _self_test(path: Path) -> None:
    """Run ``check`` on a freshly built library in a process of its own, where a crash of the
    kernel (a miscompiling compiler, an incompatible jaxlib) kills only the test. Raises unless
    it gives ``lax.top_k``'s indices."""
    env = {**os.environ, "VGBP_NATIVE": "0", "JAX_PLATFORMS": "cpu"}
    package_parent = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join([package_parent, *filter(None, [env.get("PYTHONPATH")])])
    code = "import sys; from vgbp_jax import native; native.check(sys.argv[1])"
    subprocess.run(
        [sys.executable, "-c", code, str(path)],
        check=True,
        capture_output=True,
        env=env,
        timeout=300,
    )


def _register(path: Path) -> None:
    """Load the library and register its kernels with XLA."""
    lib = ctypes.cdll.LoadLibrary(str(path))
    for name in [*_TARGETS.values(), _SEARCH_TARGET, _PREPARE_TARGET]:
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, name)), platform="cpu")


def check(path: str | os.PathLike) -> None:
    """Load the library ``path`` and compare its selection with ``lax.top_k`` on rows with ties,
    infinities, NaNs and signed zeros, in float32 and float64; exits with status 1 on any
    difference (run by ``_self_test`` in a process of its own)."""
    _register(Path(path))
    jax.config.update("jax_enable_x64", True)
    rng = np.random.default_rng(0)
    specials = [0.0, -0.0, np.inf, -np.inf, np.nan, 1.0, 1.0, -2.0]
    for dtype, (n, k) in itertools.product(_TARGETS, [(2500, 30), (300, 40), (64, 64), (9, 1)]):
        rows = [rng.standard_normal(n), rng.integers(0, 4, n), rng.choice(specials, n)]
        x = jnp.asarray(np.stack(rows).astype(dtype))
        got = jax.jit(functools.partial(_kernel, k=k, target=_TARGETS[dtype]))(x)
        if not np.array_equal(np.asarray(got), np.asarray(jax.lax.top_k(-x, k)[1])):
            sys.exit(f"the k-NN kernel differs from lax.top_k (n = {n}, k = {k}, {dtype})")
    check_search()


def check_search() -> None:
    """``nearest``'s kernel against the JAX path (llr.distance_key, then lax.top_k) on memories
    with repeated inputs, angles, empty slots, near and far queries and a non-finite one; exits
    with status 1 on any difference."""
    from vgbp_jax.approx import llr

    rng = np.random.default_rng(1)
    periodic = (True, False, False, False)
    for size, valid, k in [(300, 300, 20), (300, 120, 30), (2500, 2000, 30), (64, 10, 20)]:
        x = np.stack(
            [
                rng.uniform(-np.pi, np.pi, size),
                rng.integers(-3, 3, size),
                *rng.normal(size=(2, size)),
            ]
        )
        x[:, 1 : valid // 4] = x[:, :1]  # ties: repeated samples
        mem = [jnp.asarray(x.astype(np.float32)), jnp.asarray(np.arange(size) < valid)]
        w = jnp.asarray(np.array([1.0, 0.3, 1.0, 0.5], np.float32))
        for q in [
            x[:, 0],
            x[:, 3] + 0.01,
            np.array([3.1, 0.0, 0.5, 9.0]),
            np.array([np.nan, 0, 0, 0]),
        ]:
            q = jnp.asarray(q.astype(np.float32))
            d = llr.distance_key(mem[0], q, w, periodic, "euclidean")
            want = jax.lax.top_k(-jnp.where(mem[1], d, jnp.inf), k)[1]
            got = _search_kernel(*mem, q, w, k=k, periodic=periodic)
            if not np.array_equal(np.asarray(got), np.asarray(want)):
                sys.exit(f"the k-NN search kernel differs from the JAX path (N = {size}, k = {k})")


@functools.cache
def library() -> Path | None:
    """The compiled kernel, built (or rebuilt, where it fails its checksum) if needed and
    registered with XLA; None where it cannot be (``VGBP_NATIVE=0``, Windows, no compiler, a
    failed build or self-test, no cache folder): then ``smallest_k`` is ``lax.top_k``. Never
    raises: the kernel only makes runs faster."""
    if os.environ.get("VGBP_NATIVE", "1") == "0" or platform.system() == "Windows":
        return None
    try:
        compiler = _compiler()
        if compiler is None:
            return None
        path = build_dir() / _library_name(compiler)
        if not _verified(path):
            _build(compiler, path)
        _register(path)
    except Exception:  # any failure (no home folder, a broken compiler): fall back
        return None
    return path


def available() -> bool:
    """Whether ``smallest_k`` runs the compiled kernel (compiling it on the first call)."""
    return library() is not None


def _kernel(x: jax.Array, k: int, target: str) -> jax.Array:
    """The kernel's selection (registered for the CPU only)."""
    call = jax.ffi.ffi_call(
        target,
        jax.ShapeDtypeStruct((*x.shape[:-1], k), jnp.int32),
        vmap_method="broadcast_all",  # the kernel takes any leading dimensions as rows
    )
    return call(x)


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
    # Indices have no derivative; without a tangent the call needs no differentiation rule. The
    # kernel is registered for the CPU only: on whichever platform the program is lowered for
    # (not the default one), another gets top_k; XLA folds the unused branch away.
    kernel = functools.partial(_kernel, k=k, target=target)
    return jax.lax.platform_dependent(jax.lax.stop_gradient(x), cpu=kernel, default=top_k)


def _search_kernel(x, valid, q, w, token=None, *, k: int, periodic):
    """The kernel's search (registered for the CPU only); ``token``: ``prepare``'s for this
    memory, else none (the kernel then checks the memory against its tree)."""
    call = jax.ffi.ffi_call(
        _SEARCH_TARGET,
        jax.ShapeDtypeStruct((k,), jnp.int32),
        vmap_method="expand_dims",  # the kernel broadcasts a memory over the queries it serves
    )
    mask = np.int64(sum(1 << j for j, angle in enumerate(periodic) if angle))
    token = jnp.zeros(2, jnp.int32) if token is None else token  # 0: never issued
    return call(x, valid, w, q, token, periodic=mask)


def _prepare_kernel(x, valid, w, *, k: int):
    """The kernel's preparation of a memory's tree (registered for the CPU only)."""
    call = jax.ffi.ffi_call(
        _PREPARE_TARGET, jax.ShapeDtypeStruct((2,), jnp.int32), vmap_method="expand_dims"
    )
    return call(x, valid, w, k=np.int64(k))


# What the kernel's search serves (its fixed-size buffers and unrolled loops); other memories get
# ``default``: the manipulator's model (K = 80 of 5000) among them.
SEARCH_K, SEARCH_INPUTS, SEARCH_SLOTS = 64, 8, 128


def _serves(x, k: int, periodic, metric: str) -> bool:
    """Whether the kernel's search serves this memory (else the JAX path)."""
    usable = x.dtype == jnp.float32 and metric == "euclidean" and len(periodic) <= SEARCH_INPUTS
    return usable and k <= SEARCH_K and x.shape[-1] >= SEARCH_SLOTS and available()


def nearest(x, valid, q, w, *, k: int, periodic, metric: str, default, token=None):
    """The indices of the ``k`` nearest valid samples to ``q`` of an LLR memory (inputs ``x``,
    n x N, and ``valid``) under llr's ``metric`` with weights ``w`` (``periodic``: which inputs
    are angles): ``default(x, valid, q, w)``'s, llr.nearest's distances and selection, computed
    in one call by the kernel where it serves (float32, the Euclidean metric, K <= 64, at most
    8 inputs, 128 slots or more: the same indices bit for bit, measured on the pendulum planner),
    else by ``default``. ``token``: ``prepare``'s for this memory (x and valid as they are)."""
    if not _serves(x, k, periodic, metric):
        return default(x, valid, q, w)
    kernel = functools.partial(_search_kernel, k=k, periodic=tuple(periodic))
    args = [jax.lax.stop_gradient(a) for a in (x, valid, q, w)]
    if token is not None:
        args.append(token)

    def full(x, valid, q, w, *token):
        return default(x, valid, q, w)

    return jax.lax.platform_dependent(*args, cpu=kernel, default=full)


def prepare(x, valid, w, *, k: int, periodic, metric: str):
    """A token for ``nearest`` on this memory (x, valid as they are, weights ``w``), for many
    searches before it changes: the kernel checks the memory against its tree here once, and a
    search with the token does not again (the token names the tree's state, and any later change
    of the tree makes it stale: a search with a stale token checks, so the result never depends
    on it). None where the kernel does not serve."""
    if not _serves(x, k, periodic, metric):
        return None
    kernel = functools.partial(_prepare_kernel, k=k)
    args = [jax.lax.stop_gradient(a) for a in (x, valid, w)]
    return jax.lax.platform_dependent(*args, cpu=kernel, default=lambda *_: jnp.zeros(2, jnp.int32))
