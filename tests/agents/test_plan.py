"""The H-step planner (agents/ilqr.py) and the ``vgbp-plan`` agent (agents/plan.py).

On a linear-quadratic problem the planner's first action must be the LQR action, computed here
independently by a NumPy Riccati iteration; its backward pass must give the derivatives of the
planned return, checked by finite differences; with H = 1 the agent must choose VGBP's eq. (42).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr
from clihelp import run_main

from vgbp_jax import agents, config, envs, loop
from vgbp_jax.agents import components, ilqr, vgbp
from vgbp_jax.approx import llr

A = np.array([[1.0, 0.1], [-0.2, 0.95]])
B = np.array([[0.0], [0.1]])
Q = np.array([2.0, 0.5])
P = np.array([0.3])
GAMMA = 0.95


def riccati(a, b, q, p, gamma, sweeps=5000):
    """The discounted LQR solution by value iteration on W(s) = -s^T X s:
    X = Q + gamma A^T X A - gamma^2 A^T X B (P + gamma B^T X B)^-1 B^T X A; u = -L s."""
    x = np.zeros_like(a)
    for _ in range(sweeps):
        m = np.diag(p) + gamma * b.T @ x @ b
        x = (
            np.diag(q)
            + gamma * a.T @ x @ a
            - gamma**2 * a.T @ x @ b @ np.linalg.solve(m, b.T @ x @ a)
        )
    gain = gamma * np.linalg.solve(np.diag(p) + gamma * b.T @ x @ b, b.T @ x @ a)
    return x, gain


def problem(a_max=1e6, step=1.0, mu=0.0):
    f = jnp.float64
    return ilqr.Problem(f(GAMMA), jnp.asarray(Q), jnp.asarray(P), f(a_max), f(step), f(mu))


def linear(s, u):
    return jnp.asarray(A) @ s + jnp.asarray(B) @ u, jnp.asarray(A), jnp.asarray(B)


def quadratic_terminal(x):
    return lambda s: (-2.0 * jnp.asarray(x) @ s, -2.0 * jnp.asarray(x))


@pytest.mark.parametrize("horizon", [1, 3, 12])
def test_first_action_is_the_lqr_action(x64, horizon):
    """With the exact quadratic value -s^T X s at the horizon, the plan's first action is -L s
    for every H, from any starting plan, after one iteration (a Newton step on a quadratic)."""
    x, gain = riccati(A, B, Q, P, GAMMA)
    s0 = jnp.array([0.7, -0.4])
    start = jnp.full((horizon, 1), 0.3)
    u = ilqr.plan(linear, quadratic_terminal(x), s0, start, 1, problem())
    np.testing.assert_allclose(np.asarray(u[0]), -gain @ np.asarray(s0), rtol=1e-9)


def test_a_wrong_terminal_value_moves_the_first_action(x64):
    """The check above can fail: with V = 0 at a short horizon the action is not LQR's."""
    x, gain = riccati(A, B, Q, P, GAMMA)
    s0 = jnp.array([0.7, -0.4])
    u = ilqr.plan(linear, quadratic_terminal(0 * x), s0, jnp.zeros((3, 1)), 1, problem())
    assert abs(float(u[0, 0]) - float((-gain @ np.asarray(s0))[0])) > 1e-3


def planned_return(linearise, terminal_value, s0, actions, gamma):
    """J(u) = sum_t gamma^t r(s_t, u_t) + gamma^H V(s_H), by rolling the plan out."""
    total, s = 0.0, s0
    for t in range(actions.shape[0]):
        total = total + gamma**t * -(
            jnp.sum(jnp.asarray(Q) * s * s) + jnp.sum(jnp.asarray(P) * actions[t] ** 2)
        )
        s = linearise(s, actions[t])[0]
    return total + gamma ** actions.shape[0] * terminal_value(s)


def test_backward_pass_derivatives_match_finite_differences(x64):
    """W_s and W_ss of the backward pass at the optimal plan are the derivatives of the optimal
    planned return in s_0 (central differences of plan-then-evaluate)."""
    x = np.array([[1.5, 0.2], [0.2, 0.4]])  # some quadratic terminal value, not LQR's
    terminal = quadratic_terminal(x)
    horizon, pr = 6, problem()

    def best_return(s0):
        u = ilqr.plan(linear, terminal, s0, jnp.zeros((horizon, 1)), 2, pr)
        return planned_return(linear, lambda s: -s @ jnp.asarray(x) @ s, s0, u, GAMMA)

    s0 = jnp.array([0.3, -0.8])
    u = ilqr.plan(linear, terminal, s0, jnp.zeros((horizon, 1)), 2, pr)
    traj = ilqr.rollout(linear, s0, u)
    _, _, w_s, w_ss = ilqr.backward(traj, *terminal(traj.states[-1]), pr)
    eps = 1e-4
    grad = [(best_return(s0 + eps * e) - best_return(s0 - eps * e)) / (2 * eps) for e in jnp.eye(2)]
    np.testing.assert_allclose(np.asarray(w_s), np.asarray(grad), rtol=1e-6, atol=1e-8)
    hess = jax.hessian(best_return)(s0)
    np.testing.assert_allclose(np.asarray(w_ss), np.asarray(hess), rtol=1e-6, atol=1e-8)


# --- the vgbp-plan agent ---------------------------------------------------------------------


def agent_setup(dtype=None, **overrides):
    base = {"critic.rbf.counts": [6, 6], "model.memory": 200, "model.neighbours": 10}
    base.update(overrides)
    cfg = config.load("pendulum-vgbp-plan", base)
    env, _ = envs.make("pendulum")
    agent = agents.make(config.static_settings(cfg), env)
    hp = config.traced_part(cfg, dtype)
    hp["env"] = config.env_params(cfg, dtype)
    return agent, hp, config.static_settings(cfg)


def learned_state(agent, hp, seed=6):
    """An agent state with a model memory of a noisy nonlinear system and a random critic."""
    state = agent.init(jax.random.PRNGKey(0), hp)
    rng = np.random.default_rng(seed)
    n = 200
    x = np.stack([rng.uniform(-3, 3, n), rng.uniform(-8, 8, n), rng.uniform(-3, 3, n)], axis=1)
    y = np.stack([0.03 * x[:, 1], 0.4 * np.sin(x[:, 0]) - 0.05 * x[:, 1] + 0.3 * x[:, 2]], axis=1)
    y = y + 0.01 * rng.normal(size=y.shape)
    model = llr.LLRMemory(jnp.asarray(x.T), jnp.asarray(y.T), jnp.ones(n, bool), jnp.int32(n))
    critic = state.critic._replace(theta=jnp.asarray(rng.normal(size=36) * 300))
    return state._replace(model=model, critic=critic)


def test_horizon_one_is_vgbps_eq_42(x64):
    """H = 1, one iteration, no candidates, no curvature: the action is eq. (42) with beta^P_a
    of the model's local fit at (s, 0) and dV/ds at its prediction f(s, 0)."""
    agent, hp, static = agent_setup(
        jnp.float64,
        **{"plan.horizon": 1, "plan.iterations": 1, "plan.candidates": 0, "plan.curvature": 0.0},
    )
    state = learned_state(agent, hp)
    model = components.process_model(static, env_pendulum())
    critic = components.make_critic(static, env_pendulum())
    moved = 0
    for s in ([0.3, 1.0], [-0.8, -4.0], [2.5, 6.0], [-3.0, 0.5]):
        s = jnp.asarray(s)
        s1, beta_a = model.predict(state.model, s, jnp.zeros(1), hp)
        dv = critic.gradient(state.critic, s1, hp)
        want = vgbp.greedy_action(dv, beta_a, hp["gamma"], hp["env"].p, hp["env"].a_max)
        got = agent.greedy(state, s, hp)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-10, atol=1e-12)
        moved += abs(float(want[0])) > 1e-3
    assert moved >= 3  # the comparison is not between zeros


def env_pendulum():
    return envs.make("pendulum")[0]


@pytest.mark.slow
def test_greedy_test_trial_carries_the_plan(x64):
    """A greedy test trial threads the planner's state (its warm start) from step to step: its
    actions are those of greedy_step chained, not of the stateless greedy, which restarts from
    the zero plan at every state."""
    agent, hp, _ = agent_setup(jnp.float64, **{"plan.horizon": 4, "plan.candidates": 2})
    state = learned_state(agent, hp)
    env = env_pendulum()
    _, actions, _ = loop.make_rollout(env, agent, 6)(state, hp, 0, jax.random.PRNGKey(0))
    memo, chained, alone = state, [], []
    obs = env.reset(jax.random.PRNGKey(0), hp["env"], 0)[0]
    for _ in range(6):
        a, memo = agent.greedy_step(memo, obs, hp)
        chained.append(np.clip(np.asarray(a), -3, 3))
        alone.append(np.asarray(agent.greedy(state, obs, hp)))
        obs = env.dynamics(obs, a, hp["env"])
    np.testing.assert_allclose(np.asarray(actions), np.stack(chained), rtol=1e-9, atol=1e-12)
    assert np.abs(np.stack(alone) - np.stack(chained)).max() > 1e-2


# --- settings and the command line -----------------------------------------------------------


def test_plan_settings_are_checked():
    """The planner's keys belong to vgbp-plan only, H and the iterations are at least 1, and the
    model's query action (eq. (42)'s a_q) is not one of its keys (the plan says where to query)."""
    with pytest.raises(config.ConfigError, match=r"plan\.horizon"):
        config.load("pendulum-vgbp-plan", {"plan.horizon": 0})
    with pytest.raises(config.ConfigError, match=r"plan\.iterations"):
        config.load("pendulum-vgbp-plan", {"plan.iterations": 0})
    with pytest.raises(config.ConfigError, match="not a setting of algorithm vgbp-lstd"):
        config.load("pendulum-vgbp-lstd", {"plan.horizon": 5})
    with pytest.raises(config.ConfigError, match=r"model\.query_action"):
        config.load("pendulum-vgbp-plan", {"model.query_action": "previous"})
    cfg = config.load("manipulator-vgbp-plan")
    assert cfg["algorithm"] == "vgbp-plan" and cfg["critic.terminal_init"]


@pytest.mark.slow
def test_a_short_run_learns_and_tests_greedily(tmp_path):
    """``vgbp run pendulum-vgbp-plan`` end to end, small: finite returns of the learning and of
    the greedy test trials, none better than the optimum's -749, the greedy trajectory and no
    policy map."""
    out = tmp_path / "run"
    argv = ["run", "pendulum-vgbp-plan", "--seeds", "2", "--trials", "3", "--out", str(out)]
    argv += ["--no-progress", "--set", "greedy_test=true", "--set", "plan.horizon=4"]
    rc, _, err = run_main([*argv, "--set", "plan.candidates=2", "--set", "model.memory=300"])
    assert rc == 0, err
    with xr.open_dataset(out / "results.nc") as ds:
        returns, greedy = ds["returns"].values, ds["greedy_test_returns"].values
        # no policy map: a cold start at every state is not the warm-started policy it follows
        assert "policy" not in ds and "greedy_states" in ds
    assert returns.shape == greedy.shape == (2, 3)
    assert np.isfinite(returns).all() and np.isfinite(greedy).all()
    assert returns.max() < -749 and greedy.max() < -749
