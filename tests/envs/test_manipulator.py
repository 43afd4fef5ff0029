"""The 2-DOF manipulator of Section VI-B: planar two-link arm with friction, reward eq. (41),
termination outside the operating range, the four corner start states, the gymnax-style API."""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vgbp_jax import envs
from vgbp_jax.envs import manipulator

# Table III and the chosen friction, written out again so the reference does not read the package's
# parameters. I1 = m1 l1^2 / 12 (uniform rod), I2 = 1.2e-4 (Table III, exponent sign restored).
M1, M2, L1, C1, C2 = 0.125, 0.05, 0.1, 0.04, 0.06
I1, I2 = 0.125 * 0.1**2 / 12.0, 1.2e-4
B = np.array([0.06, 0.06])  # viscous, N m s
FC = np.array([0.03, 0.03])  # Coulomb, N m
VS = 0.2  # tanh smoothing speed, rad/s
DT, A_MAX, VMAX = 0.05, 0.1, 2.0 * np.pi
Q = np.array([200.0, 1.0, 50.0, 1.0])
P = np.array([2.0, 2.0])
CORNERS = np.array([[1, 0, 1, 0], [1, 0, -1, 0], [-1, 0, 1, 0], [-1, 0, -1, 0]], np.float64)

P1 = M1 * C1**2 + M2 * L1**2 + I1
P2 = M2 * C2**2 + I2
P3 = M2 * L1 * C2


def mass_np(q2):
    c = np.cos(q2)
    return np.array([[P1 + P2 + 2 * P3 * c, P2 + P3 * c], [P2 + P3 * c, P2]])


def coriolis_np(q2, v):
    """C(q, q_dot) q_dot."""
    s = np.sin(q2)
    return np.array([-P3 * s * (2 * v[0] * v[1] + v[1] ** 2), P3 * s * v[0] ** 2])


def f_np(s, a, b=B, fc=FC):
    """ds/dt from M q_ddot + C q_dot + b q_dot + Fc tanh(q_dot / vs) = tau, solved with LAPACK."""
    v = np.array([s[1], s[3]])
    rhs = np.asarray(a) - coriolis_np(s[2], v) - b * v - fc * np.tanh(v / VS)
    acc = np.linalg.solve(mass_np(s[2]), rhs)
    return np.array([v[0], acc[0], v[1], acc[1]])


def step_np(s, a, substeps=2000):
    """One 0.05 s control step: fine RK4, torques saturated and held, speeds bounded."""
    s = np.array(s, np.float64)
    a = np.clip(np.asarray(a, np.float64), -A_MAX, A_MAX)
    h = DT / substeps
    for _ in range(substeps):
        k1 = f_np(s, a)
        k2 = f_np(s + 0.5 * h * k1, a)
        k3 = f_np(s + 0.5 * h * k2, a)
        k4 = f_np(s + h * k3, a)
        s = s + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        s[[1, 3]] = np.clip(s[[1, 3]], -VMAX, VMAX)
    return s


def reward_np(s, a):
    a = np.clip(a, -A_MAX, A_MAX)
    return -(np.sum(Q * np.asarray(s) ** 2) + np.sum(P * a**2))


def kinetic_np(s):
    v = np.array([s[1], s[3]])
    return 0.5 * v @ mass_np(s[2]) @ v


@pytest.fixture(scope="module")
def arm():
    return envs.make("manipulator")


@pytest.fixture(scope="module")
def jstep(arm):
    env, _ = arm
    return jax.jit(env.step)


def f32(x):
    return jnp.asarray(x, jnp.float32)


def at(s, t=0):
    return envs.EnvState(s=f32(s), t=jnp.asarray(t, jnp.int32))


def test_make_and_attributes(arm):
    env, params = arm
    assert isinstance(env, envs.Manipulator)
    assert isinstance(params, envs.ManipulatorParams)
    assert env.name == "manipulator" and "manipulator" in envs.REGISTRY
    assert (env.state_dim, env.action_dim) == (4, 2)
    assert env.params_type is envs.ManipulatorParams
    assert env.periodic() == (False, False, False, False)
    assert params.dt == DT and params.a_max == A_MAX
    assert params.steps * params.dt == pytest.approx(10.0)  # 10 s trials


def test_params_representable_in_config_schema():
    """config.py maps float -> "float", int -> "int", tuple -> "float[]": flat float tuples only."""
    for f in dataclasses.fields(envs.ManipulatorParams):
        assert type(f.default) in (float, int, tuple), f.name
        if isinstance(f.default, tuple):
            assert all(type(x) is float for x in f.default), f.name
        if type(f.default) is int:
            assert f.metadata.get("static"), f.name  # only loop lengths are ints
    assert len(envs.ManipulatorParams().s0) == 16


@pytest.mark.parametrize("q2", np.linspace(-np.pi, np.pi, 13))
def test_mass_matrix_symmetric_positive_definite(arm, x64, q2):
    _, params = arm
    m = np.asarray(manipulator.mass_matrix(jnp.array([0.3, 0.0, q2, 0.0]), params))
    np.testing.assert_allclose(m, mass_np(q2), rtol=1e-12, atol=1e-16)
    np.testing.assert_array_equal(m, m.T)
    assert np.all(np.linalg.eigvalsh(m) > 0)


def test_accelerations_match_numpy_solve(arm, x64, rng):
    _, params = arm
    for _ in range(50):
        s = rng.uniform([-1.5, -3, -np.pi, -3], [1.5, 3, np.pi, 3])
        a = rng.uniform(-0.1, 0.1, 2)
        got = np.asarray(manipulator.state_derivative(jnp.asarray(s), jnp.asarray(a), params))
        np.testing.assert_allclose(got, f_np(s, a), rtol=1e-10, atol=1e-10)


ENERGY_STATES = [
    [0.3, 2.0, -0.7, -3.0],
    [-1.0, -1.5, 1.1, 2.5],
    [0.0, 3.0, 0.5, 0.0],
    [0.2, 0.0, 2.0, 4.0],
]


@pytest.mark.parametrize("s", ENERGY_STATES)
def test_kinetic_energy_conserved_without_friction(arm, x64, s):
    """Zero friction and torque: one RK4 step keeps 1/2 q_dot^T M q_dot; shows C is consistent
    with M (a wrong Coriolis sign or factor changes the energy by several per cent)."""
    env, params = arm
    free = dataclasses.replace(params, viscous=(0.0, 0.0), coulomb=(0.0, 0.0))
    out = np.asarray(env.dynamics(jnp.asarray(s), jnp.zeros(2), free))
    assert not np.allclose(out[[1, 3]], np.asarray(s)[[1, 3]], atol=1e-3)  # the speeds did change
    assert kinetic_np(out) == pytest.approx(kinetic_np(s), rel=1e-10)


def test_friction_slows_the_unactuated_arm(arm, x64):
    env, params = arm
    s = jnp.array([0.0, 1.0, 0.0, -1.0])
    energies = [kinetic_np(np.asarray(s))]
    for _ in range(5):
        s = env.dynamics(s, jnp.zeros(2), params)
        energies.append(kinetic_np(np.asarray(s)))
    assert all(e1 < e0 for e0, e1 in itertools.pairwise(energies))
    assert energies[1] < 0.01 * energies[0]  # "very high friction": nearly stopped in one step
    assert np.all(np.abs(np.asarray(s)[[1, 3]]) < 1e-3)  # at rest after 0.25 s
    assert np.all(np.abs(np.asarray(s)[[0, 2]]) < 0.05)  # having coasted a few centiradians


def test_full_torque_moves_the_links_at_the_friction_limited_speed(arm, x64):
    """From corner 0, tau = -a_max on both joints: the speeds settle at (a_max - Fc) / b."""
    env, params = arm
    s, _ = env.reset(jax.random.PRNGKey(0), params, jnp.int32(0))
    for _ in range(5):  # 0.25 s
        s = env.dynamics(s, jnp.array([-0.1, -0.1]), params)
    s = np.asarray(s)
    np.testing.assert_allclose(s[[1, 3]], -(A_MAX - FC) / B, rtol=0.03)
    assert np.all(s[[0, 2]] < 0.8)  # moved clearly towards the centre


STATES_ACTIONS = [
    ([1.0, 0.0, 1.0, 0.0], [-0.1, -0.1]),
    ([-1.0, 0.0, 1.0, 0.0], [0.1, -0.1]),
    ([0.5, 1.1, -0.3, -0.9], [0.03, 0.07]),
    ([0.0, 0.0, 0.0, 0.0], [0.1, -0.02]),
    ([-0.8, -0.5, 0.9, 1.2], [-0.05, 0.1]),
    ([0.2, 2.5, -1.1, -2.0], [0.0, 0.0]),
    ([1.1, 0.05, -0.2, 0.01], [0.5, -3.0]),  # saturated
    ([0.0, 0.0, 0.0, 0.0], [0.0, 0.0]),
]


@pytest.mark.parametrize(("s", "a"), STATES_ACTIONS)
def test_dynamics_matches_fine_rk4_reference(arm, s, a):
    env, params = arm
    got = np.asarray(jax.jit(env.dynamics)(f32(s), f32(a), params), np.float64)
    want = step_np(s, a)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=2e-4)


@pytest.mark.parametrize(("s", "a"), STATES_ACTIONS[:5])
def test_step_matches_reference_and_rewards_the_start_state(arm, jstep, s, a):
    _, params = arm
    obs, state, r, done, info = jstep(jax.random.PRNGKey(0), at(s), f32(a), params)
    want = step_np(s, a)
    np.testing.assert_allclose(np.asarray(obs, np.float64), want, rtol=1e-4, atol=2e-4)
    np.testing.assert_array_equal(np.asarray(obs), np.asarray(state.s))
    assert int(state.t) == 1 and not bool(done) and not bool(info["terminal"])
    # eq. (41) on s_k and a_k, not on s_{k+1}
    assert float(r) == pytest.approx(reward_np(np.array(s), np.array(a)), rel=1e-5)
    assert float(r) != pytest.approx(reward_np(want, np.array(a)), rel=1e-3)


def test_reward_eq_41_hand_computed(arm):
    env, params = arm
    s = f32([0.5, 0.2, -0.3, 0.1])
    # 200*0.25 + 0.04 + 50*0.09 + 0.01 = 54.55; 2*0.05^2 + 2*0.1^2 = 0.025
    assert float(env.reward(s, f32([0.05, -0.1]), params)) == pytest.approx(-54.575, rel=1e-6)
    # saturated to (0.1, -0.1): 2*0.01 + 2*0.01 = 0.04
    assert float(env.reward(s, f32([1.0, -7.0]), params)) == pytest.approx(-54.59, rel=1e-6)
    assert float(env.reward(f32([0.0] * 4), f32([0.0, 0.0]), params)) == 0.0


@pytest.mark.parametrize("a", [[0.5, -0.2], [1e6, 1e6], [-0.11, 0.3], [-50.0, -0.1001]])
def test_torque_saturates_per_joint(arm, jstep, a):
    env, params = arm
    s = f32([0.4, 0.3, -0.6, -0.2])
    sat = np.clip(a, -A_MAX, A_MAX)
    np.testing.assert_array_equal(
        np.asarray(env.dynamics(s, f32(a), params)), np.asarray(env.dynamics(s, f32(sat), params))
    )
    np.testing.assert_allclose(
        np.asarray(env.dynamics(s, f32(a), params), np.float64),
        step_np(np.asarray(s, np.float64), sat),
        rtol=1e-4,
        atol=2e-4,
    )
    _, _, r, _, _ = jstep(jax.random.PRNGKey(0), at(s), f32(a), params)
    assert float(r) == pytest.approx(reward_np(np.asarray(s, np.float64), np.asarray(a)), rel=1e-5)


@pytest.mark.parametrize(
    ("s", "a"),
    [
        ([1.19, 1.0, 0.0, 0.0], [0.1, 0.0]),  # joint 1 leaves at +1.2
        ([-1.19, -1.0, 0.3, 0.0], [-0.1, 0.0]),  # joint 1 leaves at -1.2
        ([0.0, 0.0, -1.19, -1.0], [0.0, -0.1]),  # joint 2 leaves at -1.2
        ([0.5, 0.0, 1.15, 1.2], [0.0, 0.1]),  # joint 2 leaves at +1.2
    ],
)
def test_leaving_the_operating_range_is_penalised_and_terminal(arm, jstep, s, a):
    _, params = arm
    obs, state, r, done, info = jstep(jax.random.PRNGKey(0), at(s, 7), f32(a), params)
    want = step_np(s, a)
    assert np.max(np.abs(want[[0, 2]])) > 1.2  # the reference leaves the range too
    assert np.max(np.abs(np.asarray(obs)[[0, 2]])) > 1.2
    assert float(r) == -4.0e4
    assert bool(done) and int(state.t) == 8
    assert info["terminal"].dtype == jnp.bool_ and bool(info["terminal"])


@pytest.mark.parametrize(
    ("s", "a"),
    [
        ([1.19, -0.5, 0.0, 0.0], [0.0, 0.0]),  # heading back in
        ([1.15, 0.0, -1.15, 0.0], [0.0, 0.0]),  # at rest near a corner
        ([0.0, 3.0, 0.0, -3.0], [0.0, 0.0]),  # fast but stops well inside
    ],
)
def test_staying_inside_is_not_terminal(arm, jstep, s, a):
    _, params = arm
    obs, _, r, done, info = jstep(jax.random.PRNGKey(0), at(s), f32(a), params)
    assert np.max(np.abs(np.asarray(obs)[[0, 2]])) <= 1.2
    assert not bool(done) and not bool(info["terminal"])
    assert float(r) == pytest.approx(reward_np(np.array(s), np.array(a)), rel=1e-5)


def test_terminal_helper_boundaries(arm):
    env, params = arm
    cases = [
        ([1.2, 0, 1.2, 0], False),
        ([-1.2, 5.0, -1.2, -5.0], False),  # speeds do not matter
        ([1.2001, 0, 0, 0], True),
        ([0, 0, -1.2001, 0], True),
        ([-2.0, 0, 3.0, 0], True),
    ]
    for s, want in cases:
        assert bool(env.terminal(f32(s), params)) is want, s


def test_trial_of_200_steps_from_a_corner(arm, jstep):
    env, params = arm
    key = jax.random.PRNGKey(0)
    _, state = env.reset(key, params, jnp.int32(3))
    dones, total = [], 0.0
    for _ in range(200):
        _, state, r, done, info = jstep(key, state, f32([0.0, 0.0]), params)
        dones.append(bool(done))
        assert not bool(info["terminal"])
        total += float(r)
    assert int(state.t) == 200
    assert dones == [False] * 199 + [True]
    # unactuated at rest in corner (-1, 0, -1, 0): 200 steps of -(200 + 50)
    assert total == pytest.approx(-200 * 250.0, rel=1e-5)


def test_reset_cycles_through_the_four_corners(arm):
    env, params = arm
    key = jax.random.PRNGKey(5)
    jreset = jax.jit(env.reset)
    for trial in range(8):
        obs, state = jreset(key, params, jnp.int32(trial))
        np.testing.assert_array_equal(np.asarray(obs), CORNERS[trial % 4])
        np.testing.assert_array_equal(np.asarray(state.s), CORNERS[trial % 4])
        assert int(state.t) == 0
    obs, _ = env.reset(key, params)  # trial defaults to 0
    np.testing.assert_array_equal(np.asarray(obs), CORNERS[0])
    obs, _ = env.reset(jax.random.PRNGKey(99), params, 6)  # key ignored, plain int accepted
    np.testing.assert_array_equal(np.asarray(obs), CORNERS[2])


def test_vmap_over_keys_and_trials(arm):
    env, params = arm
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    obs, state = jax.jit(jax.vmap(env.reset, (0, None, 0)))(keys, params, jnp.arange(8))
    np.testing.assert_array_equal(np.asarray(obs), np.concatenate([CORNERS, CORNERS]))
    a = f32(np.tile([[0.1, -0.1]], (8, 1)))
    out, _, r, done, info = jax.jit(jax.vmap(env.step, (0, 0, 0, None)))(keys, state, a, params)
    assert out.shape == (8, 4) and r.shape == (8,) and done.shape == (8,)
    assert info["terminal"].shape == (8,)
    for i in range(8):
        single = env.step(keys[i], envs.EnvState(state.s[i], state.t[i]), a[i], params)
        np.testing.assert_allclose(np.asarray(out[i]), np.asarray(single[0]), rtol=1e-5, atol=1e-6)
        assert float(r[i]) == pytest.approx(float(single[2]), rel=1e-6)


def test_jit_matches_eager(arm, jstep):
    env, params = arm
    state = at([0.5, 1.1, -0.3, -0.9], 3)
    a = f32([0.03, 0.07])
    eager = env.step(jax.random.PRNGKey(0), state, a, params)
    jitted = jstep(jax.random.PRNGKey(0), state, a, params)
    np.testing.assert_allclose(np.asarray(jitted[0]), np.asarray(eager[0]), rtol=1e-5, atol=1e-6)
    assert float(jitted[2]) == pytest.approx(float(eager[2]), rel=1e-6)
    assert int(jitted[1].t) == int(eager[1].t) == 4
    # the parameters are traced: a different dt needs no recompilation and changes the result
    other = jstep(jax.random.PRNGKey(0), state, a, dataclasses.replace(params, dt=0.01))
    assert not np.allclose(np.asarray(other[0]), np.asarray(jitted[0]))


def test_velocity_is_bounded(arm):
    env, params = arm
    free = dataclasses.replace(params, viscous=(0.0, 0.0), coulomb=(0.0, 0.0))
    s = f32([0.0, 0.0, 0.0, 0.0])
    for _ in range(3):  # 333 rad/s^2 without friction: the bound is reached within 0.15 s
        s = env.dynamics(s, f32([0.1, -0.1]), free)
    v = np.abs(np.asarray(s)[[1, 3]])
    assert np.all(v <= VMAX * (1 + 1e-6)) and np.max(v) == pytest.approx(VMAX, rel=1e-6)
    rng = np.random.default_rng(3)
    s = rng.uniform([-1.2, -50, -1.2, -50], [1.2, 50, 1.2, 50], (200, 4))
    a = rng.uniform(-1, 1, (200, 2))
    out = np.asarray(jax.vmap(env.dynamics, (0, 0, None))(f32(s), f32(a), params))
    assert np.all(np.isfinite(out))
    assert np.all(np.abs(out[:, [1, 3]]) <= VMAX * (1 + 1e-6))
