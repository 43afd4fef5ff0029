"""rejax's SAC, TD3 and PPO as experiments of ``vgbp run`` (vgbp_jax.deeprl): what they record
(the learning trial's return, the greedy policy's), their settings and bad input, a seed's numbers
alone and in a batch, and the files they write."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

if not os.environ.get("CI"):  # CI installs the extra: there a missing rejax is a failure
    pytest.importorskip("rejax", reason="needs the extra: pip install 'vgbp-jax[baselines]'")
import rejax
from clihelp import WITHOUT_EXTRA, run_main

from vgbp_jax import config, deeprl, results
from vgbp_jax.envs import gymnax as gx

pytestmark = pytest.mark.slow  # integration: run by .ci/run and `pytest -m slow`, not by default

TINY = {"seeds": 2, "trials": 3, "rejax.fill_buffer": 50, "rejax.batch_size": 16}


def tiny(name="pendulum-sac", **overrides):
    extra = {k: v for k, v in TINY.items() if "fill" not in k or "ppo" not in name}
    if "ppo" in name:
        extra.pop("rejax.batch_size")
    return config.load(name, {**extra, **overrides})


def test_return_recorder_keeps_the_last_trials_return():
    env, p = gx.make("pendulum")
    rec = deeprl.ReturnRecorder(env)
    _, state = rec.reset(jax.random.key(0), p)
    assert np.isnan(float(state.last))
    step, total = jax.jit(rec.step), 0.0
    for i in range(p.max_steps_in_episode + 1):
        _, state, r, done, _ = step(jax.random.key(i), state, jnp.full((1,), 0.3), p)
        total += float(r) if i < p.max_steps_in_episode else 0.0
        assert bool(done) == (i == p.max_steps_in_episode - 1)
    np.testing.assert_allclose(float(state.last), total, rtol=1e-5)
    assert float(state.running) == float(r)  # the next trial's first reward


def test_passive_returns_of_every_system():
    """The zero action from the greedy test's starts: the pendulum hanging still (100 * 5 pi^2),
    and on gymnax's Pendulum-v1 the mean over its fixed random starts, the same every time."""
    env, p = deeprl.make_env("pendulum")
    zero = deeprl.mean_return(env, p, deeprl.zero_action(env, p))
    np.testing.assert_allclose(float(zero), -100 * 5 * np.pi**2, rtol=1e-5)
    env, p = deeprl.make_env("gymnax-pendulum")
    first = deeprl.mean_return(env, p, deeprl.zero_action(env, p), 7)
    again = deeprl.mean_return(env, p, deeprl.zero_action(env, p), 7)
    assert float(first) == float(again) and -16.3 * 200 < float(first) < 0


def test_gymnax_starts_are_fixed_random_states_within_gymnax_reset_range():
    env, p = deeprl.make_env("gymnax-pendulum")
    obs, states = deeprl.start_states(env, p, 50)
    assert obs.shape == (50, 3)
    assert np.all(np.abs(states.theta) <= np.pi) and np.all(np.abs(states.theta_dot) <= 1)
    assert len(np.unique(np.asarray(states.theta))) == 50
    again = deeprl.start_states(env, p, 50)[1]
    np.testing.assert_array_equal(states.theta, again.theta)


@pytest.mark.parametrize("cls", [rejax.SAC, rejax.PPO])
def test_greedy_action_is_the_policys_mean(cls):
    """The greedy action comes from the policy's layers (public names: ``features``,
    ``action_mean``); it equals the mean of rejax's own action distribution (squashed and
    scaled for SAC, clipped for PPO)."""
    env, p = gx.make("pendulum")
    algo = cls.create(env=env, env_params=p)
    ts = algo.init_state(jax.random.key(0))
    obs = jax.random.normal(jax.random.key(1), (5, 3))
    ours = jax.vmap(lambda o: deeprl.greedy_action(algo, ts, o))(obs)
    loc = algo.actor.apply(ts.actor_ts.params, obs, method="_action_dist").loc
    if cls is rejax.SAC:
        loc = algo.actor.action_loc + jnp.tanh(loc) * algo.actor.action_scale
    np.testing.assert_allclose(ours, jnp.clip(loc, -1, 1), rtol=1e-6)
    assert np.all(np.abs(ours) <= 1)


def test_settings_are_rejax_fields_with_rejax_defaults():
    sch = deeprl.schema("rejax-sac")
    assert sch["rejax.learning_rate"].default == rejax.SAC.learning_rate
    assert not sch["rejax.learning_rate"].static  # a pytree field: vmappable
    assert sch["rejax.batch_size"].static and sch["rejax.num_epochs"].static
    assert "rejax.clip_eps" not in sch and "rejax.clip_eps" in deeprl.schema("rejax-ppo")
    cfg = config.load("pendulum-ppo")
    assert cfg["rejax.num_steps"] == 100 and cfg["gamma"] == 0.97


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--set", "rejax.foo=1"], "unknown key 'rejax.foo'"),
        (["--set", "rejax.learning_rate=-1"], "rejax.learning_rate"),
        (["--set", "rejax.hidden_layer_sizes=[]"], "at least one layer"),
        (["--set", "env.name=cartpole"], "env.name"),
        (["--x64"], "float32"),
        (["--devices", "2"], "devices"),
        (["--set", "critic.lambda=0.5"], "unknown key 'critic.lambda'"),
    ],
)
def test_bad_input_is_one_line_and_status_2(tmp_path, argv, words):
    out = tmp_path / "x"
    rc, _, stderr = run_main(["run", "pendulum-sac", "--out", str(out), *argv])
    assert rc == 2 and words in stderr and stderr.count("\n") == 1, stderr
    assert not out.exists()


def test_ppo_rollouts_must_end_with_the_trials(tmp_path):
    rc, _, err = run_main(["run", "pendulum-ppo", "--set", "rejax.num_steps=30"])
    assert rc == 2 and "must divide the episode of 100 steps" in err
    rc, _, err = run_main(["run", "pendulum-ppo", "--set", "rejax.num_minibatches=3"])
    assert rc == 2 and "num_minibatches" in err


def test_without_the_extra_says_what_to_install():
    script = WITHOUT_EXTRA + "from vgbp_jax import cli; sys.exit(cli.main(['run', 'pendulum-sac']))"
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and "pip install 'vgbp-jax[baselines]'" in proc.stderr


def test_a_seed_is_the_same_alone_and_beside_other_seeds_and_points():
    """Two learning rates (a traced setting) x two seeds in one program; seed 1 at the second
    rate alone gives the same numbers, bit for bit (fixed micro-batches, the last one padded)."""
    cfg = tiny(trials=4)
    other = {**cfg, "rejax.learning_rate": 1e-3}
    both = deeprl.train([cfg, other])
    alone = deeprl.train([{**other, "seeds": 1, "seed": 1}])
    for key in ("returns", "greedy"):
        assert both[key].shape == (2, 2, 4)
        np.testing.assert_array_equal(alone[key][0, 0], both[key][1, 1])
    assert not np.allclose(both["greedy"][0], both["greedy"][1])  # the rate matters


@pytest.mark.parametrize("name", ["pendulum-td3", "pendulum-ppo"])
def test_every_method_runs(name):
    res = deeprl.train([tiny(name)])
    assert res["returns"].shape == res["greedy"].shape == (1, 2, 3)
    assert np.all(np.isfinite(res["returns"])) and np.all(res["returns"] < 0)


def test_vgbp_run_writes_the_files_of_every_run_and_vgbp_plot_draws_them(tmp_path):
    out = tmp_path / "sac"
    sets = [x for k, v in TINY.items() if k.startswith("rejax.") for x in ("--set", f"{k}={v}")]
    argv = ["run", "pendulum-sac", "--seeds", "2", "--trials", "3", "--out", str(out), *sets]
    rc, _, stderr = run_main([*argv, "--no-progress"])
    assert rc == 0, stderr
    summary = results.load_summary(out)
    assert set(results.SUMMARY_KEYS) <= set(summary)
    assert summary["algorithm"] == "rejax-sac" and summary["trials"] == 3
    assert summary["trial_seconds"] == 3.0 and len(summary["greedy_test_mean"]) == 3
    assert summary["versions"]["rejax"] == "0.1.3"
    np.testing.assert_allclose(summary["passive_return"], -4934.8, atol=0.1)
    ds = results.open_results(out)
    assert ds.returns.shape == ds.greedy_test_returns.shape == (2, 3)
    assert ds.greedy_return.dims == ("seed", "start") and ds.greedy_return.shape == (2, 1)
    final = ds.greedy_return.mean("start")
    np.testing.assert_allclose(final, ds.greedy_test_returns[:, -1], rtol=1e-6)
    np.testing.assert_allclose(summary["final_greedy_return_mean"], final.mean(), rtol=1e-6)
    assert json.loads(ds.attrs["config"])["rejax.batch_size"] == 16
    assert (out / "learning_curve.png").stat().st_size > 0
    rc, _, err = run_main(argv)  # no overwrite without --force
    assert rc == 2 and "--force" in err
    rc, _, err = run_main(["plot", str(out), "--out", str(tmp_path / "cmp.png")])
    assert rc == 0, err


def test_vgbp_sweep_of_a_rejax_method_says_where_its_sweeps_run(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text(
        '[sweep]\nexperiment = "pendulum-sac"\n[sweep.axes]\n"rejax.learning_rate" = [1e-3, 3e-3]\n'
    )
    rc, _, err = run_main(["sweep", str(spec), "--out", str(tmp_path / "out")])
    assert rc == 2 and "benchmarks/deeprl_sweep.py" in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()
