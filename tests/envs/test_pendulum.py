"""The pendulum of Section VI-A: eq. (40) with Table I, reward eq. (41), the gymnax-style API."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vgbp_jax import envs

# Table I, written out again here so that the reference does not read the package's parameters.
J, M, G, L, B, K, R = 1.91e-4, 5.50e-2, 9.81, 4.20e-2, 3.0e-6, 5.36e-2, 9.50
DT, A_MAX = 0.03, 3.0


def wrap_np(x):
    return np.mod(np.asarray(x, np.float64) + np.pi, 2.0 * np.pi) - np.pi


def f_np(s, a):
    """Eq. (40) in float64."""
    return np.array([s[1], (M * G * L * np.sin(s[0]) - (B + K**2 / R) * s[1] + (K / R) * a) / J])


def step_np(s, a, substeps=200):
    """One 0.03 s control step of eq. (40): fine RK4, a saturated and held, theta wrapped."""
    s = np.array(s, np.float64)
    a = float(np.clip(a, -A_MAX, A_MAX))
    h = DT / substeps
    for _ in range(substeps):
        k1 = f_np(s, a)
        k2 = f_np(s + 0.5 * h * k1, a)
        k3 = f_np(s + 0.5 * h * k2, a)
        k4 = f_np(s + h * k3, a)
        s = s + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    s[0] = wrap_np(s[0])
    return s


def reward_np(s, a):
    """Eq. (41): Q = diag(5, 0.1), P = 1, on the state and (saturated) action of the step."""
    a = np.clip(a, -A_MAX, A_MAX)
    return -(5.0 * s[0] ** 2 + 0.1 * s[1] ** 2 + a**2)


@pytest.fixture(scope="module")
def pendulum():
    return envs.make("pendulum")


@pytest.fixture(scope="module")
def jstep(pendulum):
    env, _ = pendulum
    return jax.jit(env.step)


def f32(x):
    return jnp.asarray(x, jnp.float32)


def test_make_unknown_environment_raises():
    with pytest.raises(ValueError, match="unknown environment"):
        envs.make("cartpole")


def test_reset_hanging_down_at_rest(pendulum):
    env, params = pendulum
    obs, state = env.reset(jax.random.PRNGKey(0), params)
    obs = np.asarray(obs)
    assert obs.shape == (2,)
    # pi is wrapped to [-pi, pi), i.e. to -pi
    assert obs[0] == pytest.approx(-math.pi, abs=1e-6)
    assert obs[1] == 0.0
    np.testing.assert_array_equal(np.asarray(state.s), obs)
    assert int(state.t) == 0
    # the key does not matter
    obs2, _ = env.reset(jax.random.PRNGKey(123), params)
    np.testing.assert_array_equal(np.asarray(obs2), obs)


def test_step_api_and_done_after_100_steps(pendulum, jstep):
    env, params = pendulum
    key = jax.random.PRNGKey(0)
    _, state = env.reset(key, params)
    out = jstep(key, state, f32([0.5]), params)
    assert len(out) == 5
    obs1, state1, r, done, info = out
    assert obs1.shape == (2,)
    assert np.shape(r) == ()
    assert isinstance(info, dict)
    np.testing.assert_array_equal(np.asarray(obs1), np.asarray(state1.s))
    assert int(state1.t) == 1
    assert not bool(done)
    state = state1
    dones = [bool(done)]
    for _ in range(99):
        _, state, _, done, _ = jstep(key, state, f32([0.0]), params)
        dones.append(bool(done))
    assert int(state.t) == 100
    assert dones == [False] * 99 + [True]


def test_step_accepts_scalar_action(pendulum, jstep):
    env, params = pendulum
    key = jax.random.PRNGKey(0)
    _, state = env.reset(key, params)
    a = jstep(key, state, f32([1.5]), params)
    b = env.step(key, state, 1.5, params)
    np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), rtol=1e-6, atol=1e-6)
    assert float(a[2]) == pytest.approx(float(b[2]), rel=1e-6)


STATES_ACTIONS = [
    ([0.86, -9.2], -2.75),
    ([-3.03, 12.5], 2.47),
    ([0.67, 9.18], 0.26),
    ([2.73, 12.6], -2.98),
    ([2.24, -18.6], 1.38),
    ([-2.04, 14.5], 0.25),
    ([-1.26, -3.09], -2.83),
    ([0.0, 0.0], 3.0),
    ([0.1, 0.0], 0.0),
    ([-math.pi, 0.0], 1.0),
    ([3.02, 7.42], 0.90),  # crosses +pi: wraps to about -3.03
    ([-3.1, -6.0], -1.0),  # crosses -pi: wraps to about +3.0
]


@pytest.mark.parametrize(("s", "a"), STATES_ACTIONS)
def test_dynamics_matches_fine_rk4_reference(pendulum, s, a):
    env, params = pendulum
    got = np.asarray(jax.jit(env.dynamics)(f32(s), f32([a]), params), np.float64)
    want = step_np(s, a)
    # the angle is compared on the circle (a state near the wrap may land on either side)
    assert abs(wrap_np(got[0] - want[0])) <= 1e-4 * max(1.0, abs(want[0]))
    assert got[1] == pytest.approx(want[1], rel=1e-4, abs=1e-4)


@pytest.mark.parametrize(("s", "a"), STATES_ACTIONS[:6])
def test_step_matches_reference_and_rewards_the_start_state(pendulum, jstep, s, a):
    _, params = pendulum
    state = envs.EnvState(s=f32(s), t=jnp.zeros((), jnp.int32))
    obs, _, r, _, _ = jstep(jax.random.PRNGKey(0), state, f32([a]), params)
    want = step_np(s, a)
    got = np.asarray(obs, np.float64)
    assert abs(wrap_np(got[0] - want[0])) <= 1e-4 * max(1.0, abs(want[0]))
    assert got[1] == pytest.approx(want[1], rel=1e-4, abs=1e-4)
    # eq. (41) on s_k and a_k, not on s_{k+1}
    assert float(r) == pytest.approx(reward_np(np.array(s), a), rel=1e-5)
    assert float(r) != pytest.approx(reward_np(want, a), rel=1e-3)


@pytest.mark.parametrize(
    ("s", "a"), [([0.3, 2.0], 0.7), ([-1.0, -10.0], -2.0), ([2.0, 5.0], 4.5), ([0.0, 0.0], -7.0)]
)
def test_reward_eq_41(pendulum, s, a):
    env, params = pendulum
    got = float(env.reward(f32(s), f32([a]), params))
    assert got == pytest.approx(-(5 * s[0] ** 2 + 0.1 * s[1] ** 2 + min(a**2, 9.0)), rel=1e-6)


@pytest.mark.parametrize("a", [3.5, 10.0, 1e6, -3.01, -50.0])
def test_action_saturates_to_plus_minus_3(pendulum, jstep, a):
    env, params = pendulum
    s = f32([0.4, -2.0])
    sat = math.copysign(3.0, a)
    np.testing.assert_array_equal(
        np.asarray(env.dynamics(s, f32([a]), params)),
        np.asarray(env.dynamics(s, f32([sat]), params)),
    )
    state = envs.EnvState(s=s, t=jnp.zeros((), jnp.int32))
    _, _, r, _, _ = jstep(jax.random.PRNGKey(0), state, f32([a]), params)
    assert float(r) == pytest.approx(-(5 * 0.16 + 0.1 * 4.0 + 9.0), rel=1e-6)
    want = step_np([0.4, -2.0], sat)
    got = np.asarray(env.dynamics(s, f32([a]), params), np.float64)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_angle_is_wrapped_after_every_step(pendulum):
    env, params = pendulum
    rng = np.random.default_rng(1)
    s = np.stack([rng.uniform(-np.pi, np.pi, 500), rng.uniform(-30, 30, 500)], axis=1)
    a = rng.uniform(-5, 5, (500, 1))
    out = np.asarray(jax.jit(jax.vmap(env.dynamics, (0, 0, None)))(f32(s), f32(a), params))
    assert np.all(out[:, 0] >= -np.float32(np.pi))
    assert np.all(out[:, 0] < np.float32(np.pi))
    # and an unwrapped start angle gives the same next state as its wrapped version
    s_unwrapped = s.copy()
    s_unwrapped[:, 0] += 2 * np.pi
    out2 = np.asarray(
        jax.jit(jax.vmap(env.dynamics, (0, 0, None)))(f32(s_unwrapped), f32(a), params)
    )
    assert np.all(np.abs(wrap_np(out2[:, 0] - out[:, 0])) < 1e-4)
    assert np.all(out2[:, 0] >= -np.float32(np.pi)) and np.all(out2[:, 0] < np.float32(np.pi))


def test_crossing_pi_wraps_to_minus_pi_side(pendulum):
    env, params = pendulum
    out = np.asarray(env.dynamics(f32([math.pi - 0.05, 10.0]), f32([0.0]), params))
    assert -math.pi <= out[0] < -math.pi + 0.5  # crossed +pi: now just above -pi
    out = np.asarray(env.dynamics(f32([-math.pi + 0.05, -10.0]), f32([0.0]), params))
    assert math.pi - 0.5 < out[0] < math.pi  # crossed -pi: now just below +pi


def test_velocity_is_bounded(pendulum):
    env, params = pendulum
    vmax = float(params.max_speed)
    assert vmax > 25.0  # above the RBF grid and the optimum's peak speed (about 11.4 rad/s)
    # upright, already near the bound, pushed further by gravity and full voltage
    out = np.asarray(env.dynamics(f32([0.5, vmax - 0.5]), f32([3.0]), params))
    assert out[1] == pytest.approx(vmax, rel=1e-6)
    out = np.asarray(env.dynamics(f32([-0.5, -vmax + 0.5]), f32([-3.0]), params))
    assert out[1] == pytest.approx(-vmax, rel=1e-6)
    rng = np.random.default_rng(2)
    s = np.stack([rng.uniform(-np.pi, np.pi, 300), rng.uniform(-200, 200, 300)], axis=1)
    a = rng.uniform(-3, 3, (300, 1))
    out = np.asarray(jax.vmap(env.dynamics, (0, 0, None))(f32(s), f32(a), params))
    assert np.all(np.abs(out[:, 1]) <= vmax * (1 + 1e-6))
    assert np.all(np.isfinite(out))


def test_zero_action_trial_from_hanging_down(pendulum, jstep):
    env, params = pendulum
    key = jax.random.PRNGKey(0)
    _, state = env.reset(key, params)
    total = 0.0
    for _ in range(100):
        _, state, r, _, _ = jstep(key, state, f32([0.0]), params)
        total += float(r)
    assert total == pytest.approx(-100 * 5 * math.pi**2, rel=1e-3)
    assert total == pytest.approx(-4934.8, rel=1e-3)


def test_vmap_over_states_matches_loop(pendulum):
    env, params = pendulum
    s = np.array([[0.1, 1.0], [2.0, -3.0], [-3.0, 10.0]])
    a = np.array([[0.5], [-3.0], [2.0]])
    batched = np.asarray(jax.vmap(env.dynamics, (0, 0, None))(f32(s), f32(a), params))
    for i in range(3):
        np.testing.assert_allclose(
            batched[i], np.asarray(env.dynamics(f32(s[i]), f32(a[i]), params)), rtol=1e-6
        )
