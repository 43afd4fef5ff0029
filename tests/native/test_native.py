"""The compiled k-NN selection (vgbp_jax.native) against lax.top_k, the order it must reproduce."""

from __future__ import annotations

import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from llrhelp import spec_of
from runhelp import assert_same_run

from vgbp_jax import config, executables, native, runner
from vgbp_jax.approx import llr

has_compiler = shutil.which(os.environ.get("CXX") or "c++") is not None
native_on = os.environ.get("VGBP_NATIVE", "1") != "0"
compiled = pytest.mark.skipif(not native.available(), reason="the kernel could not be compiled")

SPECIALS = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, -np.nan, 1.0, 1.0, -2.0, 3.5])


def top_k_indices(x, k):
    return np.asarray(jax.lax.top_k(-jnp.asarray(x), k)[1])


def reference_order(x, k):
    """The k smallest by IEEE total order, ties by index: NumPy on the float's bit pattern."""
    x = np.asarray(x)
    signed = np.int64 if x.dtype == np.float64 else np.int32
    bits = x.view(signed)
    key = np.where(bits < 0, bits ^ signed(np.iinfo(signed).max), bits)
    rows = key.reshape(-1, key.shape[-1])
    return np.stack([np.lexsort((np.arange(len(r)), r))[:k] for r in rows])


def few_finite(rng, n, k):
    """Rows of +inf (a memory's empty slots) with fewer finite entries than k, or a few more:
    one row of finite ones only, one with a NaN among them as well, one with -inf."""
    x = np.full((3, n), np.inf)
    for row, count in enumerate((k // 2, k - 1, k + 2)):
        at = rng.choice(n, min(count, n), replace=False)
        x[row, at] = rng.standard_normal(len(at))
    x[1, rng.integers(n)] = np.nan
    x[2, rng.integers(n)] = -np.inf
    return x


@pytest.mark.skipif(not (has_compiler and native_on), reason="no C++ compiler, or VGBP_NATIVE=0")
def test_kernel_compiles_where_a_compiler_is():
    assert native.available()
    assert native.library().exists()


@compiled
@pytest.mark.parametrize("kind", ["normal", "ties", "specials", "few"])
@pytest.mark.parametrize(
    ("n", "k"),
    # the paper's memories (the manipulator's: 5000, 80), each group count (64 to 512), rows too
    # short for a bound, k = n, k = 1, ragged tails
    [
        (2500, 30),
        (2000, 20),
        (2000, 9),
        (5000, 80),
        (300, 40),
        (700, 100),
        (3000, 200),
        (500, 100),
        (100, 30),
        (64, 64),
        (300, 1),
        (1000, 64),
        (1500, 300),
    ],
)
def test_smallest_k_is_top_k(rng, kind, n, k):
    x = {
        "normal": rng.standard_normal((3, n)),
        "ties": rng.integers(0, 4, (3, n)).astype(float),
        "specials": rng.choice(SPECIALS, (3, n)),
        "few": few_finite(rng, n, k),
    }[kind].astype(np.float32)
    got = np.asarray(native.smallest_k(jnp.asarray(x), k))
    np.testing.assert_array_equal(got, top_k_indices(x, k))
    assert got.dtype == np.int32


@compiled
def test_smallest_k_is_top_k_in_float64(rng, x64):
    x = np.concatenate([rng.standard_normal((2, 2500)), rng.choice(SPECIALS, (2, 2500))])
    for k in (1, 30, 100):
        np.testing.assert_array_equal(native.smallest_k(jnp.asarray(x), k), top_k_indices(x, k))


NAN_PAYLOADS = np.array([0x7FC00001, 0xFFC00000, 0x7F800001, 0xFFFFFFFF], np.uint32).view(
    np.float32
)


@compiled
@settings(max_examples=80, deadline=None)
@given(
    x=hnp.arrays(
        np.float32,
        st.tuples(st.integers(1, 3), st.integers(1, 1200)),  # from 128 on: a bound
        elements=st.sampled_from([*SPECIALS.astype(np.float32), *NAN_PAYLOADS])
        | st.floats(-5, 5, width=32),
    ),
    double=st.booleans(),
    data=st.data(),
)
def test_smallest_k_property(x, double, data):
    k = data.draw(st.integers(1, min(x.shape[-1], 160)))
    if double:  # float64 (the conversion quiets signalling NaNs: the reference sees its bits)
        with np.errstate(invalid="ignore"):
            x = x.astype(np.float64)
    want = reference_order(x, k)
    with jax.enable_x64(double):
        np.testing.assert_array_equal(top_k_indices(x, k), want)  # the order top_k defines
        np.testing.assert_array_equal(native.smallest_k(jnp.asarray(x), k), want)


@compiled
def test_smallest_k_under_jit_and_vmap(rng):
    x = jnp.asarray(rng.standard_normal((4, 5, 2500)).astype(np.float32))
    want = top_k_indices(x, 30)
    np.testing.assert_array_equal(jax.jit(native.smallest_k, static_argnums=1)(x, 30), want)
    batched = jax.vmap(jax.vmap(lambda r: native.smallest_k(r, 30)))(x)
    np.testing.assert_array_equal(batched, want)
    # batched along an inner axis: broadcast_all moves it to the front
    np.testing.assert_array_equal(
        jax.vmap(lambda r: native.smallest_k(r, 30), in_axes=1, out_axes=1)(x), want
    )


@compiled
@pytest.mark.slow
def test_derivatives_through_a_query_are_those_with_top_k(rng, monkeypatch):
    """Indices have no derivative: a query stays differentiable in q, exactly as with top_k."""
    x = rng.uniform(-3, 3, (200, 3)).astype(np.float32)
    y = np.stack([np.sin(x[:, 0]) * x[:, 2], np.cos(x[:, 1])], 1).astype(np.float32)
    mem = llr.LLRMemory(jnp.asarray(x.T), jnp.asarray(y.T), jnp.ones(200, bool), jnp.int32(200))
    w = jnp.array([1.0, 0.1, 1.0])

    spec = spec_of(mem, 20, (True, False, False), select=native.smallest_k)

    def predicted(q):
        return llr.query(spec, mem, q, w, jnp.float32(1e-6))[:, -1].sum()

    q = jnp.array([0.3, 1.0, 0.5])
    with_kernel = np.asarray(jax.grad(lambda q: predicted(q))(q))
    monkeypatch.setattr(native, "available", lambda: False)
    with_top_k = np.asarray(jax.grad(lambda q: predicted(q))(q))  # a fresh trace
    assert np.all(np.isfinite(with_kernel)) and np.any(with_kernel != 0)
    np.testing.assert_array_equal(with_kernel, with_top_k)


def test_bad_k_is_refused():
    with pytest.raises(ValueError, match="k = 0"):
        native.smallest_k(jnp.zeros(5), 0)
    with pytest.raises(ValueError, match="k = 6"):
        native.smallest_k(jnp.zeros(5), 6)


@compiled
@pytest.mark.slow
def test_a_run_is_bitwise_the_same_with_top_k(monkeypatch):
    """The kernel changes nothing but the speed: every return and the final agents equal."""
    cfg = config.load("pendulum-vgbp-lstd", {"seeds": 2, "trials": 3})
    fast = runner.run(cfg)
    jax.clear_caches()
    monkeypatch.setattr(native, "available", lambda: False)
    slow = runner.run(cfg)
    jax.clear_caches()
    assert_same_run(fast, slow)


@compiled
def test_with_the_kernel_the_program_calls_it(rng):
    x = jnp.asarray(rng.standard_normal((2, 100)).astype(np.float32))
    text = jax.jit(native.smallest_k, static_argnums=1).lower(x, 5).compile().as_text()
    assert "vgbp_smallest_k_f32" in text and "TopK" not in text  # top_k's branch folded away


def test_without_the_kernel_the_selection_is_top_k(monkeypatch, rng):
    monkeypatch.setattr(native, "available", lambda: False)
    x = jnp.asarray(rng.standard_normal((2, 100)).astype(np.float32))
    text = jax.jit(lambda x: native.smallest_k(x, 5)).lower(x).as_text()  # a fresh trace
    assert "top_k" in text and "vgbp_smallest_k" not in text
    np.testing.assert_array_equal(native.smallest_k(x, 5), top_k_indices(x, 5))


WRITES_ITS_OUTPUT = 'while [ "$1" != "-o" ]; do shift; done\necho built > "$2"\n'


def fake_compiler(folder, script: str):
    """A shell script standing in for the C++ compiler."""
    fake = folder / "cxx"
    fake.write_text("#!/bin/sh\n" + script)
    fake.chmod(0o755)
    return fake


def test_a_failed_build_leaves_no_file_and_falls_back(tmp_path, monkeypatch):
    broken = fake_compiler(tmp_path, "echo 'no compiler here' >&2\nexit 1\n")
    target = tmp_path / "lib" / "libx.so"
    with pytest.raises(native.subprocess.CalledProcessError):
        native._compile([str(broken)], target)
    assert list(target.parent.iterdir()) == []
    monkeypatch.setenv("CXX", str(broken))
    monkeypatch.setenv("VGBP_NATIVE_DIR", str(tmp_path))
    monkeypatch.delenv("VGBP_NATIVE", raising=False)  # so that it tries to build
    assert native.library.__wrapped__() is None  # uncached: the process's own kernel stays
    assert sorted(p.name for p in tmp_path.iterdir()) == [".lock", "cxx", "lib"]  # tried, no .so


def test_a_new_build_removes_month_old_libraries_of_other_versions(tmp_path):
    fake = fake_compiler(tmp_path, WRITES_ITS_OUTPUT)
    folder = tmp_path / "native"
    folder.mkdir()
    old, recent = (folder / f"libvgbp_smallest_k-{n}.so" for n in ("old", "new"))
    other = folder / "unrelated.so"
    for path in (old, recent, other):
        path.write_text("")
    month = 31 * 86400
    os.utime(old, (old.stat().st_atime - month, old.stat().st_mtime - month))
    os.utime(other, (other.stat().st_atime - month, other.stat().st_mtime - month))
    native._compile([str(fake)], folder / "libvgbp_smallest_k-current.so")
    assert sorted(p.name for p in folder.iterdir()) == [
        "libvgbp_smallest_k-current.so",
        "libvgbp_smallest_k-new.so",
        "unrelated.so",
    ]


def test_no_home_folder_falls_back(monkeypatch):
    """A container without a home folder: Path.home() raises; the selection is top_k."""
    for name in ("VGBP_NATIVE", "VGBP_NATIVE_DIR", "XDG_CACHE_HOME"):
        monkeypatch.delenv(name, raising=False)

    def no_home():
        raise RuntimeError("Could not determine home directory.")

    monkeypatch.setattr(native.Path, "home", no_home)
    assert native.library.__wrapped__() is None


def test_disabled_by_the_environment(monkeypatch):
    monkeypatch.setenv("VGBP_NATIVE", "0")
    assert native.library.__wrapped__() is None


def test_the_store_keys_programs_by_the_selection(monkeypatch):
    """A stored executable that calls the kernel must not be loaded where top_k is traced."""
    device = jax.devices()[0]
    with_kernel = executables._key("recipe", (np.zeros(3, np.float32),), device)
    other = not native.available()
    monkeypatch.setattr(native, "available", lambda: other)
    assert executables._key("recipe", (np.zeros(3, np.float32),), device) != with_kernel


@pytest.fixture
def built(tmp_path):
    """A copy of this installation's library and its checksum in a folder of its own."""
    if not native.available():
        pytest.skip("the kernel could not be compiled")
    lib = native.library()
    copy = tmp_path / lib.name
    shutil.copy(lib, copy)
    shutil.copy(native._checksum_file(lib), native._checksum_file(copy))
    return copy


def test_a_built_library_is_recorded_with_its_checksum(built):
    assert native._checksum_file(built).read_text().strip() == native._sha256(built)
    assert native._verified(built)


def _flip(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 1
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    "damage",
    {
        "flipped bit": _flip,
        "truncated": lambda p: p.write_bytes(p.read_bytes()[:4096]),
        "another library": lambda p: p.write_bytes(b"\x7fELF" + bytes(1000)),
        "checksum changed": lambda p: _flip(native._checksum_file(p)),
        "checksum lost": lambda p: native._checksum_file(p).unlink(),
        "library lost": lambda p: p.unlink(),
    }.values(),
    ids=[
        "flipped bit",
        "truncated",
        "another library",
        "checksum changed",
        "checksum lost",
        "library lost",
    ],
)
def test_a_damaged_library_is_refused_before_it_is_loaded(built, capsys, damage):
    """Checked before loading: loading a damaged library can kill the process by a signal."""
    damage(built)
    assert not native._verified(built)
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("vgbp: warning: the k-NN kernel") and "building it again" in line


def test_a_library_never_built_is_built_without_a_warning(tmp_path, capsys):
    assert not native._verified(tmp_path / "libvgbp_smallest_k-x.so")
    assert capsys.readouterr().err == ""


@pytest.mark.skipif(not has_compiler, reason="no C++ compiler")
def test_a_library_that_fails_its_self_test_is_not_installed(tmp_path):
    """A "compiler" whose output is no working kernel: the self-test (in a process of its own)
    fails, and neither the library nor a checksum is left."""
    fake = fake_compiler(tmp_path, WRITES_ITS_OUTPUT)
    target = tmp_path / "lib" / "libvgbp_smallest_k-x.so"
    with pytest.raises(native.subprocess.CalledProcessError):
        native._build([str(fake)], target)
    assert sorted(p.name for p in target.parent.iterdir()) == [".lock"]


@compiled
def test_the_self_test_passes_for_the_built_library(built):
    native._self_test(built)  # raises on a difference from lax.top_k or a crash
