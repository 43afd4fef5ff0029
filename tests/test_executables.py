"""The store of compiled programs (``vgbp_jax.executables``): a stored program is loaded without
tracing and computes bitwise what the freshly compiled one did, with or without progress
reports; programs with a host callback are not stored; a damaged entry is compiled again; other
settings get entries of their own; and a new process loads what another stored (XLA:CPU's
LAPACK kernels must be set up first: without that the loaded program crashed)."""

from __future__ import annotations

import collections
import os
import subprocess
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr
from clihelp import vgbp_script

from vgbp_jax import config, executables, experiment

NAME = "pendulum-vgbp-lstd"  # its LSTD update calls LAPACK
TINY = {"seeds": 2, "trials": 2, "model.memory": 200, "model.neighbours": 10}


@pytest.fixture
def store(tmp_path):
    executables.enable(tmp_path / "store")
    return tmp_path / "store"


def entries(store) -> list:
    return sorted(store.rglob("*.pkl"))


def counted_run(monkeypatch, cfg, **kwargs):
    """``experiment.run`` with the program traces and the store's hits counted."""
    counts: collections.Counter = collections.Counter()
    run_keys = experiment.run_keys

    def counted_run_keys(seeds):  # called once in every trace of the run program
        counts["traces"] += 1
        return run_keys(seeds)

    def listener(event: str, **kwargs) -> None:
        if event == executables.HIT_EVENT:
            counts["hits"] += 1

    monkeypatch.setattr(experiment, "run_keys", counted_run_keys)
    jax.monitoring.register_event_listener(listener)
    try:
        res = experiment.run(cfg, **kwargs)
    finally:
        jax.monitoring.unregister_event_listener(listener)
    return res, counts


def same_results(a, b) -> bool:
    leaves = zip(jax.tree.leaves(a.final_state), jax.tree.leaves(b.final_state), strict=True)
    return np.array_equal(a.returns, b.returns) and all(np.array_equal(x, y) for x, y in leaves)


@pytest.mark.parametrize("devices", [1, 2])
def test_a_stored_program_loads_without_tracing_and_computes_the_same(store, monkeypatch, devices):
    cfg = config.load(NAME, {**TINY, "devices": devices})
    first, counts = counted_run(monkeypatch, cfg)
    assert counts == {"traces": 1}
    assert len(entries(store)) == 1  # one entry, loaded onto each device
    second, counts = counted_run(monkeypatch, cfg)
    assert counts == {"hits": devices}  # loaded, not traced
    assert same_results(first, second)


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
    assert same_results(plain, first)
    assert same_results(first, second)


def test_a_damaged_entry_is_compiled_again_and_replaced(store, monkeypatch):
    cfg = config.load(NAME, {**TINY, "devices": 1})
    first, _ = counted_run(monkeypatch, cfg)
    (entry,) = entries(store)
    entry.write_bytes(b"not a pickle")
    second, counts = counted_run(monkeypatch, cfg)
    assert counts == {"traces": 1}
    assert same_results(first, second)
    third, counts = counted_run(monkeypatch, cfg)  # the replaced entry loads
    assert counts == {"hits": 1}
    assert same_results(first, third)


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
        (folder / "x.pkl").write_bytes(b"entry")
        if name != "fedcba9876543210":
            for p in (folder / "x.pkl", folder):
                os.utime(p, (old, old))
    counted_run(monkeypatch, config.load(NAME, {**TINY, "devices": 1}))
    assert not folders["0123456789abcdef"].exists()
    assert folders["fedcba9876543210"].exists() and folders["notes"].exists()
    assert executables.source_hash() in {p.parent.name for p in entries(store)}


def test_the_key_tells_programs_apart():
    """Another recipe, input shape, dtype or JAX setting: another key. The device a share is on,
    and how many equal shares there are, do not change the program of a share."""
    devices = jax.devices()
    x, y = np.zeros((2, 3), np.float32), np.zeros((4, 3), np.float32)
    base = executables._key("a", [(x,)])
    same = [
        executables._key("a", [(x.copy(),)]),
        executables._key("a", [(jax.device_put(x, devices[0]),)]),
        executables._key("a", [(x,), (x,)]),
        executables._key("a", [(jax.device_put(x, devices[-1]),)]),
    ]
    assert set(same) == {base}
    others = [
        executables._key("b", [(x,)]),
        executables._key("a", [(y,)]),
        executables._key("a", [(x.astype(np.int32),)]),
        executables._key("a", [(x,), (y,)]),
    ]
    with jax.enable_x64(True):
        others.append(executables._key("a", [(x,)]))
    with jax.threefry_partitionable(False):
        others.append(executables._key("a", [(x,)]))
    assert len({base, *others}) == len(others) + 1


def test_a_run_on_one_device_loads_the_entry_of_a_run_on_two(store, monkeypatch):
    """One seed on one device is one share of a micro-batch, as each device's share of a
    two-device run of two seeds is: the same program, loaded from that run's entry (no trace),
    and the seed's numbers are the same."""
    if len(jax.devices()) < 2:
        pytest.skip("needs two devices")
    two, counts = counted_run(monkeypatch, config.load(NAME, {**TINY, "devices": 2}))
    assert counts == {"traces": 1}
    alone, counts = counted_run(monkeypatch, config.load(NAME, {**TINY, "seeds": 1, "seed": 1}))
    assert counts == {"hits": 1}
    assert len(entries(store)) == 1
    np.testing.assert_array_equal(alone.returns[0], two.returns[1])


def test_a_program_that_cannot_be_stored_still_runs(store):
    """A debug callback cannot be serialised: the program runs, nothing is kept, no error, and
    JAX's own cache is switched back on afterwards."""

    def f(x):
        jax.debug.print("x = {}", x)
        return x + 1.0

    parts = [(np.ones(2, np.float32),)]
    (exe,) = executables.compile_all(
        lambda: [jax.jit(f).lower(*parts[0]).compile()], parts, "debug-print"
    )
    np.testing.assert_array_equal(exe(*parts[0]), [2.0, 2.0])
    assert entries(store) == []
    assert jax.config.jax_enable_compilation_cache


def test_the_evaluation_is_stored_too(store):
    """The evaluation has no callback: it is kept even for a run with a progress bar."""
    cfg = config.load(NAME, {**TINY, "devices": 1})
    res = experiment.run(cfg, on_trial=lambda done, total: None)
    hits = []
    listener = lambda event, **kw: hits.append(event == executables.HIT_EVENT)  # noqa: E731
    jax.monitoring.register_event_listener(listener)
    try:
        first = experiment.evaluate(res.program, res.final_state, res.hp)
        assert not any(hits)
        second = experiment.evaluate(res.program, res.final_state, res.hp)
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
        stamps.append({p: p.stat().st_mtime_ns for p in (tmp_path / "cache").rglob("*.pkl")})
    assert len(stamps[0]) == 2  # the run and the evaluation program, each for both devices
    assert stamps[1] == stamps[0]
    xr.testing.assert_identical(outs[1], outs[0])  # returns, policy maps, greedy trials


def test_a_replicated_program_runs_on_its_device_and_computes_what_its_own_compilation_does():
    """``replicate`` copies the executable compiled for one device onto another without
    compiling: the copy runs there (XLA's device assignment moved too) and its results are
    bitwise those of a compilation for that device."""
    if len(jax.devices()) < 2:
        pytest.skip("needs two devices")
    d0, d1 = jax.devices()[:2]

    def step(c, _):
        return jnp.tanh(c @ c.T) + jnp.linalg.inv(c + 3.0), None  # a LAPACK call inside

    def f(x):
        return jax.lax.scan(step, x, None, 5)[0]

    x = np.random.default_rng(0).random((16, 16), np.float32)
    x0, x1 = jax.device_put(x, d0), jax.device_put(x, d1)
    compiled0 = jax.jit(f).lower(x0).compile()
    (copy,) = executables.replicate(compiled0, [d1])
    out = copy(x1)
    assert out.devices() == {d1}
    np.testing.assert_array_equal(out, jax.jit(f).lower(x1).compile()(x1))
    np.testing.assert_array_equal(out, compiled0(x0))
    with pytest.raises(Exception, match="device"):
        copy(x0)  # the copy belongs to its device only


@pytest.mark.parametrize("where", ["copy probe", "stored entry"])
def test_a_sigterm_inside_a_fallback_is_not_swallowed(store, monkeypatch, where):
    """The command line's SIGTERM handler raises ``cli.Terminated`` wherever the main thread is.
    The fallbacks that turn a failed copy or an unreadable entry into a compilation must let it
    through, or the run goes on to the end and leaves with status 0 (measured in CI: the signal
    arrived while the copy was probed)."""
    from vgbp_jax import cli

    def terminated(*args):
        raise cli.Terminated

    device = jax.devices()[0]
    if where == "copy probe":
        monkeypatch.setattr(executables, "_onto", terminated)
        with pytest.raises(cli.Terminated):
            executables._copies_run.__wrapped__(device, device)
    else:
        cfg = config.load(NAME, {**TINY, "devices": 1})
        experiment.run(cfg)  # writes the entry
        monkeypatch.setattr(executables, "_load", terminated)
        with pytest.raises(cli.Terminated):
            experiment.run(cfg)
