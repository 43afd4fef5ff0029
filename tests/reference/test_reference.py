"""The plain NumPy reference (vgbp_jax.reference) against the JAX kernels, and its learning."""

from __future__ import annotations

import math
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from llrhelp import empty, spec_of

from vgbp_jax import agents, config, envs
from vgbp_jax import reference as ref
from vgbp_jax.agents import vgbp
from vgbp_jax.approx import llr, lstd, rbf
from vgbp_jax.envs import pendulum as jpend

PI = math.pi
F64 = jnp.float64


def test_reference_does_not_import_jax_modules():
    """The oracle must stay independent: no jax, no vgbp_jax module outside the reference."""
    import subprocess

    code = (
        "import sys, vgbp_jax.reference as r; r.run_vgbp_lstd(0, 1, steps=3); "
        "bad = [m for m in sys.modules if m == 'jax' or m.startswith('jax.') or "
        "(m.startswith('vgbp_jax.') and not m.startswith('vgbp_jax.reference'))]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def sample_states(rng, n=40):
    """States over the whole range, plus the corners: the wrap at +-pi, speeds beyond the grid."""
    s = np.stack([rng.uniform(-PI, PI, n), rng.uniform(-38.0, 38.0, n)], axis=1)
    edges = [
        [-PI, 0.0],
        [PI - 1e-9, 0.0],
        [0.0, 0.0],
        [3.0, 25.0],
        [-3.1, -12 * PI],
        [PI / 20, 1.3],
        [-PI + 1e-12, 30.0],
    ]
    return np.concatenate([s, np.array(edges)])


def jax_grid():
    return rbf.make_grid((20, 20), (-PI, -25.0), (PI, 25.0), (True, False), F64)


def test_rbf_grid_layout():
    g = ref.DEFAULT_GRID
    assert g.centres.shape == (400, 2)
    np.testing.assert_allclose(g.centres[:20, 1], np.linspace(-25.0, 25.0, 20))  # last fastest
    np.testing.assert_allclose(g.centres[::20, 0], -PI + 2 * PI / 20 * np.arange(20))
    # the un-normalised function (25) is 1/2 halfway between two neighbours, on both axes
    for d, h in enumerate([2 * PI / 20, 50.0 / 19]):
        half = np.array([g.centres[0, 0], g.centres[0, 1]])
        half[d] += h / 2
        bar = ref.kernels.rbf_unnormalised(half, g)
        assert bar[0] == pytest.approx(0.5, rel=1e-12)
    # the angle axis is periodic: -pi and +pi (almost) give the same features
    np.testing.assert_allclose(
        ref.rbf_features(np.array([-PI, 2.0])),
        ref.rbf_features(np.array([PI - 1e-12, 2.0])),
        atol=1e-10,
    )


def test_rbf_features_and_gradient_match_jax_x64(rng, x64):
    grid = jax_grid()
    theta = rng.normal(size=400) * 100.0
    for s in sample_states(rng):
        phi, jac = rbf.features_and_jacobian(grid, jnp.asarray(s, F64))
        got_phi = ref.rbf_features(s)
        got_jac = ref.rbf_gradient(s)
        assert got_phi.sum() == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(got_phi, np.asarray(phi), rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(got_jac, np.asarray(jac), rtol=1e-8, atol=1e-13)
        dv = np.asarray(rbf.value_gradient(jnp.asarray(theta), grid, jnp.asarray(s, F64)))
        np.testing.assert_allclose(ref.value_gradient(theta, s), dv, rtol=1e-8, atol=1e-9)


def test_rbf_gradient_is_the_derivative_of_the_features(rng):
    """Eq. (35) against central differences of eq. (24) (independent of the JAX code)."""
    theta = rng.normal(size=400)
    for s in sample_states(rng, 10)[:10]:
        num = np.zeros(2)
        for d, h in enumerate([1e-6, 1e-5]):
            ds = np.zeros(2)
            ds[d] = h
            num[d] = (ref.rbf_value(theta, s + ds) - ref.rbf_value(theta, s - ds)) / (2 * h)
        np.testing.assert_allclose(ref.value_gradient(theta, s), num, rtol=1e-5, atol=1e-7)


def random_memory(rng, n_slots, n_insert):
    mem = ref.LLRMemory(n_slots, 3, 2)
    for _ in range(n_insert):
        x = np.array([rng.uniform(-PI, PI), rng.uniform(-20, 20), rng.uniform(-3, 3)])
        y = np.array([0.03 * x[1] + 0.001 * x[2], -0.5 * np.sin(x[0]) + 0.9 * x[2]])
        y += rng.normal(size=2) * 0.01
        mem.insert(x, y)
    return mem


def jax_memory(mem: ref.LLRMemory) -> llr.LLRMemory:
    n = mem.x.shape[0]
    valid = np.arange(n) < mem.n_valid
    return llr.LLRMemory(
        jnp.asarray(mem.x.T, F64),
        jnp.asarray(mem.y.T, F64),
        jnp.asarray(valid),
        jnp.asarray(mem.count, jnp.int32),
    )


@pytest.mark.parametrize("n_insert", [0, 1, 2, 10, 400, 3000])
def test_llr_query_matches_jax_x64(rng, n_insert, x64):
    n_slots, k = 2500, 30
    w = np.array([1.0, 0.1, 1.0])
    periodic = (True, False, False)
    mem = random_memory(rng, n_slots, n_insert)
    jmem = jax_memory(mem)
    queries = [np.array([-PI, 0.0, 0.0]), np.array([PI - 1e-6, 3.0, 0.0])]
    queries += [np.array([rng.uniform(-PI, PI), rng.uniform(-20, 20), 0.0]) for _ in range(8)]
    for q in queries:
        got = ref.llr_query(mem, q, w, k, 1e-6, periodic)
        want = np.asarray(
            llr.query(
                spec_of(jmem, k, periodic),
                jmem,
                jnp.asarray(q, F64),
                jnp.asarray(w, F64),
                F64(1e-6),
            )
        )
        assert got.shape == (2, 4)
        np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-10)
    if n_insert >= 400:  # enough data: the fit finds the generating slopes
        beta = ref.llr_query(mem, np.array([0.5, 2.0, 0.0]), w, k, 1e-6, periodic)
        np.testing.assert_allclose(beta[:, 2], [0.001, 0.9], atol=0.05)


def test_llr_fit_is_eq_21_for_small_ridge(rng):
    """Centred ridge fit -> the pseudo-inverse of eq. (21) as the ridge goes to 0."""
    dx = rng.normal(size=(30, 3))
    y = rng.normal(size=(30, 2))
    x_aff = np.concatenate([dx.T, np.ones((1, 30))])  # eq. (20)
    beta21 = y.T @ x_aff.T @ np.linalg.inv(x_aff @ x_aff.T)  # eq. (21)
    np.testing.assert_allclose(ref.llr_fit(dx, y, 1e-12), beta21, rtol=1e-8, atol=1e-10)


def test_llr_fifo_replacement_matches_jax():
    mem = ref.LLRMemory(10, 3, 2)
    jmem = empty(10, 3, 2, jnp.float32)
    for i in range(23):
        x = np.array([0.1 * i, float(i), -float(i)])
        y = np.array([float(i), 2.0 * i])
        mem.insert(x, y)
        jmem = llr.insert(
            spec_of(jmem, 1, (True, False, False), replace="fifo"),
            jmem,
            jnp.asarray(x, jnp.float32),
            jnp.asarray(y, jnp.float32),
            jnp.ones(3),
        )
    np.testing.assert_allclose(mem.x, np.asarray(jmem.x).T, rtol=1e-6)
    np.testing.assert_allclose(mem.y, np.asarray(jmem.y).T, rtol=1e-6)
    assert sorted(mem.y[:, 0]) == list(range(13, 23))


def random_trajectory(rng, t=100):
    s = np.stack([rng.uniform(-PI, PI, t + 1), rng.uniform(-15, 15, t + 1)], axis=1)
    phi = np.array([ref.rbf_features(x) for x in s])
    r = -(5 * s[:-1, 0] ** 2 + 0.1 * s[:-1, 1] ** 2) - rng.uniform(0, 9, t)
    return phi[:-1], phi[1:], r


@pytest.mark.parametrize("solver", lstd.SOLVERS)
def test_lstd_trials_match_jax_x64(rng, solver, x64):
    gamma, lam, a0, p = 0.97, 0.3, 0.5, 400
    a, b = ref.lstd_init(p, a0)
    state = lstd.init(p, F64(a0), solver, F64)
    update = jax.jit(
        lambda st, phi, phin, r: lstd.update(
            st,
            *lstd.trial_statistics(
                phi, phin, r, jnp.ones(100), F64(gamma), F64(lam), jnp.ones(100)
            ),
            solver,
        )
    )
    for _ in range(3):
        phi, phin, r = random_trajectory(rng)
        theta = ref.lstd_trial(a, b, phi, phin, r, gamma, lam)
        state = update(state, jnp.asarray(phi), jnp.asarray(phin), jnp.asarray(r))
        want = np.asarray(state.theta)
        np.testing.assert_allclose(theta, want, rtol=1e-6, atol=1e-7 * np.abs(want).max())
        np.testing.assert_allclose(b, np.asarray(state.b), rtol=1e-10, atol=1e-9)
    assert np.abs(theta).max() > 10.0  # a real solve, not the zero of the initialisation


def test_lstd_trace_and_rank_one_updates_eqs_36_38():
    """A tiny trial by hand: e_0 = phi_0, e_1 = lambda gamma phi_0 + phi_1."""
    phi = np.array([[1.0, 0.0], [0.0, 1.0]])
    phin = np.array([[0.0, 1.0], [1.0, 0.0]])
    r = np.array([-1.0, -2.0])
    a, b = ref.lstd_init(2, 0.5)
    theta = ref.lstd_trial(a, b, phi, phin, r, 0.9, 0.5)
    e0, e1 = phi[0], 0.45 * phi[0] + phi[1]
    a_want = (
        0.5 * np.eye(2)
        + np.outer(e0, phi[0] - 0.9 * phin[0])
        + np.outer(e1, phi[1] - 0.9 * phin[1])
    )
    b_want = e0 * r[0] + e1 * r[1]
    np.testing.assert_allclose(a, a_want)
    np.testing.assert_allclose(b, b_want)
    np.testing.assert_allclose(theta, np.linalg.solve(a_want, b_want))


def test_pendulum_step_and_reward_match_jax_x64(rng, x64):
    params = jpend.PendulumParams()
    cases = [(np.array([PI, 0.0]), 0.0), (np.array([-PI, 0.0]), 3.0), (np.array([0.1, -2.0]), -5.0)]
    cases += [(np.array([3.1, 37.0]), 3.0), (np.array([-3.1, -37.5]), -3.0)]  # wrap, speed bound
    cases += [(np.array([PI / 2, 37.6]), 3.0), (np.array([-PI / 2, -37.6]), -3.0)]  # speed bound
    cases += [
        (np.array([rng.uniform(-PI, PI), rng.uniform(-30, 30)]), rng.uniform(-4, 4))
        for _ in range(20)
    ]
    for s, a in cases:
        s_j = jnp.asarray(s, F64)
        a_j = jnp.asarray([a], F64)
        want = np.asarray(jpend.dynamics(s_j, a_j, params))
        got = ref.pendulum_step(s, a)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        assert -PI <= got[0] < PI and abs(got[1]) <= 12 * PI
        if abs(s[1]) == 37.6:  # accelerated beyond the bound: clipped to +-12 pi
            assert abs(got[1]) == pytest.approx(12 * PI, rel=1e-15)
        r_want = float(jpend.reward(s_j, a_j, params))
        assert ref.pendulum_reward(s, a) == pytest.approx(r_want, rel=1e-13)
    # hanging at rest with zero voltage stays there: -5 pi^2 per step
    s = ref.pendulum_reset()
    assert s[0] == -PI
    assert ref.pendulum_reward(s, 0.0) == pytest.approx(-5 * PI**2)
    np.testing.assert_allclose(ref.pendulum_step(s, 0.0), [-PI, 0.0], atol=1e-9)


def test_greedy_action_matches_jax_x64(rng, x64):
    for _ in range(30):
        dv = rng.normal(size=2) * [200.0, 20.0]
        beta_a = rng.normal(size=(2, 1)) * [[0.01], [0.9]]
        gamma, p = rng.uniform(0.5, 1.0), rng.uniform(0.2, 3.0, 1)
        want = np.asarray(
            vgbp.greedy_action(
                jnp.asarray(dv), jnp.asarray(beta_a), F64(gamma), jnp.asarray(p), F64(3.0)
            )
        )
        got = ref.greedy_action(dv, beta_a, gamma, p, 3.0)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)
    # eq. (42) by hand, unsaturated and saturated
    beta_a = np.array([[0.0], [0.9]])
    np.testing.assert_allclose(
        ref.greedy_action(np.array([0.0, 2.0]), beta_a, 0.97, [1.0], 3.0), [0.873]
    )
    np.testing.assert_allclose(
        ref.greedy_action(np.array([0.0, -20.0]), beta_a, 0.97, [1.0], 3.0), [-3.0]
    )


def test_explore_only_on_every_third_step():
    for k in range(9):
        a = ref.explore(np.array([0.5]), np.array([1.0]), k, 1.0, 3, 3.0)
        assert a[0] == (1.5 if k % 3 == 0 else 0.5)
    assert ref.explore(np.array([2.5]), np.array([1.0]), 0, 1.0, 3, 3.0)[0] == 3.0


def test_agent_policy_matches_the_jax_agent_x64(x64):
    """The whole action rule (critic gradient, model query at action 0, eq. (42)) on a critic and
    memory learned by the reference in a few trials."""
    rng = np.random.default_rng(5)
    agent = ref.VGBPLSTDAgent(ref.make_settings())
    for _ in range(3):
        ref.run_trial(agent, rng)
    cfg = config.load("pendulum-vgbp-lstd")
    static = config.static_settings(cfg)
    env, _ = envs.make("pendulum")
    jagent = agents.make(static, env)
    hp = config.traced_part(cfg, F64)
    hp["env"] = config.env_params(cfg, F64)
    state = jagent.init(jax.random.PRNGKey(0), hp)
    state = state._replace(
        critic=state.critic._replace(theta=jnp.asarray(agent.theta)),
        model=jax_memory(agent.model),
    )
    greedy = jax.jit(jagent.greedy)
    actions = []
    for s in sample_states(np.random.default_rng(6), 20):
        s = np.array([s[0], np.clip(s[1], -15, 15)])
        want = np.asarray(greedy(state, jnp.asarray(s), hp))
        got = agent.greedy(s)
        np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-9)
        actions.append(got[0])
    assert np.std(actions) > 0.1  # a learned, non-trivial policy


def test_learning_improves_over_the_first_trial():
    """One seed, 40 trials (a few seconds): trial 1 is the near-random first swing (about -4700),
    and by trials 20-40 the learned policy swings up (JAX, averaged over seeds: about -1500)."""
    returns = ref.run_vgbp_lstd(0, 40)
    assert returns.shape == (40,)
    assert np.all(returns < 0) and np.all(returns > -100 * (5 * PI**2 + 0.1 * (12 * PI) ** 2 + 9.0))
    assert returns[0] < -3500
    assert returns[19:40].max() > returns[0] + 1500
    assert np.median(returns[19:40]) > returns[0] + 1000


def test_settings_and_timing():
    with pytest.raises(TypeError):
        ref.run_vgbp_lstd(0, 1, no_such_setting=1.0)
    s = ref.make_settings(lam=0.5, steps=10)
    assert s.lam == 0.5 and s.pendulum.steps == 10
    rate = ref.seed_steps_per_second(trials=1, seed=0, steps=20)
    assert rate > 0.0
