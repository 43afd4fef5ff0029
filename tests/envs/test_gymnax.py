"""The gymnax interface against the engine's own step (bit for bit), its observation and action
scaling, automatic reset and episode length; the core package without the extra; rejax's own SAC,
TD3 and PPO (the library's ``create`` and ``train``, nothing of ours) training on both systems
with a tiny budget."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from clihelp import WITHOUT_EXTRA

from vgbp_jax import envs

# CI installs the extra, so there a missing gymnax is a failure, not a skip
if not os.environ.get("CI"):
    pytest.importorskip("gymnax", reason="needs the extra: pip install 'vgbp-jax[baselines]'")
from vgbp_jax.envs import gymnax

NAMES = ("pendulum", "manipulator")


def engine_rollout(name, actions):
    """The engine's step on a_max * clip(action), from the engine's first start state."""
    engine, p = envs.make(name)
    step = jax.jit(engine.step)
    _, state = engine.reset(jax.random.key(0), p, 0)
    out = []
    for a in actions:
        u = p.a_max * jnp.clip(a, -1.0, 1.0)
        _, state, r, done, _ = step(jax.random.key(0), state, u, p)
        out.append((state.s, state.t, r, done))
        if done:
            break
    return out


def interface_rollout(name, actions):
    env, p = gymnax.make(name)
    step = jax.jit(env.step_env)
    _, state = env.reset_env(jax.random.key(0), p)
    state = dataclasses.replace(state, s=engine_start(name))
    out = []
    for a in actions:
        obs, state, r, done, _ = step(jax.random.key(0), state, a, p)
        np.testing.assert_array_equal(obs, env.get_obs(state, p))
        out.append((state.s, state.time, r, done))
        if done:
            break
    return out


def engine_start(name):
    engine, p = envs.make(name)
    return engine.reset(jax.random.key(0), p, 0)[0]


def actions(name, n, scale, seed=0):
    dim = envs.REGISTRY[name].action_dim
    return scale * jax.random.uniform(jax.random.key(seed), (n, dim), minval=-1.0, maxval=1.0)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("scale", [0.6, 1.5])  # within the box, and clipped to it half the time
def test_transitions_equal_the_engines_bitwise(name, scale):
    steps = envs.make(name)[1].steps
    a = actions(name, steps, scale)
    ref, got = engine_rollout(name, a), interface_rollout(name, a)
    assert len(got) == len(ref) > 1
    for (s, t, r, d), (s2, t2, r2, d2) in zip(ref, got, strict=True):
        np.testing.assert_array_equal(s2, s)
        assert (int(t2), float(r2), bool(d2)) == (int(t), float(r), bool(d))


def test_manipulator_leaving_the_range_is_terminal_with_the_penalty():
    """Full torque on both joints from the corner [1, 0, 1, 0] leaves the range: -4e4 and done
    well before the time limit, as in the engine."""
    a = jnp.ones((200, 2))
    ref, got = engine_rollout("manipulator", a), interface_rollout("manipulator", a)
    assert len(got) == len(ref) < 200
    assert float(got[-1][2]) == -4.0e4 and bool(got[-1][3])
    np.testing.assert_array_equal(got[-1][0], ref[-1][0])


def test_pendulum_observation_and_action_scaling():
    env, p = gymnax.make("pendulum")
    state = gymnax.EnvState(time=jnp.int32(3), s=jnp.array([0.5, -7.0]))
    np.testing.assert_allclose(env.get_obs(state, p), [np.cos(0.5), np.sin(0.5), -0.7], rtol=1e-6)
    engine = envs.Pendulum()
    ref = engine.step(None, envs.EnvState(s=state.s, t=state.time), jnp.array([3.0]), p.physics)
    for a in (1.0, 2.5):  # full scale, and beyond it: clipped to +3 V
        got = env.step_env(None, state, jnp.array([a]), p)
        np.testing.assert_array_equal(got[1].s, ref[1].s)
        assert float(got[2]) == float(ref[2])
    box = env.action_space(p)
    assert (box.low, box.high, box.shape) == (-1.0, 1.0, (1,))
    assert env.observation_space(p).shape == (3,)


@pytest.mark.parametrize("name", NAMES)
def test_episode_length_and_automatic_reset(name):
    """After exactly max_steps_in_episode steps (with a gentle action that stays inside the
    manipulator's range) ``done`` is true and the episode restarts from a start state."""
    env, p = gymnax.make(name)
    assert p.max_steps_in_episode == envs.make(name)[1].steps
    step = jax.jit(env.step)
    key = jax.random.key(1)
    obs, state = env.reset(key, p)
    engine, ep = envs.make(name)
    starts = [np.asarray(engine.reset(key, ep, k)[0]) for k in range(4)]
    dones = []
    for i in range(p.max_steps_in_episode + 3):
        key, k = jax.random.split(key)
        obs, state, r, done, info = step(k, state, jnp.zeros(env.action_space(p).shape), p)
        dones.append(bool(done))
        assert np.isfinite(float(r))
        if i == p.max_steps_in_episode - 1:
            assert int(state.time) == 0
            assert any(np.array_equal(state.s, s0) for s0 in starts)
            np.testing.assert_array_equal(obs, env.get_obs(state, p))
            assert float(info["discount"]) == 0.0 and not bool(info["terminal"])
    assert [i for i, d in enumerate(dones) if d] == [p.max_steps_in_episode - 1]


def test_manipulator_starts_from_every_corner():
    env, p = gymnax.make("manipulator")
    starts = jax.vmap(lambda k: env.reset(k, p)[1].s)(jax.random.split(jax.random.key(0), 64))
    corners = np.reshape(p.physics.s0, (4, 4))
    found = {next(i for i, c in enumerate(corners) if np.array_equal(s, c)) for s in starts}
    assert found == {0, 1, 2, 3}


def test_make_keeps_the_episode_length_and_the_trial_length_together():
    _, p = gymnax.make("pendulum", steps=50)
    assert p.max_steps_in_episode == p.physics.steps == 50
    with pytest.raises(ValueError, match="max_steps_in_episode"):
        p.replace(max_steps_in_episode=60)
    for name in ("cartpole", "gymnax-pendulum"):  # the latter is gymnax's own, not ours
        with pytest.raises(ValueError, match="unknown environment"):
            gymnax.make(name)
    assert jax.jit(lambda q: q)(p).max_steps_in_episode == 50  # static: survives tracing


def test_core_imports_without_the_extra():
    """With gymnax, flax and rejax unimportable the core package and its command line import, and
    the interface says in one line what to install."""
    script = (
        WITHOUT_EXTRA
        + """
import vgbp_jax, vgbp_jax.envs, vgbp_jax.cli
try:
    from vgbp_jax.envs import gymnax
except ImportError as e:
    print(e)
"""
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "pip install 'vgbp-jax[baselines]'" in proc.stdout
    assert len(proc.stdout.strip().splitlines()) == 1


def train(algo_name, name, **settings):
    """rejax's own algorithm on the interface, a tiny budget; the evaluations' returns."""
    import rejax

    env, p = gymnax.make(name)
    algo = getattr(rejax, algo_name).create(env=env, env_params=p, **settings)
    _, (lengths, returns) = jax.jit(algo.train)(jax.random.key(0))
    return env, p, np.asarray(lengths), np.asarray(returns)


BUDGET = dict(total_timesteps=400, eval_freq=200, skip_initial_evaluation=True)
OFF_POLICY = dict(**BUDGET, fill_buffer=100, batch_size=32)
SETTINGS = {
    "SAC": OFF_POLICY,
    "TD3": OFF_POLICY,
    "PPO": dict(**BUDGET, num_envs=2, num_steps=50, num_minibatches=2),
}


def worst_return(p):
    """A lower bound on an episode's return: the largest quadratic cost at the bounds of the
    state (speeds at max_speed, pendulum angle at pi, manipulator angles at the range's edge) and
    of the action, every step (or the manipulator's penalty)."""
    x = p.physics
    limit = np.pi if len(x.q) == 2 else x.angle_limit
    bound = np.array([limit, x.max_speed] * (len(x.q) // 2))
    step = np.sum(np.array(x.q) * bound**2) + np.sum(np.array(x.p) * x.a_max**2)
    return -x.steps * step - getattr(x, "penalty", 0.0)


def check_returns(p, lengths, returns):
    assert lengths.shape == returns.shape and lengths.shape[0] == 2  # two evaluations
    assert np.all(np.isfinite(returns))
    assert np.all((returns <= 0.0) & (returns >= worst_return(p)))
    assert np.all((lengths >= 1) & (lengths <= p.max_steps_in_episode))


def test_rejax_sac_trains_on_the_pendulum():
    _, p, lengths, returns = train("SAC", "pendulum", **SETTINGS["SAC"])
    check_returns(p, lengths, returns)
    assert np.all(lengths == 100)  # the pendulum has no terminal state


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("algo", ["SAC", "TD3", "PPO"])
def test_rejax_trains_on_both_systems(algo, name):
    _, p, lengths, returns = train(algo, name, **SETTINGS[algo])
    check_returns(p, lengths, returns)
