"""A sweep shared by processes (``vgbp sweep --processes N``, ``--distributed``) gives exactly the
numbers of one process, survives a process killed mid-way (the same command again reuses the
chunks finished and ends with the same numbers), and is refused in one line where its processes
were started differently, where another command holds the folder, or where its flags are bad.

Every process here is a fresh Python with JAX's multi-process runtime on 127.0.0.1; the tiny
sweeps of the resume tests keep them to seconds of work (the compilations take the time).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from clihelp import run_main
from sweephelp import TINY, chunk_files, nc_bytes, one_error_line

from vgbp_jax import distributed, files

SMALL_CHUNKS = ["--memory-gb", "0.0004"]  # two runs per chunk: three chunks of the tiny sweep
needs_two_cores = pytest.mark.skipif(
    len(distributed.cores()) < 2, reason="two processes of one core each need two cores"
)

pytestmark = pytest.mark.slow  # integration: run by .ci/run and `pytest -m slow`, not by default

# Longer trials and more seeds: six chunks of about a second each, so a kill lands mid-way.
LONGER = TINY.replace("seeds = 2", "seeds = 4").replace("trials = 4", "trials = 40")
TIMING_KEYS = {"seed_steps_per_second"}  # of an index entry: the one that may differ


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("distributed")


@pytest.fixture(scope="module")
def tiny(folder):
    path = folder / "tiny.toml"
    path.write_text(TINY)
    return path


def sweep(path: Path, out: Path, *args: str) -> tuple[int, str, str]:
    return run_main(["sweep", str(path), "--out", str(out), "--no-progress", *args])


@pytest.fixture(scope="module")
def reference(tiny):
    """The one-process sweep, on every device (two: conftest)."""
    out = tiny.parent / "reference"
    rc, _, err = sweep(tiny, out, *SMALL_CHUNKS)
    assert rc == 0, err
    return out


def points(out: Path) -> list[dict]:
    """index.json's points without the figures of time."""
    entries = json.loads((out / "index.json").read_text())["points"]
    return [{k: v for k, v in e.items() if k not in TIMING_KEYS} for e in entries]


@pytest.mark.slow  # 30-50 s: each process compiles the program
@needs_two_cores
def test_two_processes_give_the_numbers_of_one_process_exactly(tiny, reference, tmp_path):
    """Bitwise: runs go in micro-batches of a fixed size, so a run's numbers depend neither on
    its chunk nor on the process that computed it; the index lists the same points."""
    out = tmp_path / "two"
    rc, stdout, err = sweep(tiny, out, *SMALL_CHUNKS, "--processes", "2")
    assert rc == 0, err
    assert "3 chunk(s) computed by 2 processes, 0 reused" in stdout
    assert nc_bytes(out) == nc_bytes(reference)
    assert points(out) == points(reference)
    for name in ("table.md", "table.csv", "sensitivity.png", "comparison.png", "sweep.json"):
        assert (out / name).is_file(), name
    assert not (out / files.LOCK_NAME).exists()  # released by process 0


def started(path: Path, out: Path, *args: str, env: dict | None = None) -> subprocess.Popen:
    """``vgbp sweep --distributed`` in a fresh process with one host device (on any core)."""
    argv = [sys.executable, "-m", "vgbp_jax.cli", "sweep", str(path), "--out", str(out)]
    base = distributed.child_env(distributed.cores()[:1])
    del base[distributed.CORES_VARIABLE]
    return subprocess.Popen(
        [*argv, "--distributed", "--no-progress", *args],
        env=base | (env or {}),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def by_hand(path: Path, out: Path, process: int, port: int, *args: str) -> subprocess.Popen:
    """Process ``process`` of two, started by hand."""
    where = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2"]
    return started(path, out, *where, "--process-id", str(process), *args)


def slurm_task(path: Path, out: Path, process: int, job: int, *args: str) -> subprocess.Popen:
    """Task ``process`` of two of a SLURM job step on this machine, as ``srun`` starts it."""
    env = dict(SLURM_JOB_ID=str(job), SLURM_STEP_NODELIST="localhost", SLURM_NTASKS="2")
    env |= dict(SLURM_PROCID=str(process), SLURM_LOCALID=str(process))
    return started(path, out, *args, env=env)


@pytest.mark.parametrize(
    "other, says",
    [
        ("sweep", "another sweep file or other settings"),
        ("x64", "another precision (--x64)"),
        ("memory", "another chunk layout (--memory-gb"),
    ],
)
def test_processes_started_differently_refuse_in_one_line(tiny, tmp_path, other, says):
    """Another sweep file (here: other values of an axis), precision or chunk layout in one
    process: every process refuses in one line, status 2, before anything is compiled or
    written (the folder is not even left behind)."""
    path, args = tiny, []
    if other == "sweep":
        path = tmp_path / "tiny.toml"  # the same name, another axis: the other file
        path.write_text(TINY.replace("[0.0, 0.5, 0.9]", "[0.0, 0.5, 0.8]"))
    elif other == "x64":
        args = ["--x64"]
    else:
        args = ["--memory-gb", "0.0004"]
    out = tmp_path / "out"
    port = distributed.free_port()
    procs = [by_hand(tiny, out, 0, port), by_hand(path, out, 1, port, *args)]
    ends = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [2, 2], ends
    line = one_error_line(ends[0][1])
    assert f"process 1 of 2 was started with {says}" in line
    assert f"process 0 of 2 was started with {says}" in one_error_line(ends[1][1])
    assert not out.exists()


SLURM_PORTS = 65535 - 2**12 + 1  # JAX's port under SLURM: this + the job's number % 4096


def free_slurm_port() -> int:
    for port in np.random.default_rng().permutation(2**12) + SLURM_PORTS:
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", int(port)))
            except OSError:
                continue
            return int(port)
    raise AssertionError("no free port for a SLURM job here")


def test_the_processes_of_a_slurm_job_find_each_other(tiny, tmp_path):
    """No coordinator given: JAX's runtime finds the processes in SLURM's variables (here two
    tasks on this machine, one started with another memory budget, so that both refuse in one
    line once they have met, before anything is compiled)."""
    out = tmp_path / "out"
    job = free_slurm_port() - SLURM_PORTS  # the job whose port JAX derives is a free one
    procs = [slurm_task(tiny, out, 0, job), slurm_task(tiny, out, 1, job, *SMALL_CHUNKS)]
    ends = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [2, 2], ends
    assert "process 1 of 2 was started with another chunk layout" in one_error_line(ends[0][1])
    assert not out.exists()


def test_distributed_without_a_launcher_or_a_coordinator_is_refused(tiny, tmp_path):
    proc = started(tiny, tmp_path / "out")
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2 and "no launcher (SLURM, Open MPI) found" in one_error_line(err)
    assert not (tmp_path / "out").exists()


@needs_two_cores
def test_a_sweep_into_a_folder_another_command_holds_is_refused(tiny, tmp_path):
    """The processes of one sweep do not refuse each other (only process 0 holds the folder),
    but another command's hold on the folder refuses all of them, in one line."""
    out = tmp_path / "out"
    with files.locked(out):
        rc, _, err = sweep(tiny, out, "--processes", "2")
    assert rc == 2 and "being written by another vgbp command" in one_error_line(err)
    assert not out.exists()  # nothing written; the folder goes with the test's hold on it


@pytest.mark.parametrize(
    "flags",
    [
        ["--processes", "2", "--distributed"],
        ["--processes", "0"],
        ["--processes", "4096"],
        ["--processes", "2", "--devices", "1"],
        ["--coordinator", "127.0.0.1:1234"],
        ["--distributed", "--coordinator", "127.0.0.1:1234", "--num-processes", "2"],
        ["--distributed", "--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"],
        ["--distributed", "--coordinator", "h:99999", "--num-processes", "2", "--process-id", "0"],
        ["--distributed", "--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"],
        ["--distributed", "--coordinator", "h:1", "--num-processes", "0", "--process-id", "0"],
        ["--num-processes", "x"],
    ],
)
def test_bad_flags_are_refused_in_one_line_before_anything(tiny, tmp_path, flags):
    out = tmp_path / "out"
    rc, _, err = sweep(tiny, out, *flags)
    assert rc == 2, err
    one_error_line(err)
    assert not out.exists()


@pytest.fixture(scope="module")
def longer(folder):
    path = folder / "longer.toml"
    path.write_text(LONGER)
    out = folder / "longer-reference"
    rc, _, err = sweep(path, out, *SMALL_CHUNKS)
    assert rc == 0, err
    return path, out


def children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


@needs_two_cores
def test_a_process_killed_mid_way_then_the_command_again_gives_the_same_numbers(longer, tmp_path):
    """SIGKILL to process 1 once the first chunk is written: the command ends with status 1 and
    one line, the others are stopped and the finished chunks stay; the same command again reuses
    them (untouched) and ends with the numbers of one process."""
    path, reference = longer
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "vgbp_jax.cli", "sweep", str(path), "--out", str(out)]
    parent = subprocess.Popen(
        [*argv, "--no-progress", "--processes", "2", *SMALL_CHUNKS],
        env={k: v for k, v in os.environ.items() if k != "XLA_FLAGS"},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 240
    while not chunk_files(out) and time.monotonic() < deadline and parent.poll() is None:
        time.sleep(0.05)
    procs = children(parent.pid)
    assert len(procs) == 2 and chunk_files(out), "the sweep must be killed mid-way"
    os.kill(procs[1], signal.SIGKILL)
    _, err = parent.communicate(timeout=120)
    assert parent.returncode == 1, err
    line = one_error_line(err)
    assert "process 1 of 2 was killed (SIGKILL)" in line and "the same command again" in line
    assert not any(Path(f"/proc/{p}").exists() for p in procs)
    kept = {p: p.stat().st_mtime_ns for p in chunk_files(out)}
    assert 0 < len(kept) < 6 and not (out / "index.json").exists()
    rc, stdout, err = sweep(path, out, "--processes", "2", *SMALL_CHUNKS)
    assert rc == 0, err
    assert f"{len(kept)} reused" in stdout
    assert {p: p.stat().st_mtime_ns for p in kept} == kept
    assert nc_bytes(out) == nc_bytes(reference)
    assert points(out) == points(reference)
