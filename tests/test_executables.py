"""The store of compiled programs (``vgbp_jax.executables``): a stored program is loaded without
tracing and computes bitwise what the freshly compiled one did, with or without progress
reports; programs with a host callback are not stored; a damaged entry (checksum) is compiled
again with one warning line; everything that can change a program (settings, dependencies,
device) changes the key; and a new process loads what another stored (XLA:CPU's LAPACK kernels
must be set up first: without that the loaded program crashed). Fault injection in fresh
processes: tests/test_caches.py."""

from __future__ import annotations

import ast
import collections
import importlib.metadata
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
import xarray as xr
from clihelp import vgbp_script
from runhelp import assert_same_run

from vgbp_jax import config, executables, loop, runner

pytestmark = pytest.mark.slow  # integration: run by .ci/run and `pytest -m slow`, not by default

NAME = "pendulum-vgbp-lstd"  # its LSTD update calls LAPACK
TINY = {"seeds": 2, "trials": 2, "model.memory": 200, "model.neighbours": 10}


@pytest.fixture
def store(tmp_path):
    executables.enable(tmp_path / "store")
    return tmp_path / "store"


def entries(store) -> list:
    return sorted(store.rglob(f"*{executables.SUFFIX}"))


def counted_run(monkeypatch, cfg, **kwargs):
    """``runner.run`` with the program traces and the store's hits counted."""
    counts: collections.Counter = collections.Counter()
    run_keys = loop.run_keys

    def counted_run_keys(seeds):  # called once in every trace of the run program
        counts["traces"] += 1
        return run_keys(seeds)

    def listener(event: str, **kwargs) -> None:
        if event == executables.HIT_EVENT:
            counts["hits"] += 1

    monkeypatch.setattr(loop, "run_keys", counted_run_keys)
    jax.monitoring.register_event_listener(listener)
    try:
        res = runner.run(cfg, **kwargs)
    finally:
        jax.monitoring.unregister_event_listener(listener)
    return res, counts


@pytest.mark.parametrize("devices", [1, 2])
def test_a_stored_program_loads_without_tracing_and_computes_the_same(store, monkeypatch, devices):
    cfg = config.load(NAME, {**TINY, "devices": devices})
    first, counts = counted_run(monkeypatch, cfg)
    assert counts == {"traces": 1}
    assert len(entries(store)) == devices  # one entry per device
    second, counts = counted_run(monkeypatch, cfg)
    assert counts == {"hits": devices}  # loaded, not traced
    assert_same_run(first, second)


def test_a_run_with_progress_reports_is_stored_too(store, monkeypatch):
    """Its programs hold no host callback (progress is reported between chunks of trials), so a
    second run with a progress bar loads them, the start and the chunk program, and computes what
    the run without progress reports computes."""
    cfg = config.load(NAME, {**TINY, "devices": 1})
    plain, _ = counted_run(monkeypatch, cfg)
    first, counts = counted_run(monkeypatch, cfg, on_trial=lambda done, total: None)
    assert counts == {"traces": 1}  # the start program draws the keys
    assert len(entries(store)) == 3  # the whole run, its start and its chunk of trials
    second, counts = counted_run(monkeypatch, cfg, on_trial=lambda done, total: None)
    assert counts == {"hits": 2}
    assert_same_run(plain, first)
    assert_same_run(first, second)


@pytest.mark.parametrize(
    "damage",
    [
        lambda b: b"not an entry",
        lambda b: b[: len(b) // 2],  # truncated
        lambda b: b[:-100] + bytes([b[-100] ^ 1]) + b[-99:],  # one flipped bit
        lambda b: b"0" * 64 + b[64:],  # another checksum
    ],
)
def test_a_damaged_entry_is_compiled_again_and_replaced(store, monkeypatch, capsys, damage):
    cfg = config.load(NAME, {**TINY, "devices": 1})
    first, _ = counted_run(monkeypatch, cfg)
    (entry,) = entries(store)
    entry.write_bytes(damage(entry.read_bytes()))
    capsys.readouterr()
    second, counts = counted_run(monkeypatch, cfg)
    assert counts == {"traces": 1}
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("vgbp: warning: compiled-program store entry")
    assert_same_run(first, second)
    third, counts = counted_run(monkeypatch, cfg)  # the replaced entry loads
    assert counts == {"hits": 1}
    assert_same_run(first, third)
    assert capsys.readouterr().err == ""


def test_the_checksum_is_checked_before_anything_is_unpickled(tmp_path):
    path = tmp_path / "entry.xla"
    executables.write_entry(path, b"payload")
    assert executables.read_entry(path) == b"payload"
    data = bytearray(path.read_bytes())
    data[-1] ^= 1
    path.write_bytes(bytes(data))
    with pytest.raises(executables.Damaged):
        executables.read_entry(path)
    assert executables.read_entry(tmp_path / "none.xla") is None


def test_other_static_settings_get_an_entry_of_their_own(store, monkeypatch):
    a = config.load(NAME, {**TINY, "devices": 1})
    b = config.load(NAME, {**TINY, "devices": 1, "model.neighbours": 8})
    ra, _ = counted_run(monkeypatch, a)
    rb, counts = counted_run(monkeypatch, b)
    assert counts == {"traces": 1}
    assert len(entries(store)) == 2
    assert not np.array_equal(ra.returns, rb.returns)


def test_only_unused_folders_of_other_source_versions_are_removed(store, monkeypatch):
    """Another version's folder goes once nothing wrote to it for a week; a recent one (another
    checkout sharing the store) and folders that are not the store's stay."""
    old = time.time() - (executables.STALE_DAYS + 1) * 86400
    folders = {name: store / name for name in ("0123456789abcdef", "fedcba9876543210", "notes")}
    for name, folder in folders.items():
        folder.mkdir(parents=True)
        (folder / "x.xla").write_bytes(b"entry")
        if name != "fedcba9876543210":
            for p in (folder / "x.xla", folder):
                os.utime(p, (old, old))
    counted_run(monkeypatch, config.load(NAME, {**TINY, "devices": 1}))
    assert not folders["0123456789abcdef"].exists()
    assert folders["fedcba9876543210"].exists() and folders["notes"].exists()
    assert executables.source_hash() in {p.parent.name for p in entries(store)}


def test_the_key_tells_programs_apart(monkeypatch):
    """Another recipe, input shape, dtype, JAX setting, XLA flag, device or version of a traced
    dependency: another key. A copy of the inputs, placed or not: the same key."""
    d0, d_last = jax.devices()[0], jax.devices()[-1]
    x, y = np.zeros((2, 3), np.float32), np.zeros((4, 3), np.float32)
    base = executables._key("a", (x,), d0)
    assert executables._key("a", (x.copy(),), d0) == base
    assert executables._key("a", (jax.device_put(x, d0),), d0) == base
    others = [
        executables._key("b", (x,), d0),
        executables._key("a", (y,), d0),
        executables._key("a", (x.astype(np.int32),), d0),
    ]
    if d_last != d0:
        others.append(executables._key("a", (x,), d_last))
    with jax.enable_x64(True):
        others.append(executables._key("a", (x,), d0))
    with jax.threefry_partitionable(False):
        others.append(executables._key("a", (x,), d0))
    with monkeypatch.context() as m:
        m.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=true")
        others.append(executables._key("a", (x,), d0))
    with monkeypatch.context() as m:
        deps = executables.dependencies()
        m.setattr(executables, "dependencies", lambda: [*deps[:-1], ["optax", "0.0.1", "x"]])
        others.append(executables._key("a", (x,), d0))
    assert len({base, *others}) == len(others) + 1


def test_every_traced_dependency_is_fingerprinted():
    """Each of jax, jaxlib, numpy, optax, ml_dtypes, opt_einsum with its version and a hash of
    its installation record; the Python version too."""
    python, *deps = executables.dependencies()
    assert python == sys.version
    assert [d[0] for d in deps] == list(executables.TRACED)
    for name, version, digest in deps:
        assert version == importlib.metadata.version(name)
        assert len(digest) == 16


def test_a_changed_installation_changes_the_fingerprint(monkeypatch, tmp_path):
    """A reinstalled optax with another record (another file content), or a development checkout
    (no record of its sources) whose file changed: another fingerprint."""
    real = importlib.metadata.distribution("optax")
    record = real.read_text("RECORD")

    class Dist:
        version = real.version

        def __init__(self, text):
            self.text = text

        def read_text(self, name):
            return self.text

    installed = executables._fingerprint("optax")
    monkeypatch.setattr(importlib.metadata, "distribution", lambda name: Dist(record))
    assert executables._fingerprint("optax") == installed
    changed = record.replace("optax/__init__.py,sha256=", "optax/__init__.py,sha256=X", 1)
    assert changed != record
    monkeypatch.setattr(importlib.metadata, "distribution", lambda name: Dist(changed))
    assert executables._fingerprint("optax") != installed

    package = tmp_path / "devpkg"
    package.mkdir()
    (package / "__init__.py").write_text("x = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(importlib.metadata, "distribution", lambda name: Dist("devpkg.pth,,\n"))
    before = executables._fingerprint("devpkg")
    (package / "__init__.py").write_text("x = 22\n")
    assert executables._fingerprint("devpkg") != before


def test_a_run_after_a_dependency_changed_compiles_again(store, monkeypatch):
    """What the user found: a changed optax must not get the old program from the store."""
    cfg = config.load(NAME, {**TINY, "devices": 1})
    counted_run(monkeypatch, cfg)
    deps = executables.dependencies()
    monkeypatch.setattr(executables, "dependencies", lambda: [*deps[:-1], ["optax", "9", "x"]])
    _, counts = counted_run(monkeypatch, cfg)
    assert counts == {"traces": 1}
    assert len(entries(store)) == 2


def test_a_program_that_cannot_be_stored_still_runs(store):
    """A debug callback cannot be serialised: the program runs, nothing is kept, no error."""

    def f(x):
        jax.debug.print("x = {}", x)
        return x + 1.0

    parts = [(np.ones(2, np.float32),)]
    (exe,) = executables.compile_all(jax.jit(f), parts, "debug-print")
    np.testing.assert_array_equal(exe(*parts[0]), [2.0, 2.0])
    assert entries(store) == []


def test_the_evaluation_is_stored_too(store):
    """The evaluation has no callback: it is kept even for a run with a progress bar."""
    cfg = config.load(NAME, {**TINY, "devices": 1})
    res = runner.run(cfg, on_trial=lambda done, total: None)
    hits = []
    listener = lambda event, **kw: hits.append(event == executables.HIT_EVENT)  # noqa: E731
    jax.monitoring.register_event_listener(listener)
    try:
        first = runner.evaluate(res.program, res.final_state, res.hp)
        assert not any(hits)
        second = runner.evaluate(res.program, res.final_state, res.hp)
    finally:
        jax.monitoring.unregister_event_listener(listener)
    assert sum(hits) == 1
    for a, b in zip(first, second, strict=True):
        if a is not None and not isinstance(a, tuple):
            np.testing.assert_array_equal(a, b)


def test_a_new_process_loads_the_stored_program(tmp_path):
    """Two ``vgbp run`` processes sharing a cache: the second loads the first's programs (the
    entries are not written again) and writes the same results."""
    env = {**os.environ, "VGBP_CACHE_DIR": str(tmp_path / "cache")}
    args = [vgbp_script(), "run", NAME, "--no-progress", "--devices", "2"]
    args += [a for k, v in TINY.items() for a in (("--set", f"{k}={v}") if "." in k else ())]
    args += ["--seeds", "2", "--trials", "2"]
    outs, stamps = [], []
    for i in range(2):
        out = tmp_path / f"run{i}"
        proc = subprocess.run([*args, "--out", str(out)], env=env, capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        with xr.open_dataset(out / "results.nc") as ds:
            outs.append(ds.load())
        stamps.append({p: p.stat().st_mtime_ns for p in (tmp_path / "cache").rglob("*.xla")})
    # the run and the evaluation program for each of both devices, and the passive return's
    assert len(stamps[0]) == 5
    assert stamps[1] == stamps[0]
    xr.testing.assert_identical(outs[1], outs[0])  # returns, policy maps, greedy trials


def test_a_sigterm_inside_a_fallback_is_not_swallowed(store, monkeypatch):
    """The command line's SIGTERM handler raises ``cli.Terminated`` wherever the main thread is.
    The fallback that turns an unreadable entry into a compilation must let it through, or the
    run goes on to the end and leaves with status 0 (measured in CI)."""
    from vgbp_jax import cli

    def terminated(*args):
        raise cli.Terminated

    cfg = config.load(NAME, {**TINY, "devices": 1})
    runner.run(cfg)  # writes the entry
    monkeypatch.setattr(executables, "read_entry", terminated)
    with pytest.raises(cli.Terminated):
        runner.run(cfg)


# Private members of JAX objects the package once used (a compiled program's, the unpickler of
# serialised executables): found on any object, since what an expression holds is not known here.
PRIVATE_JAX_ATTRIBUTES = {"_executable", "_unloaded_executable", "_params", "_no_kwargs"}
PRIVATE_JAX_ATTRIBUTES |= {"_JaxPjrtUnpickler", "_JaxPjrtPickler", "_xla", "_jax"}


def private_jax_uses(source: str) -> list[str]:
    """Imports of private JAX or jaxlib modules or names (a component starting with ``_``), and
    private attributes of JAX modules or objects, in Python ``source``."""
    found, jax_names = [], {"jax", "jaxlib"}
    tree = ast.parse(source)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] in jax_names:
                    jax_names.add((alias.asname or alias.name).split(".")[0])
                    if any(part.startswith("_") for part in alias.name.split(".")):
                        found.append(f"line {node.lineno}: import {alias.name}")
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in jax_names:
            parts = [*node.module.split("."), *(a.name for a in node.names)]
            if any(p.startswith("_") and not p.startswith("__") for p in parts):
                found.append(f"line {node.lineno}: from {node.module} import ...")
            jax_names.update(a.asname or a.name for a in node.names)
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute) or not node.attr.startswith("_"):
            continue
        if node.attr.startswith("__"):
            continue
        base = node.value
        while isinstance(base, ast.Attribute):
            base = base.value
        on_jax = isinstance(base, ast.Name) and base.id in jax_names
        if on_jax or node.attr in PRIVATE_JAX_ATTRIBUTES:
            found.append(f"line {node.lineno}: .{node.attr}")
    return found


def test_the_package_uses_no_private_jax_api():
    package = Path(executables.__file__).parent
    uses = {
        str(path.relative_to(package)): private_jax_uses(path.read_text())
        for path in sorted(package.rglob("*.py"))
    }
    assert {path: found for path, found in uses.items() if found} == {}


@pytest.mark.parametrize(
    "source",
    [
        "from jax._src.lib import xla_client",
        "import jax._src.config",
        "import jaxlib._jax as j",
        "from jax.experimental import serialize_executable as s\ns._JaxPjrtUnpickler",
        "def f(compiled):\n    return compiled._executable",
        "import jax\njax.config._value_holders",
        "from jax import _src",
    ],
)
def test_the_scan_finds_private_uses(source):
    assert private_jax_uses(source)


def test_the_scan_leaves_public_uses_alone():
    source = "import jax\nfrom jax.experimental import serialize_executable\nself._root = 1\n"
    assert private_jax_uses(source + "x = jax.numpy.zeros(3).__array__()\n") == []
