"""The ``vgbp`` command line: bad input is status 2 with one line on stderr and writes nothing."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import xarray as xr
from clihelp import run_main, vgbp_script

from vgbp_jax import cli

NAME = "pendulum-vgbp-lstd"
TINY = ["--set", "model.memory=200", "--set", "model.neighbours=10"]

# the keys of summary.json (docs/results.md)
SUMMARY_KEYS = [
    "experiment",
    "env",
    "algorithm",
    "seeds",
    "trials",
    "trial_seconds",
    "returns_mean",
    "returns_min",
    "returns_max",
    "ci95_low",
    "ci95_high",
    "final_return_mean",
    "final_return_ci95",
    "passive_return",
    "convergence_trial",
    "convergence_trial_strict",
    "convergence_interaction_seconds",
    "compile_seconds",
    "run_seconds",
    "seed_steps_per_second",
    "config",
    "versions",
]


def assert_one_error_line(err: str):
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("vgbp: error:"), err
    assert len(lines[0]) > len("vgbp: error: ")


BAD_ARGS = {
    "unknown-experiment": ["run", "no-such-experiment"],
    "sweep-file-as-experiment": ["run", "pendulum-lstd-grid"],
    "experiment-name-a-path": ["run", NAME, "--set", "experiment=../../elsewhere"],
    "actions-twice": ["run", "pendulum-sarsa", "--set", "actions=[-3, 3, 3]"],
    "action-set-twice": ["run", NAME, "--set", "action.set=[0, 0]"],
    "experiment-typo": ["run", "pendulum-vgbp-lstdd"],
    "missing-toml-path": ["run", "does/not/exist.toml"],
    "unknown-key": ["run", NAME, "--set", "critic.lamda=0.5"],
    "ill-typed": ["run", NAME, "--set", "gamma=fast"],
    "gamma-one": ["run", NAME, "--set", "gamma=1.0"],
    "lambda-above-one": ["run", NAME, "--set", "critic.lambda=1.5"],
    "lambda-negative": ["run", NAME, "--set", "critic.lambda=-0.2"],
    "k-above-n": ["run", NAME, "--set", "model.neighbours=3000"],
    "k-above-n-small": ["run", NAME, "--set", "model.memory=20", "--set", "model.neighbours=30"],
    "list-length": ["run", NAME, "--set", "model.scaling=[1, 0.1]"],
    "set-without-equals": ["run", NAME, "--set", "gamma"],
    "unknown-choice": ["run", NAME, "--set", "critic.solver=cholesky"],
    "seeds-zero": ["run", NAME, "--seeds", "0"],
    "seeds-negative": ["run", NAME, "--seeds", "-3"],
    "seeds-not-int": ["run", NAME, "--seeds", "abc"],
    "trials-zero": ["run", NAME, "--trials", "0"],
    "seed-negative": ["run", NAME, "--seed", "-1"],
    "memory-budget-zero": ["run", NAME, "--memory-gb", "0"],
    "memory-budget-not-a-number": ["run", NAME, "--memory-gb", "lots"],
    "unknown-option": ["run", NAME, "--bogus"],
    "missing-experiment": ["run"],
    "no-command": [],
    "unknown-command": ["frobnicate"],
}


@pytest.mark.parametrize("args", BAD_ARGS.values(), ids=BAD_ARGS.keys())
def test_bad_input_exits_2_with_one_line_and_writes_nothing(args, tmp_path, capsys):
    out = tmp_path / "out"
    argv = [*args, "--out", str(out)] if args[:1] == ["run"] and len(args) > 1 else args
    rc = cli.main(argv)
    captured = capsys.readouterr()
    assert rc == 2
    assert_one_error_line(captured.err)
    assert captured.out == ""
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_seeds_zero_is_status_2(tmp_path, capsys):
    assert cli.main(["run", NAME, "--seeds", "0", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert_one_error_line(err)
    assert "--seeds" in err


def test_error_messages_name_the_problem(tmp_path, capsys):
    out = str(tmp_path / "o")
    cli.main(["run", NAME, "--set", "critic.lamda=0.5", "--out", out])
    assert "did you mean 'critic.lambda'" in capsys.readouterr().err
    cli.main(["run", NAME, "--set", "model.neighbours=3000", "--out", out])
    assert "model.neighbours" in capsys.readouterr().err
    cli.main(["run", "no-such-experiment", "--out", out])
    assert "no-such-experiment" in capsys.readouterr().err


def test_out_is_an_existing_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("keep me")
    assert cli.main(["run", NAME, "--seeds", "1", "--trials", "1", "--out", str(f)]) == 2
    assert_one_error_line(capsys.readouterr().err)
    assert f.read_text() == "keep me"


@pytest.mark.parametrize(
    "args",
    [
        ["run", "no-such-experiment"],
        ["run", NAME, "--seeds", "0"],
        ["run", NAME, "--set", "gamma=1"],
    ],
    ids=["unknown-experiment", "seeds-zero", "gamma-one"],
)
def test_console_script_bad_input(args, tmp_path):
    assert vgbp_script(), "the vgbp console script is not installed"
    out = tmp_path / "out"
    proc = subprocess.run(
        [vgbp_script(), *args, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 2
    assert_one_error_line(proc.stderr)
    assert proc.stdout == ""
    assert not out.exists()


RUN_ARGS = ["run", NAME, "--seeds", "2", "--trials", "3", *TINY, "--no-progress"]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "run"
    rc, stdout, stderr = run_main([*RUN_ARGS, "--out", str(out)])
    return out, rc, stdout, stderr


def test_run_succeeds(finished_run):
    out, rc, stdout, stderr = finished_run
    assert rc == 0, stderr
    assert "vgbp: error" not in stderr
    assert str(out) in stdout
    assert sorted(p.name for p in out.iterdir()) == [
        "learning_curve.png",
        "results.nc",
        "summary.json",
    ]


def test_summary_json_has_every_design_key(finished_run):
    out, rc, *_ = finished_run
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    missing = [k for k in SUMMARY_KEYS if k not in summary]
    assert not missing
    assert summary["experiment"] == NAME
    assert summary["env"] == "pendulum"
    assert summary["algorithm"] == "vgbp-lstd"
    assert summary["seeds"] == 2 and summary["trials"] == 3
    assert summary["trial_seconds"] == pytest.approx(3.0)
    for key in ("returns_mean", "returns_min", "returns_max", "ci95_low", "ci95_high"):
        assert len(summary[key]) == 3, key
    mean, lo, hi = (np.array(summary[k]) for k in ("returns_mean", "ci95_low", "ci95_high"))
    assert np.all(np.array(summary["returns_min"]) <= mean + 1e-9)
    assert np.all(mean <= np.array(summary["returns_max"]) + 1e-9)
    assert np.all(lo <= mean) and np.all(mean <= hi)
    # the last 10% of 3 trials is the last trial
    assert summary["final_return_mean"] == pytest.approx(mean[-1])
    assert len(summary["final_return_ci95"]) == 2
    conv = summary["convergence_trial"]
    assert conv is None or (isinstance(conv, int) and 1 <= conv <= 3)
    # R₀: hanging still for 100 steps, 100 * 5 pi^2; the criterion's trial from its definition
    assert summary["passive_return"] == pytest.approx(-500 * np.pi**2, rel=1e-6)
    final, passive = summary["final_return_mean"], summary["passive_return"]
    if final > passive:
        moving = [np.mean(mean[max(0, k - 4) : k + 1]) for k in range(3)]
        band = final - 0.1 * (final - passive)
        staying = [k + 1 for k in range(3) if all(m >= band for m in moving[k:])]
        assert conv == (staying[0] if staying else None)
    else:
        assert conv is None
    strict = summary["convergence_trial_strict"]
    assert strict is None or (isinstance(strict, int) and 1 <= strict <= 3)
    if conv is None:
        assert summary["convergence_interaction_seconds"] is None
    else:
        assert summary["convergence_interaction_seconds"] == pytest.approx(conv * 3.0)
    assert summary["compile_seconds"] > 0 and summary["run_seconds"] > 0
    assert summary["seed_steps_per_second"] > 0
    assert summary["config"]["model.memory"] == 200
    assert summary["config"]["model.neighbours"] == 10
    assert summary["config"]["seeds"] == 2
    assert "jax" in summary["versions"]


def test_results_nc_is_readable_with_seed_and_trial_dims(finished_run):
    out, rc, *_ = finished_run
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    with xr.open_dataset(out / "results.nc") as ds:
        r = ds["returns"]
        assert r.dims == ("seed", "trial")
        assert r.shape == (2, 3)
        np.testing.assert_array_equal(ds["seed"].values, [0, 1])
        values = r.values
    assert np.all(np.isfinite(values))
    assert np.all(values[:, 0] < -3000)
    np.testing.assert_allclose(values.mean(axis=0), summary["returns_mean"], rtol=1e-9)
    np.testing.assert_allclose(values.min(axis=0), summary["returns_min"], rtol=1e-9)


def test_learning_curve_png(finished_run):
    out, rc, *_ = finished_run
    assert rc == 0
    data = (out / "learning_curve.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 1000


def test_rerun_needs_force(finished_run):
    out, rc, *_ = finished_run
    assert rc == 0
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.iterdir()}
    rc, _, stderr = run_main([*RUN_ARGS, "--out", str(out)])
    assert rc == 2
    assert_one_error_line(stderr)
    assert "--force" in stderr
    after = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.iterdir()}
    assert after == before
    # a bad --set with the existing directory changes nothing either
    rc, _, stderr = run_main([*RUN_ARGS, "--set", "gamma=2", "--out", str(out), "--force"])
    assert rc == 2
    assert_one_error_line(stderr)
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.iterdir()} == before
    # with --force it runs again, and gives the same returns
    rc, _, stderr = run_main([*RUN_ARGS, "--out", str(out), "--force"])
    assert rc == 0, stderr
    assert sorted(p.name for p in out.iterdir()) == sorted(before)
    old = json.loads(before["summary.json"][0])
    new = json.loads((out / "summary.json").read_text())
    assert new["returns_mean"] == old["returns_mean"]


@pytest.mark.slow
def test_the_compilation_cache_is_used_unless_disabled(tmp_path):
    """In fresh processes: JAX sets its cache up once per process."""
    import os

    args = [vgbp_script(), *RUN_ARGS, "--trials", "2", "--devices", "1"]
    for flag, cache in (([], tmp_path / "on"), (["--no-cache"], tmp_path / "off")):
        env = {**os.environ, "VGBP_CACHE_DIR": str(cache)}
        out = tmp_path / f"run-{cache.name}"
        proc = subprocess.run([*args, *flag, "--out", str(out)], env=env, capture_output=True)
        assert proc.returncode == 0, proc.stderr
        written = cache.exists() and any(cache.rglob("*"))
        assert written == (not flag)  # the compiled program is kept only with the cache on


def test_the_writers_heavy_imports_wait_for_the_run(tmp_path):
    """xarray, pandas, SciPy and matplotlib (0.5-1 s) are imported while the run computes, not on
    the main thread before it: a fresh process whose run is stubbed out lists what was imported
    when the run was reached."""
    script = f"""
import sys
from vgbp_jax import cli, runner
def run_batch(*args, **kwargs):
    print(sorted(m for m in ("xarray", "pandas", "scipy", "matplotlib") if m in sys.modules))
    raise SystemExit(0)
runner.run_batch = run_batch
cli.main(["run", "pendulum-vgbp-lstd", "--no-progress", "--out", {str(tmp_path / "out")!r}])
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


def test_a_run_with_nan_returns_exits_1_and_writes_nothing(tmp_path, monkeypatch):
    from vgbp_jax import runner

    real_run_batch = runner.run_batch

    def poisoned(*args, **kwargs):
        res, compiled = real_run_batch(*args, **kwargs)
        res.returns = res.returns.copy()
        res.returns[1, 2] = np.nan  # seed 1, trial 3
        return res, compiled

    monkeypatch.setattr(runner, "run_batch", poisoned)
    out = tmp_path / "run"
    rc, _, err = run_main([*RUN_ARGS, "--out", str(out)])
    assert rc == 1
    assert_one_error_line(err)
    assert "seed 1" in err and "trial 3" in err and NAME in err
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.parametrize(
    ("name", "status", "message"),
    [("SIGINT", 130, "interrupted"), ("SIGTERM", 143, "terminated")],
)
def test_a_signal_prints_one_line_and_writes_nothing(tmp_path, name, status, message):
    """Ctrl-C or SIGTERM while the program compiles or runs (the full 20 x 200 run lasts well
    over 5 s): one line, the signal's status, no file in --out, and no waiting for the run."""
    import signal
    import time

    out = tmp_path / "run"
    command = [vgbp_script(), "run", NAME, "--no-progress", "--no-cache", "--out", str(out)]
    # With Ctrl-C's default action, whatever this process inherited: a test run started in the
    # background of a non-interactive shell ignores SIGINT, and so would the command (Python
    # then installs no KeyboardInterrupt handler: it ran to the end, status 0). Reset, then exec
    # (not preexec_fn: forking this multithreaded process may deadlock the child).
    reset = "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
    reset += "os.execv(sys.argv[1], sys.argv[1:])"
    proc = subprocess.Popen(
        [sys.executable, "-c", reset, *command],
        stderr=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    time.sleep(5.0)  # past the imports, inside compilation or the run
    t0 = time.perf_counter()
    proc.send_signal(getattr(signal, name))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == status
    assert err.strip() == f"vgbp: {message}; no results written"
    assert not out.exists() or not any(out.iterdir())
    assert time.perf_counter() - t0 < 20  # leaves without finishing the run


@pytest.mark.parametrize(
    ("error", "status", "message"),
    [(KeyboardInterrupt, 130, "interrupted"), (cli.Terminated, 143, "terminated")],
)
def test_a_signal_during_the_start_up_imports_is_heard_too(monkeypatch, error, status, message):
    """Ctrl-C or SIGTERM while the command still imports JAX (about a second): the same one
    line and status as later on, not a traceback (the handlers once began after the imports)."""

    def interrupted(requested):  # the call just before JAX's import
        raise error

    def leave(text, code):
        raise SystemExit((text, code))

    monkeypatch.setattr(cli, "host_devices", interrupted)
    monkeypatch.setattr(cli, "_leave", leave)
    try:  # caught here, whatever it is: an escaping KeyboardInterrupt would stop pytest itself
        cli.main(["run", NAME, "--no-progress"])
        left = None
    except BaseException as exc:
        left = exc
    assert isinstance(left, SystemExit), repr(left)
    assert left.code == (f"{message}; no results written", status)


def test_greedy_test_is_saved_summarised_and_drawn(finished_run, tmp_path):
    """``--set greedy_test=true``: results.nc holds ``greedy_test_returns`` (seed, trial),
    summary.json its mean and failure fraction per trial (of the same values), and the learning
    curve draws the mean (an extra line); without it (the module's run) none of these."""
    plain = finished_run[0]
    out = tmp_path / "greedy"
    rc, _, stderr = run_main([*RUN_ARGS, "--set", "greedy_test=true", "--out", str(out)])
    assert rc == 0, stderr
    summary = json.loads((out / "summary.json").read_text())
    with xr.open_dataset(out / "results.nc") as ds:
        g = ds["greedy_test_returns"]
        assert g.dims == ("seed", "trial") and g.shape == (2, 3)
        g = g.values
    with xr.open_dataset(plain / "results.nc") as ds:
        assert "greedy_test_returns" not in ds
    assert "greedy_test_mean" not in json.loads((plain / "summary.json").read_text())
    np.testing.assert_allclose(summary["greedy_test_mean"], g.mean(axis=0), rtol=1e-9)
    np.testing.assert_allclose(summary["greedy_test_fail_fraction"], (g < -1600).mean(axis=0))
    assert (out / "learning_curve.png").stat().st_size != (
        plain / "learning_curve.png"
    ).stat().st_size


@pytest.mark.slow
def test_more_seeds_than_the_memory_budget_holds_run_in_chunks_with_the_same_numbers(tmp_path):
    """A budget that holds two runs: five seeds go in three chunks (the last one padded), with
    the progress bar, and every file holds bitwise what one batch of five gives."""
    base = ["run", NAME, "--seeds", "5", "--trials", "2", *TINY, "--set", "micro_batch=2"]
    base += ["--devices", "1"]
    whole, chunked = tmp_path / "whole", tmp_path / "chunked"
    rc, _, err = run_main([*base, "--no-progress", "--out", str(whole)])
    assert rc == 0, err
    rc, _, err = run_main([*base, "--memory-gb", "1e-6", "--out", str(chunked)])
    assert rc == 0, err
    with xr.open_dataset(whole / "results.nc") as a, xr.open_dataset(chunked / "results.nc") as b:
        assert sorted(a.data_vars) == sorted(b.data_vars)
        assert list(b["seed"].values) == [0, 1, 2, 3, 4]
        for name in a.data_vars:
            np.testing.assert_array_equal(a[name].values, b[name].values, err_msg=name)
    one, many = (json.loads((d / "summary.json").read_text()) for d in (whole, chunked))
    timing = {"compile_seconds", "run_seconds", "seed_steps_per_second", "config", "versions"}
    assert {k: v for k, v in one.items() if k not in timing} == {
        k: v for k, v in many.items() if k not in timing
    }


def test_a_forced_rerun_that_fails_to_write_leaves_no_stale_summary(finished_run, tmp_path):
    """summary.json marks a whole run: a --force rerun removes the old one before it writes, so
    a write that fails (here learning_curve.png is a folder) cannot leave it beside new files."""
    out = tmp_path / "rerun"
    shutil.copytree(finished_run[0], out)
    (out / "learning_curve.png").unlink()
    (out / "learning_curve.png").mkdir()
    rc, _, err = run_main([*RUN_ARGS, "--seed", "40", "--out", str(out), "--force"])
    assert rc == 1
    assert_one_error_line(err)
    assert "learning_curve.png" in err
    assert not (out / "summary.json").exists()
