"""VGBP action selection, eqs. (29)-(31) and (42), exploration, and the VGBP-LSTD agent's steps."""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import optimize

from vgbp_jax import agents, config, envs
from vgbp_jax.agents import components, vgbp
from vgbp_jax.agents.base import Transition, explore
from vgbp_jax.approx import llr

PI = math.pi
Q_DIAG = np.array([5.0, 0.1])


def q_approx_np(a, s, v, dv_ds, beta_a, gamma, p):
    """Eq. (29) with the reward (41): R(s, a) + gamma (V(s) + dV/ds beta_a a)."""
    a = np.atleast_1d(a)
    reward = -(s @ (Q_DIAG * s)) - a @ (p * a)
    return reward + gamma * (v + dv_ds @ beta_a @ a)


def argmax_np(s, v, dv_ds, beta_a, gamma, p, a_max):
    """Numerical maximisation of eq. (29) over the box [-a_max, a_max]^n_a."""
    n_a = beta_a.shape[1]
    if n_a == 1:
        res = optimize.minimize_scalar(
            lambda a: -q_approx_np(a, s, v, dv_ds, beta_a, gamma, p),
            bounds=(-a_max, a_max),
            method="bounded",
            options=dict(xatol=1e-10),
        )
        return np.array([res.x])
    res = optimize.minimize(
        lambda a: -q_approx_np(a, s, v, dv_ds, beta_a, gamma, p),
        np.zeros(n_a),
        bounds=[(-a_max, a_max)] * n_a,
        method="L-BFGS-B",
        options=dict(ftol=1e-15, gtol=1e-12),
    )
    return res.x


def greedy_cases():
    rng = np.random.default_rng(3)
    cases = []
    for _ in range(12):
        dv_ds = rng.normal(size=2) * [200.0, 20.0]
        beta_a = rng.normal(size=(2, 1)) * [[0.01], [0.9]]
        cases.append((dv_ds, beta_a, 0.97, np.array([1.0])))
    cases.append((np.array([0.0, 0.0]), np.array([[0.013], [0.88]]), 0.97, np.array([1.0])))
    cases.append((np.array([10.0, 500.0]), np.array([[0.013], [0.88]]), 0.97, np.array([1.0])))
    cases.append((np.array([10.0, -500.0]), np.array([[0.013], [0.88]]), 0.97, np.array([1.0])))
    cases.append((np.array([3.0, 2.0]), np.array([[0.013], [0.88]]), 0.9, np.array([0.25])))
    cases.append((np.array([30.0, 2.0]), np.array([[0.5], [0.88]]), 0.5, np.array([4.0])))
    return cases


@pytest.mark.parametrize(("dv_ds", "beta_a", "gamma", "p"), greedy_cases())
def test_greedy_action_maximises_eq_29(dv_ds, beta_a, gamma, p):
    s = np.array([2.5, -3.0])
    v = -123.0
    got = np.asarray(
        vgbp.greedy_action(
            jnp.asarray(dv_ds, jnp.float32),
            jnp.asarray(beta_a, jnp.float32),
            jnp.float32(gamma),
            jnp.asarray(p, jnp.float32),
            jnp.float32(3.0),
        )
    )
    assert got.shape == (1,)
    want = argmax_np(s, v, dv_ds, beta_a, gamma, p, 3.0)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    # and it is at least as good as every action on a dense grid
    grid = np.linspace(-3, 3, 6001)
    best = max(q_approx_np(a, s, v, dv_ds, beta_a, gamma, p) for a in grid)
    assert q_approx_np(got, s, v, dv_ds, beta_a, gamma, p) >= best - 1e-6 * abs(best)


def test_greedy_action_saturation_cases_are_covered():
    sat = [abs(0.5 * g * (d @ b).item() / p.item()) > 3.0 for d, b, g, p in greedy_cases()]
    assert any(sat) and not all(sat)


def test_greedy_action_two_dimensional():
    rng = np.random.default_rng(4)
    for _ in range(5):
        dv_ds = rng.normal(size=4) * 10
        beta_a = rng.normal(size=(4, 2))
        p = np.array([2.0, 0.5])
        got = np.asarray(
            vgbp.greedy_action(
                jnp.asarray(dv_ds), jnp.asarray(beta_a), jnp.float32(0.97), jnp.asarray(p), 0.1
            )
        )
        want = argmax_np(np.array([0.1, 0.2]), -5.0, dv_ds, beta_a, 0.97, p, 0.1)
        np.testing.assert_allclose(got, want, atol=1e-6)
        # with diagonal P, eq. (29) is separable over the action components
        for j in range(2):
            g = dv_ds @ beta_a[:, j]
            res = optimize.minimize_scalar(
                lambda a, g=g, pj=p[j]: pj * a * a - 0.97 * g * a,
                bounds=(-0.1, 0.1),
                method="bounded",
                options=dict(xatol=1e-12),
            )
            assert got[j] == pytest.approx(res.x, abs=1e-6)


# --- exploration, eq. (31) -----------------------------------------------------------------------


def _z(key, n=1):
    """The standard normal draw that explore() scales by sigma."""
    return jax.random.normal(jax.random.PRNGKey(key), (n,), jnp.float32)


def _explore(a, key, k, sigma=1.0, every=3, a_max=3.0):
    return np.asarray(
        explore(
            jnp.asarray(a, jnp.float32),
            _z(key, len(np.atleast_1d(a))),
            jnp.int32(k),
            jnp.float32(sigma),
            jnp.int32(every),
            jnp.float32(a_max),
        )
    )


def test_explore_only_every_third_step():
    a = np.array([0.4], np.float32)
    for k in range(12):
        out = _explore(a, 7, k)
        if k % 3 == 0:
            assert out[0] != pytest.approx(0.4, abs=1e-6), k
        else:
            np.testing.assert_array_equal(out, a)


@pytest.mark.parametrize("every", [1, 2, 5])
def test_explore_every_n(every):
    for k in range(10):
        noisy = _explore([0.0], 11 + k, k, every=every, a_max=100.0)[0] != 0.0
        assert noisy == (k % every == 0), (every, k)


def test_explore_noise_statistics_and_scale():
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    z = jax.vmap(lambda key: jax.random.normal(key, (1,)))(keys)
    fn = jax.vmap(lambda z: explore(jnp.zeros(1), z, jnp.int32(0), 1.0, 3, 100.0))
    eps = np.asarray(fn(z))[:, 0]
    assert abs(eps.mean()) < 0.06
    assert eps.std() == pytest.approx(1.0, rel=0.05)
    fn2 = jax.vmap(lambda z: explore(jnp.zeros(1), z, jnp.int32(0), 2.5, 3, 100.0))
    np.testing.assert_allclose(np.asarray(fn2(z))[:, 0], 2.5 * eps, rtol=1e-5, atol=1e-6)


def test_explore_clips_to_the_action_bounds():
    for k in range(9):
        assert _explore([10.0], k, k)[0] == 3.0
        assert _explore([-10.0], k, k)[0] == -3.0
        out = _explore([2.9], k, k, sigma=5.0)[0]
        assert -3.0 <= out <= 3.0
    keys = jax.random.split(jax.random.PRNGKey(1), 500)
    z = jax.vmap(lambda key: jax.random.normal(key, (1,)))(keys)
    out = np.asarray(jax.vmap(lambda z: explore(jnp.full(1, 2.5), z, jnp.int32(0), 3.0, 3, 3.0))(z))
    assert out.max() == 3.0 and out.min() >= -3.0
    assert np.mean(out == 3.0) > 0.3  # 2.5 + N(0, 9) > 3 in about 43% of draws


def test_explore_sigma_zero_is_noise_free():
    for k in range(6):
        np.testing.assert_array_equal(_explore([1.25], k, k, sigma=0.0), [1.25])
        np.testing.assert_array_equal(_explore([4.0], k, k, sigma=0.0), [3.0])


# --- the VGBP-LSTD agent -------------------------------------------------------------------------

COUNTS = [6, 6]


def agent_setup(dtype=None, **overrides):
    base = {"critic.rbf.counts": COUNTS, "model.memory": 200, "model.neighbours": 10}
    base.update(overrides)
    cfg = config.load("pendulum-vgbp-lstd", base)
    static = config.static_settings(cfg)
    env, _ = envs.make("pendulum")
    agent = agents.make(static, env)
    hp = config.traced_part(cfg, dtype)
    hp["env"] = config.env_params(cfg, dtype)
    return cfg, agent, hp


def wrap_np(x):
    return np.mod(np.asarray(x, np.float64) + np.pi, 2.0 * np.pi) - np.pi


def features_np(s):
    """Eqs. (24)-(25) on the 6 x 6 grid over [-pi, pi) (periodic) x [-25, 25]."""
    h = np.array([2 * PI / 6, 50 / 5])
    axes = [-PI + h[0] * np.arange(6), np.linspace(-25, 25, 6)]
    b = (h / 2) ** 2 / (2 * np.log(2))
    c = np.array(list(itertools.product(*axes)))
    d = np.asarray(s, np.float64) - c
    d[:, 0] = wrap_np(d[:, 0])
    phibar = np.exp(-0.5 * np.sum(d * d / b, axis=1))
    return phibar / phibar.sum()


def value_gradient_np(theta, s, eps=1e-6):
    s = np.asarray(s, np.float64)
    out = []
    for d in range(2):
        e = np.zeros(2)
        e[d] = eps
        out.append((theta @ features_np(s + e) - theta @ features_np(s - e)) / (2 * eps))
    return np.array(out)


def test_agent_observe_stores_wrapped_state_difference():
    _, agent, hp = agent_setup()
    state = agent.init(jax.random.PRNGKey(0), hp)
    tr = Transition(
        s=jnp.asarray([PI - 0.01, 2.0]),
        a=jnp.asarray([1.5]),
        r=jnp.float32(-1.0),
        s_next=jnp.asarray([-PI + 0.02, 2.5]),
        terminal=jnp.float32(0.0),
        mask=jnp.float32(1.0),
    )
    state = agent.observe(state, tr, agent.draw(jax.random.PRNGKey(1), hp), hp)
    m = state.model
    assert int(m.count) == 1
    x0 = np.asarray(m.x)[:, 0]
    y0 = np.asarray(m.y)[:, 0]
    np.testing.assert_allclose(x0, [PI - 0.01, 2.0, 1.5], rtol=1e-6)
    np.testing.assert_allclose(y0, [0.03, 0.5], atol=1e-5)  # not -2 pi + 0.03
    # a masked step (after the end of a trial) stores nothing
    state2 = agent.observe(
        state, tr._replace(mask=jnp.float32(0.0)), agent.draw(jax.random.PRNGKey(2), hp), hp
    )
    assert int(state2.model.count) == 1


def test_agent_greedy_uses_the_model_action_jacobian(x64):
    """With a model memory of an affine system, beta^P_a is its action column and the greedy
    action is eq. (42) with dV/ds of the RBF critic."""
    # a negligible ridge, so that the LLR fit of the affine data is exact
    _, agent, hp = agent_setup(jnp.float64, **{"model.ridge": 1e-8})
    state = agent.init(jax.random.PRNGKey(0), hp)
    rng = np.random.default_rng(6)
    theta = rng.normal(size=36) * 100
    bmat = np.array([[0.9, 0.02, 0.013], [-3.5, 0.95, 0.88]])  # d(s' - s)/d[theta, theta_dot, a]
    n = 200
    x = np.stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-8, 8, n), rng.uniform(-3, 3, n)], axis=1)
    y = x @ bmat.T + np.array([0.01, -0.2])
    model = llr.LLRMemory(jnp.asarray(x.T), jnp.asarray(y.T), jnp.ones(n, bool), jnp.int32(n))
    critic = state.critic._replace(theta=jnp.asarray(theta))
    state = state._replace(model=model, critic=critic)
    for s in ([0.3, 1.0], [-0.8, -4.0], [1.2, 6.0], [0.0, 0.0]):
        got = np.asarray(agent.greedy(state, jnp.asarray(s), hp))
        g = value_gradient_np(theta, s) @ bmat[:, 2]
        want = np.clip(0.5 * 0.97 * g / 1.0, -3.0, 3.0)
        assert got.shape == (1,)
        assert got[0] == pytest.approx(want, rel=1e-5, abs=1e-6), s
        assert abs(want) > 1e-3
        # act() explores only on steps k % 3 == 0
        for k in (1, 2, 4):
            a, _ = agent.act(state, jnp.asarray(s), agent.draw(jax.random.PRNGKey(k), hp), k, hp)
            a = np.asarray(a)
            np.testing.assert_allclose(a, got, rtol=1e-12)
        a, _ = agent.act(state, jnp.asarray(s), agent.draw(jax.random.PRNGKey(0), hp), 3, hp)
        a = np.asarray(a)
        assert abs(a[0] - got[0]) > 1e-6 or abs(got[0]) == 3.0


def test_agent_end_of_trial_is_lstd_over_the_trajectory(x64):
    """Eqs. (36)-(39) per step in NumPy over two trials of a trajectory, with the NumPy RBFs."""
    _, agent, hp = agent_setup(jnp.float64)
    state = agent.init(jax.random.PRNGKey(0), hp)
    rng = np.random.default_rng(8)
    gamma, lam, t = 0.97, 0.3, 100
    a_ref = 0.5 * np.eye(36)
    b_ref = np.zeros(36)
    for _trial in range(2):
        s = np.stack(
            [wrap_np(PI + np.cumsum(rng.normal(0, 0.2, t + 1))), rng.normal(0, 8, t + 1)], 1
        )
        r = -rng.uniform(0, 50, t)
        traj = Transition(
            s=jnp.asarray(s[:-1]),
            a=jnp.zeros((t, 1)),
            r=jnp.asarray(r),
            s_next=jnp.asarray(s[1:]),
            terminal=jnp.zeros(t),
            mask=jnp.ones(t),
        )
        state = agent.end_of_trial(state, traj, hp)
        e = np.zeros(36)
        for k in range(t):
            phi, phi_next = features_np(s[k]), features_np(s[k + 1])
            e = lam * gamma * e + phi
            a_ref += np.outer(e, phi - gamma * phi_next)
            b_ref += e * r[k]
        want = np.linalg.solve(a_ref, b_ref)
        got = np.asarray(state.critic.theta)
        np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-7 * np.abs(want).max())


@pytest.mark.parametrize("query_action", ["zero", "previous"])
def test_agent_queries_the_model_at_the_configured_action(query_action, x64):
    """A model that is quadratic in the action, s'_2 - s_2 = 0.4 a^2: its local slope in a is
    0.8 a_q, so the greedy action depends on the action the model is queried at (0, or a_k)."""
    if "model.query_action" not in config.schema():
        pytest.skip("no model.query_action setting")
    thetas, vels, acts = [0.2, 0.3, 0.4], [0.0, 1.0, 2.0], np.linspace(-3, 3, 25)
    x = np.array(list(itertools.product(thetas, vels, acts)))
    y = np.stack([np.zeros(len(x)), 0.4 * x[:, 2] ** 2], axis=1)
    overrides = {"model.memory": len(x), "model.neighbours": 27, "model.ridge": 1e-8}
    _, agent, hp = agent_setup(jnp.float64, **overrides, **{"model.query_action": query_action})
    state = agent.init(jax.random.PRNGKey(0), hp)
    s = np.array([0.3, 1.0])
    tr = Transition(
        s=jnp.asarray([0.25, 0.9]),
        a=jnp.asarray([2.0]),
        r=jnp.asarray(-1.0),
        s_next=jnp.asarray(s),
        terminal=jnp.asarray(0.0),
        mask=jnp.asarray(1.0),
    )
    state = agent.observe(state, tr, agent.draw(jax.random.PRNGKey(1), hp), hp)  # a_k = 2
    model = llr.LLRMemory(
        jnp.asarray(x.T), jnp.asarray(y.T), jnp.ones(len(x), bool), jnp.int32(len(x))
    )
    theta = np.random.default_rng(9).normal(size=36)
    g = value_gradient_np(theta, s)[1]
    theta *= 1.5 / (0.5 * 0.97 * 0.8 * 2.0 * g)  # the greedy action at a_q = 2 is then 1.5
    state = state._replace(model=model, critic=state.critic._replace(theta=jnp.asarray(theta)))
    got = float(agent.greedy(state, jnp.asarray(s), hp)[0])
    want = 0.0 if query_action == "zero" else 1.5
    assert got == pytest.approx(want, abs=1e-6)


def test_exact_model_is_the_simulators_jacobian_by_finite_differences(x64):
    """``model.kind = "exact"``: beta^P_a (and the greedy action from it) is the finite-difference
    slope of the simulator's next state in the action, and the prediction its next state; the
    memory stays empty. Across the wrap at +-pi the state difference is the small one."""
    _, agent, hp = agent_setup(jnp.float64, **{"model.kind": "exact"})
    state = agent.init(jax.random.PRNGKey(0), hp)
    env, _ = envs.make("pendulum")
    rng = np.random.default_rng(3)
    theta = rng.normal(size=36) * 100
    state = state._replace(critic=state.critic._replace(theta=jnp.asarray(theta)))
    model = components.exact_model(env)
    for s in ([0.3, 1.0], [PI - 0.001, 8.0], [-2.0, -12.0]):
        s = np.asarray(s)
        eps = 1e-6
        step = [
            np.asarray(env.dynamics(jnp.asarray(s), jnp.asarray([e]), hp["env"]))
            for e in (-eps, eps)
        ]
        diff = step[1] - step[0]
        diff[0] = wrap_np(diff[0])
        slope = diff / (2 * eps)
        beta_a = np.asarray(model.input_jacobian(state.model, jnp.asarray(s), jnp.zeros(1), hp))
        np.testing.assert_allclose(beta_a[:, 0], slope, rtol=1e-5)
        s_q, _ = model.predict(state.model, jnp.asarray(s), jnp.zeros(1), hp)
        want_next = np.asarray(env.dynamics(jnp.asarray(s), jnp.zeros(1), hp["env"]))
        np.testing.assert_allclose(s_q, want_next, atol=1e-9)
        want = np.clip(0.5 * 0.97 * (value_gradient_np(theta, s) @ slope), -3.0, 3.0)
        assert float(agent.greedy(state, jnp.asarray(s), hp)[0]) == pytest.approx(want, rel=1e-5)
    tr = Transition(
        s=jnp.asarray([0.1, 0.0]),
        a=jnp.asarray([1.0]),
        r=jnp.float64(-1.0),
        s_next=jnp.asarray([0.1, 0.5]),
        terminal=jnp.float64(0.0),
        mask=jnp.float64(1.0),
    )
    after = agent.observe(state, tr, agent.draw(jax.random.PRNGKey(1), hp), hp)
    assert int(after.model.count) == 0
