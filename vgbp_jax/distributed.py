"""A sweep shared by several processes, on JAX's multi-process runtime (docs/distributed.md).

``vgbp sweep SWEEP --distributed`` in every process a launcher started (SLURM's ``srun``, Open
MPI's ``mpirun``, or by hand with ``--coordinator HOST:PORT --num-processes N --process-id I``)
calls ``jax.distributed.initialize``; each process then computes its share of the sweep's chunks
on its own devices (``sweep.chunk_rows``: chunk k is process k % N's) into the shared ``--out``,
and process 0 writes the sweep's files once every chunk is there, as a one-process sweep does.
``vgbp sweep SWEEP --processes N`` starts N such processes on this machine (``launch``).

Why no collective beyond the start: runs are independent, so the processes need to agree only
on what they compute (``Session.agree``: small all-gathers when they start, of the sweep, the
code, the chunk layout and the folder, and whether any process refused). The end is
``jax.distributed.shutdown``, whose barrier waits as long as the slowest process computes
(``SHUTDOWN_SECONDS``), where a collective's own timeout might not; a process that dies is
found by JAX's health check (its heartbeats stop), which ends the others: the chunks finished
stay, and the same command again resumes the sweep.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from vgbp_jax.config import ConfigError

# How long process 0 may wait in the final barrier for the slowest process: its share of a long
# sweep, not a fault (a dead process is found by its missing heartbeats instead).
SHUTDOWN_SECONDS = 30 * 86400
MESSAGE_BYTES = 1024  # the longest refusal a process tells the others
HASH_BYTES = 16  # of each thing the processes agree on
PARTS_BYTES = 16 * HASH_BYTES  # room for that many of them
COORDINATOR = re.compile(r"^(?P<host>[^\s:]+|\[[0-9a-fA-F:]+\]):(?P<port>[0-9]{1,5})$")
BY_HAND = ("coordinator", "num_processes", "process_id")


def add_arguments(parser) -> None:
    """The flags of ``vgbp sweep`` that share it between processes."""
    parser.add_argument(
        "--distributed",
        action="store_true",
        help="this process is one of several a launcher started (SLURM, Open MPI, or by hand "
        "with --coordinator, --num-processes, --process-id): each computes a share of the chunks",
    )
    parser.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address")
    parser.add_argument("--num-processes", type=int, metavar="N", help="the processes in all")
    parser.add_argument("--process-id", type=int, metavar="I", help="this one's (0 .. N-1)")
    parser.add_argument(
        "--processes",
        type=int,
        metavar="N",
        help="start N processes on this machine, each with its share of the cores",
    )


def cores() -> list[int]:
    """The cores this process may run on (a launcher's binding, ``taskset``), in order."""
    return sorted(os.sched_getaffinity(0))


def argument_problem(args) -> str | None:
    """Why the flags of a shared sweep cannot go together, or None (bad input: status 2)."""
    given = [name for name in BY_HAND if getattr(args, name) is not None]
    if args.processes is not None:
        if args.distributed or given:
            return "--processes starts its processes itself: not with --distributed or " + (
                "--coordinator, --num-processes, --process-id"
            )
        if args.devices:
            return "--processes gives each process its share of the cores: not with --devices"
        here = len(cores())
        if not 1 <= args.processes <= here:
            return f"--processes: expected 1 to {here} (the cores here), got {args.processes}"
        return None
    if given and not args.distributed:
        return f"--{given[0].replace('_', '-')} is for --distributed"
    if given and len(given) < len(BY_HAND):
        return "--coordinator, --num-processes and --process-id go together"
    if given:
        match = COORDINATOR.match(args.coordinator)
        if match is None or not 1 <= int(match["port"]) <= 65535:
            return f"--coordinator: expected HOST:PORT, got {args.coordinator!r}"
        if args.num_processes < 1:
            return f"--num-processes: must be at least 1, got {args.num_processes}"
        if not 0 <= args.process_id < args.num_processes:
            return f"--process-id: expected 0 to {args.num_processes - 1}, got {args.process_id}"
    return None


def default_devices(args) -> int:
    """The host devices of a process of a shared sweep: one per core it may run on (0: the
    command line's default, one per core of the machine)."""
    return len(cores()) if getattr(args, "distributed", False) else 0


@dataclasses.dataclass(frozen=True)
class Session:
    """This process's place among the processes of one shared sweep."""

    process: int
    processes: int

    @property
    def share(self) -> tuple[int, int]:
        return self.process, self.processes

    def agree(self, problem: str | None, parts: dict[str, Any]) -> None:
        """Tell every process whether this one refused (``problem``) and what it was started
        with (``parts``: the same keys in every process); ConfigError, in one line, in every
        process if any refused or any part differs between them."""
        import numpy as np
        from jax.experimental import multihost_utils

        # One array of bytes: the same type in every process, float64 (--x64) or not.
        said = (problem or "").encode()[:MESSAGE_BYTES].ljust(MESSAGE_BYTES, b"\0")
        # Of one length, whatever the parts: processes of other versions still meet here.
        hashed = b"".join(_hash(value) for value in parts.values()).ljust(PARTS_BYTES, b"\0")
        every = multihost_utils.process_allgather(np.frombuffer(said + hashed, np.uint8))
        texts = every[:, :MESSAGE_BYTES]
        hashes = every[:, MESSAGE_BYTES:].reshape(self.processes, -1, HASH_BYTES)
        refusal = problem or self._refusal(texts, hashes, list(parts))
        if refusal:
            # Every process refuses here, together: leave the runtime together too, or the
            # first to leave would end the others (the runtime's health check) mid-sentence.
            self.finish()
            raise ConfigError(refusal)

    def _refusal(self, texts, every, names: list[str]) -> str | None:
        """Another process's refusal, or the first part it was started with otherwise."""
        import numpy as np

        for i, row in enumerate(texts):
            if row.any():
                said = bytes(row[row != 0]).decode(errors="replace")
                return f"process {i} of {self.processes} refused the sweep: {said}"
        for j, name in enumerate(names):
            differs = (every[:, j] != every[self.process, j]).any(axis=1)
            other = int(np.argmax(differs))
            if differs[other]:
                return (
                    f"process {other} of {self.processes} was started with {DIFFERENT[name]} "
                    f"than process {self.process}: start every process with the same command"
                )
        return None

    def finish(self) -> None:
        """Wait until every process has computed its share (the runtime's shutdown barrier)."""
        import jax

        jax.distributed.shutdown()


DIFFERENT = {  # what a difference of each part of ``started_with`` means, in words
    "sweep": "another sweep file or other settings",
    "precision": "another precision (--x64)",
    "code": "another version of the package (its source) or of its libraries",
    "layout": "another chunk layout (--memory-gb, or another number of devices per process)",
    "out": "another --out",
    "force": "another --force",
}


def started_with(spec, groups, out: Path, force: bool) -> dict[str, Any]:
    """What the processes of one shared sweep must agree on: the runs and their numbers, the
    code, how the runs are cut into chunks (which decides each process's share), the folder."""
    from vgbp_jax import provenance

    layout = [(dataclasses.astuple(g.layout), [p.index for p in g.points]) for g in groups]
    identity = provenance.identity()
    return {
        "sweep": spec.digest(),
        "precision": identity.pop("precision"),
        "code": identity,
        "layout": layout,
        "out": str(Path(out).resolve()),
        "force": force,
    }


def _hash(value: Any) -> bytes:
    text = json.dumps(value, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).digest()[:HASH_BYTES]


def start(args) -> Session:
    """``jax.distributed.initialize``: found by the launcher (SLURM, Open MPI) or given by hand.
    ConfigError in one line where neither says how."""
    import jax

    # The all-gathers of ``Session.agree`` run on the CPU: they need its collectives.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    by_hand = {}
    if args.coordinator is not None:
        by_hand = dict(
            coordinator_address=args.coordinator,
            num_processes=args.num_processes,
            process_id=args.process_id,
        )
    try:
        jax.distributed.initialize(**by_hand, shutdown_timeout_seconds=SHUTDOWN_SECONDS)
    except ValueError as exc:  # no launcher found, no coordinator given
        raise ConfigError(
            "--distributed: no launcher (SLURM, Open MPI) found; give --coordinator HOST:PORT, "
            f"--num-processes N and --process-id I ({' '.join(str(exc).split())})"
        ) from None
    except RuntimeError as exc:  # the coordinator did not answer in time
        raise ConfigError(
            f"--distributed: the processes did not all meet ({' '.join(str(exc).split())[:300]})"
        ) from None
    return Session(jax.process_index(), jax.process_count())


def folder_problem(out: Path, digest: str) -> str | None:
    """Why a process other than 0 does not see the folder process 0 prepared (its marker with
    the sweep's digest), or None: ``--out`` must be one folder every process sees."""
    try:
        marker = json.loads((Path(out) / "sweep.json").read_text())
    except (OSError, ValueError):
        marker = None
    if not isinstance(marker, dict) or marker.get("digest") != digest:
        return (
            f"--out {out}: this process does not see the folder process 0 prepared; every "
            "process must write into one folder (a shared file system)"
        )
    return None


# Starting N processes on this machine (--processes N).

GRACE_SECONDS = 10.0  # how long the others may take to end by themselves after one ended badly
STOP_SECONDS = 5.0  # how long a process asked to stop (SIGTERM) may take before SIGKILL


def child_argv(args, out: Path, processes: int, process: int, port: int) -> list[str]:
    """The ``vgbp sweep`` command of process ``process`` of ``processes``."""
    argv = [sys.executable, "-m", "vgbp_jax.cli", "sweep", args.sweep, "--out", str(out)]
    argv += ["--distributed", "--coordinator", f"127.0.0.1:{port}"]
    argv += ["--num-processes", str(processes), "--process-id", str(process)]
    if args.memory_gb is not None:
        argv += ["--memory-gb", repr(args.memory_gb)]
    flags = ("x64", "no_cache", "force")
    argv += [f"--{name.replace('_', '-')}" for name in flags if getattr(args, name)]
    if args.no_progress or process:
        argv.append("--no-progress")
    return argv


def child_env(mine: list[int]) -> dict[str, str]:
    """The environment of a process on the cores ``mine``: one host device for each (XLA:CPU's
    flag replaced), and the cores it pins itself to (``pin_to_cores``)."""
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "host_platform_device_count" not in f]
    env["XLA_FLAGS"] = " ".join([*flags, f"--xla_force_host_platform_device_count={len(mine)}"])
    env[CORES_VARIABLE] = ",".join(str(c) for c in mine)
    return env


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


CORES_VARIABLE = "VGBP_PROCESS_CORES"  # the cores ``launch`` gives one of its processes


def pin_to_cores() -> None:
    """In a process ``launch`` started: run on its share of the cores only (before JAX starts
    its threads, which inherit it), and end with the process that started it."""
    given = os.environ.pop(CORES_VARIABLE, None)
    if given is None:
        return
    os.sched_setaffinity(0, [int(c) for c in given.split(",")])
    try:
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG: SIGTERM when it ends
    except (OSError, AttributeError):
        pass


class _Relay(threading.Thread):
    """Copies a child's output as it comes (a progress bar ends its lines with a carriage
    return), to ours while ``on`` (process 0's), but for the greeting of JAX's CPU collectives
    (``NOISE``); keeps its last line."""

    NOISE = re.compile(rb"^\[Gloo\] Rank \d+ is connected to \d+ peer ranks\..*\n", re.M)

    def __init__(self, source, target, on: bool):
        super().__init__(daemon=True)
        self.source, self.target, self.on, self.tail = source, target, on, b""

    def run(self) -> None:
        pending = b""
        while data := os.read(self.source.fileno(), 65536):
            pending += data
            # Whole lines, and the rest of one that cannot be the greeting (a progress bar's)
            cut = max(pending.rfind(b"\n"), pending.rfind(b"\r")) + 1
            if not pending[cut:].startswith(b"["):
                cut = len(pending)
            self.show(self.NOISE.sub(b"", pending[:cut]))
            pending = pending[cut:]
        self.show(pending)

    def show(self, data: bytes) -> None:
        if self.on and data:
            binary = getattr(self.target, "buffer", None)  # none where a caller captures text
            if binary is None:
                self.target.write(data.decode(errors="replace"))
            else:
                binary.write(data)
            self.target.flush()
        self.tail = (self.tail + data)[-4096:]

    @property
    def last(self) -> str:
        """The last line it printed (of a progress bar: its last state)."""
        lines = re.split(r"[\r\n]+", self.tail.decode(errors="replace").strip())
        return lines[-1].strip() if lines else ""


def launch(args, out: Path, on_line: Callable[[str], None]) -> int:
    """Start ``args.processes`` processes of the sweep on this machine, on 127.0.0.1, each with
    its share of the cores (as many host devices, pinned to them), and wait for them. Process
    0's output is passed on; when one ends badly the others are stopped, ``on_line`` gets one
    line and the status is 1 (the finished chunks stay). A refusal all of them share (status 2)
    is passed on as it is. Ctrl-C or SIGTERM stops them all."""
    n = args.processes
    mine = cores()
    per = len(mine) // n
    port = free_port()
    procs, relays = [], []
    try:
        for i in range(n):
            proc = subprocess.Popen(
                child_argv(args, out, n, i, port),
                env=child_env(mine[i * per : (i + 1) * per]),
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                stdin=subprocess.DEVNULL,
                start_new_session=True,  # Ctrl-C reaches this process, which stops them
            )
            procs.append(proc)
            for source, target in ((proc.stdout, sys.stdout), (proc.stderr, sys.stderr)):
                relays.append(_Relay(source, target, on=i == 0))
                relays[-1].start()
        return _wait(procs, relays, out, on_line)
    finally:
        for relay in relays:
            relay.on = False
        _stop(procs)


def _wait(procs: list, relays: list, out: Path, on_line: Callable[[str], None]) -> int:
    n = len(procs)
    while not any(p.poll() not in (None, 0) for p in procs):
        if all(p.poll() == 0 for p in procs):
            _drain(relays)
            return 0
        time.sleep(0.1)
    first = next(i for i, p in enumerate(procs) if p.poll() not in (None, 0))
    deadline = time.monotonic() + GRACE_SECONDS
    while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
        time.sleep(0.1)
    codes = [p.poll() for p in procs]
    if codes[0] in (1, 2) and all(c == codes[0] for c in codes[1:] if c):
        _drain(relays)  # a refusal (or no results) that process 0 said itself
        return codes[0]
    for relay in relays:
        relay.on = False
    code = codes[first]
    how = f"was killed ({signal.Signals(-code).name})" if code < 0 else f"ended with status {code}"
    said = relays[2 * first + 1].last
    on_line(
        f"process {first} of {n} {how}{f' ({said})' if said else ''}; the chunks finished so far "
        f"stay in {out}: the same command again finishes the sweep"
    )
    return 1


def _drain(relays: list) -> None:
    for relay in relays:
        relay.join(timeout=STOP_SECONDS)


def _stop(procs: list) -> None:
    """SIGTERM to every process still running, SIGKILL to those still there after a while."""
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + STOP_SECONDS
    for proc in procs:
        try:
            proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
