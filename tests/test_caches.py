"""Fault injection into every file the caches keep, in fresh ``vgbp run`` processes: a flipped bit
or a truncation of a store entry, of the k-NN kernel library or of its checksum must end in the
numbers of a run without any cache (``--no-cache``, ``VGBP_NATIVE=0``: the ``lax.top_k``
reference), bitwise, with one warning line on stderr; never in a death by a signal, never in
exit 0 with other numbers. JAX's own persistent cache is not used, even where the environment
names a folder for it, so it has no file to damage.

Slow (each case is a fresh process, and the fixture compiles twice): the default run checks the
same refusals in-process (tests/test_executables.py, tests/native/test_native.py)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from clihelp import vgbp_script

pytestmark = pytest.mark.slow

ARGS = ["run", "pendulum-vgbp-lstd", "--seeds", "2", "--trials", "3", "--no-progress", "--force"]


def vgbp(out: Path, caches: Path, *extra: str, **env: str) -> subprocess.CompletedProcess:
    environ = {
        **os.environ,
        "VGBP_CACHE_DIR": str(caches / "store"),
        "VGBP_NATIVE_DIR": str(caches / "native"),
        "JAX_COMPILATION_CACHE_DIR": str(caches / "jax"),
        **env,
    }
    environ.pop("VGBP_NO_CACHE", None)
    args = [vgbp_script(), *ARGS, "--out", str(out), *extra]
    return subprocess.run(args, env=environ, capture_output=True, text=True, timeout=900)


def returns(out: Path) -> np.ndarray:
    with xr.open_dataset(out / "results.nc") as ds:
        return ds.returns.values.copy()


@pytest.fixture(scope="module")
def warm(tmp_path_factory):
    """(the caches of one run, the reference returns): a run without caches and with ``top_k``,
    and one that built the kernel and filled the store."""
    tmp = tmp_path_factory.mktemp("caches")
    ref = vgbp(tmp / "ref", tmp / "none", "--no-cache", VGBP_NATIVE="0")
    assert ref.returncode == 0, ref.stderr
    filled = vgbp(tmp / "filled", tmp / "warm")
    assert filled.returncode == 0, filled.stderr
    np.testing.assert_array_equal(returns(tmp / "filled"), returns(tmp / "ref"))
    return tmp / "warm", returns(tmp / "ref")


def cache_file(caches: Path, which: str) -> Path:
    store = sorted((caches / "store").rglob("*.xla"), key=lambda p: p.stat().st_size)
    return {
        "largest store entry": store[-1],
        "smallest store entry": store[0],
        "kernel library": next((caches / "native").glob("*.so")),
        "kernel checksum": next((caches / "native").glob("*.so.sha256")),
    }[which]


def damage(path: Path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "flip":
        data[len(data) // 3] ^= 0x10
    else:
        del data[len(data) // 2 :]
    path.write_bytes(bytes(data))


def run_damaged(warm, tmp_path, which: str, how: str) -> None:
    caches, reference = warm
    shutil.copytree(caches, tmp_path / "caches")
    target = cache_file(tmp_path / "caches", which)
    damage(target, how)
    proc = vgbp(tmp_path / "out", tmp_path / "caches")
    assert proc.returncode >= 0, f"killed by signal {-proc.returncode}"
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    if proc.returncode == 0:
        assert lines[0].startswith("vgbp: warning:"), lines
        np.testing.assert_array_equal(returns(tmp_path / "out"), reference)
        again = vgbp(tmp_path / "again", tmp_path / "caches")  # repaired: silent, same numbers
        assert again.returncode == 0 and again.stderr == "", again.stderr
        np.testing.assert_array_equal(returns(tmp_path / "again"), reference)


@pytest.mark.parametrize("how", ["flip", "truncate"])
@pytest.mark.parametrize(
    "which", ["largest store entry", "smallest store entry", "kernel library", "kernel checksum"]
)
def test_damage_to_any_cache_file_never_changes_the_numbers(warm, tmp_path, which, how):
    run_damaged(warm, tmp_path, which, how)


def test_jax_s_own_cache_is_not_used(warm, tmp_path):
    """Even with ``JAX_COMPILATION_CACHE_DIR`` set (as ``vgbp`` was run here), with the store or
    without it (``--no-cache``), nothing is kept there: an unchecked copy of the programs could
    be loaded damaged."""
    caches, _ = warm
    proc = vgbp(tmp_path / "out", tmp_path, "--no-cache")
    assert proc.returncode == 0, proc.stderr
    for jax_cache in (caches / "jax", tmp_path / "jax"):
        assert not jax_cache.exists() or not any(jax_cache.iterdir())
