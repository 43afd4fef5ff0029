"""No setting hangs, explodes or gives a silent NaN: a diverged agent state is reported (status 1,
nothing written), and settings that would hang XLA:CPU, pad the runs without bound, exhaust the
memory or overflow float32 are refused (status 2, one line, before anything is compiled)."""

from __future__ import annotations

import os
import subprocess

import jax.numpy as jnp
import numpy as np
import pytest
from clihelp import run_main, vgbp_script

from vgbp_jax import agents, cli, config, executables, runner

TINY = ["--seeds", "2", "--trials", "3", "--no-progress"]
# Sarsa's critic diverges under rewards of 1e33: theta overflows to inf and then NaN while the
# returns (sums of finite rewards, the greedy actions still chosen) stay finite (seed 1 after
# trial 2, seed 0 after trial 6).
DIVERGING = ["--set", "env.q=[1e33, 0]", "--set", "critic.alpha=2", "--set", "critic.lambda=1"]
DIVERGING += ["--set", "gamma=0.999"]


def one_error_line(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("vgbp: error: "), err
    return lines[0]


def nothing_in(folder) -> bool:
    return not folder.exists() or not any(folder.iterdir())


# --- a non-finite agent state ---------------------------------------------------------------


def test_first_nonfinite_names_the_first_bad_part_of_each_run():
    state = {"a": jnp.zeros((3, 2, 2)), "b": jnp.zeros((3, 4)), "count": jnp.zeros(3, jnp.int32)}
    state["a"] = state["a"].at[2, 1, 0].set(jnp.inf)
    state["b"] = state["b"].at[1, 3].set(jnp.nan).at[2, 0].set(jnp.nan)
    assert runner.first_nonfinite(state).tolist() == [-1, 1, 0]  # integer leaves skipped


def test_the_parts_are_named_by_their_path_in_the_agent_state():
    cfg = config.load("pendulum-vgbp-lstd", {"devices": 1})
    parts = runner.state_parts(cfg)
    assert parts[0] == "critic.matrix" and "model.x" in parts and "last_action" in parts


def test_a_critic_that_diverges_with_finite_returns_is_reported(tmp_path):
    """A real setting, in a fresh process: status 1, one line naming seed, trial and part."""
    out = tmp_path / "run"
    args = [vgbp_script(), "run", "pendulum-sarsa", *TINY, *DIVERGING, "--out", str(out)]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1, proc.stderr
    line = one_error_line(proc.stderr)
    assert "non-finite agent state (theta) at seed 1, trial 2" in line, line
    assert "return" not in line.split("at seed")[0]  # the returns were finite
    assert nothing_in(out)


def _poison_sarsa(monkeypatch, after_trial: int, when=None):
    """Sarsa whose critic weights turn NaN once ``after_trial`` trials are done (and ``when(hp)``),
    its returns unchanged (the actions come from the exploration draws and the argmax)."""
    real = agents.BUILDERS["sarsa"]

    def make(static, env):
        agent = real(static, env)

        def end_of_trial(state, traj, hp):
            state = agent.end_of_trial(state, traj, hp)
            bad = state.trial >= after_trial
            if when is not None:
                bad = bad & when(hp)
            return state._replace(theta=jnp.where(bad, jnp.nan, state.theta))

        return agent._replace(end_of_trial=end_of_trial)

    monkeypatch.setitem(agents.BUILDERS, "sarsa", make)
    # the patched program must neither come from nor go into the store of compiled programs
    monkeypatch.setattr(executables, "_root", None)


def test_run_with_a_nan_critic_exits_1_naming_the_first_trial(tmp_path, monkeypatch):
    _poison_sarsa(monkeypatch, after_trial=2)
    out = tmp_path / "run"
    rc, _, err = run_main(["run", "pendulum-sarsa", *TINY, "--no-cache", "--out", str(out)])
    assert rc == 1
    line = one_error_line(err)
    assert "pendulum-sarsa: non-finite agent state (theta) at seed 0, trial 2;" in line, line
    assert "no results written" in line
    assert nothing_in(out)


def test_the_check_holds_with_progress_chunks_too(tmp_path, monkeypatch):
    """With the progress bar the trials run in chunks (another program): the same report."""
    _poison_sarsa(monkeypatch, after_trial=3)
    out = tmp_path / "run"
    argv = ["run", "pendulum-sarsa", "--seeds", "2", "--trials", "3", "--no-cache"]
    rc, _, err = run_main([*argv, "--out", str(out)])
    assert rc == 1
    assert "non-finite agent state (theta) at seed 0, trial 3;" in err.splitlines()[-1], err
    assert nothing_in(out)


def test_sweep_with_a_nan_critic_names_the_point_and_says_so_again_on_resume(tmp_path, monkeypatch):
    """Only the point with the larger learning rate diverges; a rerun reuses the chunks (their
    flags are saved with their returns) and reports the same, writing no index either time."""
    _poison_sarsa(monkeypatch, after_trial=2, when=lambda hp: hp["critic"]["alpha"] > 0.3)
    sweep = tmp_path / "poisoned.toml"
    sweep.write_text(
        '[sweep]\nexperiment = "pendulum-sarsa"\nseeds = 2\n[sweep.set]\ntrials = 3\n'
        '[sweep.axes]\n"critic.alpha" = [0.2, 0.4]\n'
    )
    out = tmp_path / "sweep"
    for _ in range(2):
        rc, _, err = run_main(
            ["sweep", str(sweep), "--no-progress", "--no-cache", "--out", str(out)]
        )
        assert rc == 1
        line = one_error_line(err)
        assert "non-finite agent state (theta) at point 1, seed 0, trial 2;" in line, line
        assert not (out / "index.json").exists()


# --- settings that hung or exploded ------------------------------------------------------------


@pytest.mark.parametrize(
    "extra, message",
    [
        # 50 runs at once per device: jaxlib cuts their 20 x 20 inverses into tasks and hangs
        (["--devices", "2", "--seeds", "100", "--set", "micro_batch=0"], "more than 25 hang"),
        (["--devices", "2", "--set", "micro_batch=26"], "more than 25 hang"),
        (["--devices", "99"], "devices: 99 requested but only"),
        (["--set", "devices=99"], "devices: 99 requested but only"),
        (["--set", "micro_batch=1000000"], "more than this machine's"),  # 1e6 padded runs
        (
            ["--set", "micro_batch=10000", "--set", "model.memory=10000000"],
            "more than this machine",
        ),
        (["--set", "env.q=[1e300, 0.1]"], "env.q: 1e+300 is outside the range of float32"),
        (["--set", "explore.sigma=1e-50"], "explore.sigma: 1e-50 is outside the range of float32"),
        (["--set", "critic.a0=1e39"], "critic.a0"),
    ],
)
def test_settings_that_would_hang_or_explode_are_refused(tmp_path, extra, message):
    out = tmp_path / "run"
    args = [vgbp_script(), "run", "pendulum-vgbp-lstd", *TINY, *extra, "--out", str(out)]
    # a refusal comes before JAX compiles anything: well within the import time of a run
    proc = subprocess.run(args, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert message in one_error_line(proc.stderr)
    assert nothing_in(out)


def test_float64_accepts_what_float32_cannot_hold():
    cfg = config.load("pendulum-vgbp-lstd", {"env.q": [1e300, 0.1], "devices": 1})
    with pytest.raises(config.ConfigError, match="float32"):
        config.check_representable(cfg, np.float32)
    config.check_representable(cfg, np.float64)


def test_a_sweep_point_outside_float32_is_refused_before_the_folder_is_made(tmp_path):
    sweep = tmp_path / "huge.toml"
    sweep.write_text(
        '[sweep]\nexperiment = "pendulum-sarsa"\nseeds = 2\n[sweep.set]\ntrials = 3\n'
        '[sweep.axes]\n"env.q" = [[5.0, 0.1], [1e300, 0.1]]\n'
    )
    out = tmp_path / "sweep"
    rc, _, err = run_main(["sweep", str(sweep), "--no-progress", "--out", str(out)])
    assert rc == 2
    assert "sweep point 1: env.q: 1e+300 is outside the range of float32" in one_error_line(err)
    assert not out.exists()


def test_the_lapack_limit_follows_jaxlibs_task_rule():
    """25 of the 20 x 20 inverses are 200,000 flops, which jaxlib still runs in one piece; the
    per-trial 400 x 400 solve is cut at any batch above one; the LLR agents have no LAPACK call."""
    load = config.load
    assert config.lapack_batch_limit(load("pendulum-vgbp-lstd")) == 25
    assert config.lapack_batch_limit(load("pendulum-mlac-lstd")) == 25
    assert config.lapack_batch_limit(load("pendulum-vgbp-lstd", {"critic.solver": "solve"})) == 1
    for name in ("pendulum-vgbp-llr", "pendulum-mlac", "pendulum-sarsa"):
        assert config.lapack_batch_limit(load(name)) is None
    load("pendulum-vgbp-lstd", {"devices": 2, "micro_batch": 25})
    load("pendulum-mlac", {"devices": 2, "micro_batch": 0, "seeds": 1000})
    with pytest.raises(config.ConfigError, match="micro_batch=0 computes 50 runs"):
        load("pendulum-vgbp-lstd", {"devices": 2, "micro_batch": 0, "seeds": 100})


def test_auto_devices_fall_back_to_one_where_several_would_hang():
    if runner.available_devices() < 2:
        pytest.skip("needs two devices")
    auto = {"devices": 0, "micro_batch": 0}
    assert runner.resolve_devices(config.load("pendulum-vgbp-lstd", {**auto, "seeds": 50})) == 2
    assert runner.resolve_devices(config.load("pendulum-vgbp-lstd", {**auto, "seeds": 51})) == 1
    assert runner.resolve_devices(config.load("pendulum-mlac", {**auto, "seeds": 100})) == 2
    # a sweep passes all of a program's runs: 3 points x 20 seeds at once per device hang too
    sweep_cfg = {**config.load("pendulum-vgbp-lstd", auto), "seeds": 60}
    assert runner.resolve_devices(sweep_cfg) == 1


def test_host_devices_are_at_most_one_per_core(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    cli.host_devices(99)
    cores = os.cpu_count() or 1
    flags = os.environ["XLA_FLAGS"]
    assert ("--xla_force_host_platform_device_count" in flags) == (cores > 1)
    if cores > 1:
        assert flags.endswith(f"--xla_force_host_platform_device_count={cores}")


@pytest.mark.slow
@pytest.mark.parametrize(
    "extra", [["--devices", "2", "--set", "micro_batch=25"], ["--seeds", "100"]]
)
@pytest.mark.slow
def test_the_found_hang_and_the_largest_batch_allowed_on_two_devices_finish(tmp_path, extra):
    """The found hang: 100 seeds with micro-batches off (now one device), and the largest batch
    still allowed on two devices (25 runs at once each): both finish in a fresh process."""
    if (os.cpu_count() or 1) < 2:
        pytest.skip("needs two cores")
    args = [vgbp_script(), "run", "pendulum-vgbp-lstd", "--seeds", "50", "--trials", "2"]
    args += ["--set", "micro_batch=0", "--no-progress", "--out", str(tmp_path / "run"), *extra]
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # the CLI's own host devices
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "run" / "summary.json").exists()


def test_a_sweep_whose_program_would_hang_on_two_devices_is_refused_before_the_folder(tmp_path):
    """Each point alone computes 10 runs at once per device; the program of all three, 30."""
    if runner.available_devices() < 2:
        pytest.skip("needs two devices")
    sweep = tmp_path / "together.toml"
    sweep.write_text(
        '[sweep]\nexperiment = "pendulum-vgbp-lstd"\nseeds = 20\n'
        "[sweep.set]\ntrials = 3\nmicro_batch = 0\n"
        '[sweep.axes]\n"critic.lambda" = [0.1, 0.2, 0.3]\n'
    )
    out = tmp_path / "sweep"
    argv = ["sweep", str(sweep), "--devices", "2", "--no-progress", "--out", str(out)]
    rc, _, err = run_main(argv)
    assert rc == 2
    assert "micro_batch=0 computes 30 runs at once per device" in one_error_line(err)
    assert not out.exists()
