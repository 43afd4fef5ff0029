"""gymnax's own Pendulum-v1 as the engine's environment gymnax-pendulum (envs/from_gymnax.py):
its transitions, rewards and starts are gymnax's, bit for bit; its random starts are the same for
a seed alone and in a batch; the evaluation's starts are a fixed set; without the extra the
configuration refuses it in one line; the shipped experiment runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from clihelp import run_main

from vgbp_jax import config, envs, loop, runner
from vgbp_jax.envs.base import wrap_angle

# CI installs the extra, so there a missing gymnax is a failure, not a skip
if not os.environ.get("CI"):
    pytest.importorskip("gymnax", reason="needs the extra: pip install 'vgbp-jax[baselines]'")
import gymnax

NAME = "gymnax-pendulum-vgbp-lstd"
# a small agent: these tests check the environment and the keys, not learning
SMALL = {
    "model.memory": 100,
    "model.neighbours": 5,
    "critic.rbf.counts": [5, 5],
    "env.steps": 20,
    "greedy_test": True,
}


def adapter_and_gymnax():
    env, params = envs.make("gymnax-pendulum")
    genv, gparams = gymnax.make("Pendulum-v1")
    return env, params, genv, gparams


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_transitions_rewards_and_starts_are_gymnaxs_bitwise(seed):
    """From gymnax's reset with the same key, 200 steps of random torques (within and beyond
    +-2 N m, so gymnax clips half of them): the same states, rewards and done, step by step."""
    env, params, genv, gparams = adapter_and_gymnax()
    key = jax.random.key(seed)
    s, state = env.reset(key, params, 7)
    _, ref = genv.reset_env(key, gparams)
    step, gstep = jax.jit(env.step), jax.jit(genv.step_env)
    torques = jax.random.uniform(jax.random.key(100 + seed), (params.steps, 1), minval=-4, maxval=4)
    for k, u in enumerate(torques):
        for got, want in ((state.inner.theta, ref.theta), (state.inner.theta_dot, ref.theta_dot)):
            assert np.asarray(got).tobytes() == np.asarray(want).tobytes(), k
        # what the agents see: gymnax's speed, and its angle wrapped (rounded as jit fuses it)
        assert float(s[1]) == float(ref.theta_dot) and -np.pi <= float(s[0]) < np.pi
        np.testing.assert_allclose(s[0], wrap_angle(ref.theta), rtol=0, atol=1e-6)
        assert int(state.t) == int(ref.time) == k
        s, state, r, done, info = step(key, state, u, params)
        _, ref, r_ref, done_ref, _ = gstep(key, ref, u, gparams)
        assert np.asarray(r).tobytes() == np.asarray(r_ref).tobytes(), k
        assert bool(done) == bool(done_ref) == (k == params.steps - 1)
        assert not bool(info["terminal"])  # a time limit only
    assert np.all(np.abs(s) <= np.array([np.pi, params.max_speed]))


def test_known_reward_and_dynamics_agree_with_gymnaxs_step():
    """The reward the agents plan with is gymnax's up to float rounding of the wrapped angle
    (theta far outside [-pi, pi) included); the one-step map from a start is gymnax's step."""
    env, params, genv, gparams = adapter_and_gymnax()
    keys = jax.random.split(jax.random.key(5), 3)
    theta = jax.random.uniform(keys[0], (64,), minval=-20.0, maxval=20.0)
    speed = jax.random.uniform(keys[1], (64,), minval=-8.0, maxval=8.0)
    torque = jax.random.uniform(keys[2], (64, 1), minval=-3.0, maxval=3.0)
    gstate = genv.reset_env(jax.random.key(0), gparams)[1]
    for th, w, u in zip(theta, speed, torque, strict=True):
        g = gstate.replace(theta=th, theta_dot=w)
        r_ref = genv.step_env(jax.random.key(0), g, u, gparams)[2]
        s = jnp.stack([wrap_angle(th), w])
        np.testing.assert_allclose(env.reward(s, u, params), r_ref, rtol=1e-5, atol=1e-5)
    for i in range(5):
        s, state = env.reset(jax.random.key(i), params)
        u = torque[i]
        stepped = env.step(None, state, u, params)[0]
        np.testing.assert_array_equal(env.dynamics(s, u, params), stepped)


def test_random_starts_are_per_seed_and_the_same_alone_and_in_a_batch():
    """Without exploration a fresh agent's first trial differs between seeds only by its start:
    every seed's first return differs (the starts are random), and seed 1 run alone (padded with
    copies of itself, so that one program serves both) gives its row of the batch, learning and
    greedy tests alike (its starts come from its own keys)."""
    settings = {**SMALL, "trials": 3, "devices": 1, "seeds": 3, "micro_batch": 1}
    cfg = config.load(NAME, {**settings, "explore.sigma": 0.0})
    prog = runner.build(config.static_settings(cfg))
    hp = runner.batch_hp(cfg, 3)
    batch, compiled = runner.run_batch(prog, np.arange(3), hp)
    one = jax.tree.map(lambda x: x[1:2], hp)
    alone, _ = runner.run_batch(
        prog, np.array([1]), one, compiled=compiled, layout=runner.Layout.one_chunk(prog, 3)
    )
    assert len(set(batch.returns[:, 0].tolist())) == 3
    assert batch.returns[1].tobytes() == alone.returns[0].tobytes()
    assert batch.greedy_returns[1].tobytes() == alone.greedy_returns[0].tobytes()


def test_without_the_extra_the_environment_is_refused_in_one_line(tmp_path):
    """gymnax unimportable: the core package and the paper's experiments still load, and
    choosing gymnax-pendulum is status 2 with one line that names the install command."""
    script = f"""
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("gymnax", "flax", "rejax"):
            raise ImportError(f"No module named {{name!r}}")
sys.meta_path.insert(0, Block())
from vgbp_jax import cli, config
config.load("pendulum-vgbp-lstd")
sys.exit(cli.main(["run", "{NAME}", "--out", {str(tmp_path / "out")!r}]))
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and "pip install 'vgbp-jax[baselines]'" in lines[0], proc.stderr
    assert "gymnax-pendulum" in lines[0] and not (tmp_path / "out").exists()


def test_an_exact_model_is_refused():
    with pytest.raises(config.ConfigError, match=r"model\.kind"):
        config.load(NAME, {"model.kind": "exact"})


@pytest.mark.slow
def test_the_shipped_experiment_runs_and_records_the_greedy_return_over_random_starts(tmp_path):
    """The TOML as shipped, 2 seeds x 3 trials: the final policies are evaluated from the fixed
    set of 100 random starts (gymnax's reset with loop.start_keys, the same for both seeds),
    the summary's final greedy return is their mean, and the passive return is gymnax's own
    zero-torque return from those starts."""
    out = tmp_path / "run"
    rc, _, err = run_main(["run", NAME, "--seeds", "2", "--trials", "3", "--out", str(out)])
    assert rc == 0, err
    summary = json.loads((out / "summary.json").read_text())
    from vgbp_jax import results

    ds = results.open_results(out)
    assert ds.greedy_return.shape == (2, 100) and summary["final_greedy_starts"] == 100
    assert len(summary["greedy_test_mean"]) == 3
    assert summary["config"]["env.name"] == "gymnax-pendulum"
    np.testing.assert_allclose(
        summary["final_greedy_return_mean"], float(ds.greedy_return.mean()), rtol=1e-12
    )

    genv, gparams = gymnax.make("Pendulum-v1")
    keys = loop.start_keys(100)
    _, starts = jax.vmap(genv.reset_env, in_axes=(0, None))(keys, gparams)
    first = np.stack([np.asarray(wrap_angle(starts.theta)), np.asarray(starts.theta_dot)], -1)
    for seed in range(2):
        np.testing.assert_array_equal(ds.greedy_states.values[seed, :, 0, :], first)

    def zero_torque_return(state):
        def step(state, _):
            _, state, r, _, _ = genv.step_env(None, state, jnp.zeros(1), gparams)
            return state, r

        return jnp.sum(jax.lax.scan(step, state, None, length=gparams.max_steps_in_episode)[1])

    passive = jax.jit(jax.vmap(zero_torque_return))(starts)
    np.testing.assert_allclose(summary["passive_return"], float(jnp.mean(passive)), rtol=1e-5)
