"""A resumed sweep ends in the uninterrupted result, bitwise, or in one line and status 2: never a
mix of runs made by other settings, precision or code.

Fault injection on a tiny sweep (3 points, 2 seeds, 4 trials): resume under another device count
or memory budget (runs found by their recorded (point, seed)), under --x64 and after a change of
the code (refused), with chunk files whose bytes are flipped or cut short (computed again), after
a SIGKILL at a random moment, and with temporary files a kill left.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from clihelp import run_main
from sweephelp import TINY, chunk_files, nc_bytes, one_error_line

from vgbp_jax import provenance, results

pytestmark = pytest.mark.slow  # integration: run by .ci/run and `pytest -m slow`, not by default

SMALL_CHUNKS = ["--memory-gb", "0.0004"]  # a few runs per chunk: several chunk files


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("resume") / "tiny.toml"
    path.write_text(TINY)
    return path


@pytest.fixture(scope="module")
def reference(tiny):
    """The uninterrupted sweep: one device, every run in one chunk."""
    out = tiny.parent / "reference"
    rc, _, err = sweep(tiny, out, "--devices", "1")
    assert rc == 0, err
    return out


@pytest.fixture
def float32_after():
    """--x64 in-process turns float64 on for the process: back to float32 after the test."""
    yield
    jax.config.update("jax_enable_x64", False)


def sweep(path: Path, out: Path, *args: str) -> tuple[int, str, str]:
    return run_main(["sweep", str(path), "--out", str(out), "--no-progress", *args])


def interrupted(tiny: Path, out: Path, *args: str, keep: int = 1) -> list[Path]:
    """A sweep into ``out`` left as an interruption leaves it: ``keep`` chunk files, no index."""
    rc, _, err = sweep(tiny, out, *args)
    assert rc == 0, err
    chunks = chunk_files(out)
    assert len(chunks) > keep, "the sweep must have several chunks for the test to mean anything"
    for path in chunks[keep:]:
        path.unlink()
    for name in ("index.json", "results.nc", "table.csv", "table.md"):
        (out / name).unlink()
    return chunks[:keep]


@pytest.mark.parametrize(
    "first, second",
    [
        ([*SMALL_CHUNKS, "--devices", "1"], ["--devices", "2"]),
        ([*SMALL_CHUNKS, "--devices", "2"], ["--devices", "1"]),
        (["--memory-gb", "0.0008", "--devices", "1"], [*SMALL_CHUNKS, "--devices", "1"]),
    ],
    ids=["devices-1-then-2", "devices-2-then-1", "other-chunk-size"],
)
def test_a_resume_with_other_devices_or_chunks_reuses_runs_bitwise(
    tiny, reference, tmp_path, first, second
):
    """Devices and memory budget do not change a run's numbers (micro-batches): the runs of the
    chunks left are reused by their recorded (point, seed), the rest computed, and results.nc
    equals the uninterrupted one bitwise."""
    out = tmp_path / "out"
    kept = interrupted(tiny, out, *first)
    stamps = [p.stat().st_mtime_ns for p in kept]
    rc, stdout, err = sweep(tiny, out, *second)
    assert rc == 0, err
    assert f"{len(kept)} reused" in stdout
    assert [p.stat().st_mtime_ns for p in kept] == stamps
    assert nc_bytes(out) == nc_bytes(reference)


def test_a_resume_in_float64_of_a_float32_sweep_is_refused(tiny, tmp_path, float32_after):
    """--x64 changes every number: the float32 chunks are not mixed in, nor silently dropped;
    one line names the difference and --force, and nothing is written. --force starts over."""
    out = tmp_path / "out"
    kept = interrupted(tiny, out, *SMALL_CHUNKS, "--devices", "1")
    before = {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    rc, _, err = sweep(tiny, out, *SMALL_CHUNKS, "--devices", "1", "--x64")
    line = one_error_line(err)
    assert rc == 2 and "precision float32, now float64" in line and "--force" in line
    assert {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    rc, _, err = sweep(tiny, out, "--devices", "1", "--x64", "--force")
    assert rc == 0, err
    assert not any(p.exists() for p in kept)
    with np.load(chunk_files(out)[0]) as f:
        assert json.loads(str(f["identity"]))["precision"] == "float64"
        assert f["returns"].dtype == np.float64
    index = json.loads((out / "index.json").read_text())
    assert index["provenance"]["precision"] == "float64"
    assert results.open_checked(out / "results.nc").attrs["precision"] == "float64"


def test_a_resume_after_a_change_of_the_code_is_refused(tiny, tmp_path, monkeypatch):
    out = tmp_path / "out"
    interrupted(tiny, out, *SMALL_CHUNKS, "--devices", "1")
    monkeypatch.setattr(provenance, "source_hash", lambda: "0" * 64)  # the code changed
    rc, _, err = sweep(tiny, out, *SMALL_CHUNKS, "--devices", "1")
    line = one_error_line(err)
    assert rc == 2 and "package source" in line and "--force" in line
    assert not (out / "index.json").exists()


def test_a_chunk_recording_other_versions_or_format_is_refused(tiny, tmp_path):
    """A chunk written by other library versions, and one of the old format that recorded no
    runs at all (as the old code wrote them), both refused."""
    out = tmp_path / "out"
    (kept,) = interrupted(tiny, out, *SMALL_CHUNKS, "--devices", "1")
    with np.load(kept) as f:
        arrays = {k: f[k] for k in f.files}
    identity = json.loads(str(arrays["identity"]))
    identity["versions"]["jax"] = "0.0.1"
    np.savez(kept, **{**arrays, "identity": np.asarray(json.dumps(identity))})
    rc, _, err = sweep(tiny, out, *SMALL_CHUNKS, "--devices", "1")
    assert rc == 2 and "jax 0.0.1, now" in one_error_line(err)
    old = {k: arrays[k] for k in ("returns", "terminated", "run_seconds")}
    np.savez(kept, **old)
    rc, _, err = sweep(tiny, out, *SMALL_CHUNKS, "--devices", "1")
    assert rc == 2 and "older vgbp" in one_error_line(err)


def damage(path: Path, how: str, rng: np.random.Generator) -> None:
    data = bytearray(path.read_bytes())
    if how == "truncate":
        del data[int(rng.integers(1, len(data))) :]
    elif how == "empty":
        data.clear()
    else:  # flip the bits of one byte: in the zip headers, an array's header or its data
        at = {"start": 0, "end": len(data) - 1}.get(how, int(rng.integers(0, len(data))))
        data[at] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["start", "end", "random-1", "random-2", "truncate", "empty"])
def test_a_damaged_chunk_is_computed_again(tiny, reference, tmp_path, how):
    """A chunk with a changed or missing byte is found (the zip's CRC of each array, the shapes)
    and computed again, or, where the change is in bytes nothing reads, reused: either way the
    results equal the uninterrupted ones bitwise."""
    out = tmp_path / "out"
    (kept,) = interrupted(tiny, out, *SMALL_CHUNKS, "--devices", "1")
    damage(kept, how, np.random.default_rng(sum(map(ord, how))))
    rc, _, err = sweep(tiny, out, *SMALL_CHUNKS, "--devices", "1")
    assert rc == 0, err
    assert nc_bytes(out) == nc_bytes(reference)
    if how in ("truncate", "empty", "start"):
        assert "damaged chunk computed again" in err


def test_temporary_files_of_a_killed_write_are_removed_on_resume(tiny, reference, tmp_path):
    out = tmp_path / "out"
    interrupted(tiny, out, *SMALL_CHUNKS, "--devices", "1")
    stale = [out / "chunks" / ".program00-abc.tmp-x1y2.npz", out / ".results.tmp-z9.nc"]
    for path in stale:
        path.write_bytes(b"half")
    rc, _, err = sweep(tiny, out, *SMALL_CHUNKS, "--devices", "1")
    assert rc == 0, err
    assert not any(p.exists() for p in stale)
    assert [str(p) for p in out.rglob(".*")] == []
    assert nc_bytes(out) == nc_bytes(reference)


def killed_and_resumed(tiny: Path, out: Path, delay: float) -> None:
    """``vgbp sweep`` in a fresh process, SIGKILLed ``delay`` seconds in (or finished)."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    argv = [sys.executable, "-m", "vgbp_jax.cli", "sweep", str(tiny), "--out", str(out)]
    proc = subprocess.Popen(
        [*argv, "--no-progress", "--devices", "1", *SMALL_CHUNKS],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)


def check_resumed(tiny: Path, reference: Path, out: Path) -> None:
    rc, _, err = sweep(tiny, out, *SMALL_CHUNKS, "--devices", "1")
    if rc == 2 and "already holds this sweep's results" in err:  # it had finished
        rc, _, err = 0, "", ""
    assert rc == 0, err
    assert nc_bytes(out) == nc_bytes(reference)


def test_a_sweep_killed_at_a_random_moment_resumes_to_the_same_result(tiny, reference, tmp_path):
    delay = float(np.random.default_rng().uniform(2.0, 12.0))
    out = tmp_path / "out"
    killed_and_resumed(tiny, out, delay)
    check_resumed(tiny, reference, out)


@pytest.mark.parametrize("seed", range(6))
def test_sweeps_killed_at_many_moments_resume_to_the_same_result(tiny, reference, tmp_path, seed):
    out = tmp_path / "out"
    for delay in np.random.default_rng(seed).uniform(0.5, 15.0, size=2):
        killed_and_resumed(tiny, out, float(delay))
    check_resumed(tiny, reference, out)
