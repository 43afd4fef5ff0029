"""The baselines' update rules against NumPy references of their equations: the LLR critic's TD
error and traces (eqs. (15)-(17)), the MLAC actor step (eqs. (18)-(19)), the Sarsa(lambda) step
and its epsilon schedule (eqs. (10)-(14), (43)), the optax learning rates; short learning runs."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vgbp_jax import agents, config, envs, runner
from vgbp_jax.agents import rates, sarsa
from vgbp_jax.agents.base import Transition
from vgbp_jax.approx import llr
from vgbp_jax.reference import kernels as ref

PERIODIC = np.array([True, False])


def setup(name, dtype=jnp.float64, **overrides):
    cfg = config.load(name, overrides)
    static = config.static_settings(cfg)
    env, _ = envs.make("pendulum")
    agent = agents.make(static, env)
    hp = config.traced_part(cfg, dtype)
    hp["env"] = config.env_params(cfg, dtype)
    hp = jax.tree.map(jnp.asarray, hp)
    return cfg, agent, hp


def random_states(rng, n):
    return np.stack([rng.uniform(-np.pi, np.pi, n), rng.uniform(-10, 10, n)], axis=1)


def critic_memory(rng, n_slots, n_valid):
    x = np.zeros((n_slots, 2))
    y = np.zeros(n_slots)
    x[:n_valid] = random_states(rng, n_valid)
    y[:n_valid] = -100 - 50 * np.cos(x[:n_valid, 0]) + rng.normal(0, 5, n_valid)
    mem = llr.LLRMemory(
        jnp.asarray(x.T), jnp.asarray(y[None]), jnp.arange(n_slots) < n_valid, jnp.int32(n_valid)
    )
    return mem, x, y


def np_value(x, y, n_valid, s, k, w, ridge):
    """V(s) and the neighbours by the NumPy reference LLR (eqs. (20)-(22), (33))."""
    idx = ref.llr_nearest(x[:n_valid], s, w, k, PERIODIC)
    beta = ref.llr_fit(ref.llr_offsets(x[idx], s, PERIODIC), y[idx, None], ridge)
    return beta[0, -1], beta[0, :2], idx


@pytest.mark.parametrize("n_valid", [5, 60])
@pytest.mark.parametrize("insert", ["target", "eligible"])
def test_llr_critic_step_matches_numpy(x64, rng, n_valid, insert):
    """One VGBP-LLR step: V(s_k) looked up when acting, the TD error (15), replacing traces over
    the K neighbours of s_k (16), the value step (17), and the new sample (s_k | V(s_k) + delta),
    or with ``critic.insert = "eligible"`` (s_k | V(s_k) + alpha delta) as in [6]'s code."""
    n_slots, k, alpha, lam, gamma, ridge = 80, 20, 0.1, 0.65, 0.97, 1e-2
    cfg, agent, hp = setup(
        "pendulum-vgbp-llr",
        **{
            "critic.memory": n_slots,
            "model.memory": 50,
            "critic.ridge": ridge,
            "critic.insert": insert,
        },
    )
    w = np.array(cfg["critic.scaling"])
    state = agent.init(jax.random.PRNGKey(0), hp)
    mem, x, y = critic_memory(rng, n_slots, n_valid)
    trace0 = np.where(np.arange(n_slots) < n_valid, rng.uniform(0, 1, n_slots), 0.0)
    state = state._replace(critic=state.critic._replace(memory=mem, trace=jnp.asarray(trace0)))
    s, s_next = random_states(rng, 2)
    noise = agent.draw(jax.random.PRNGKey(1), hp)
    _, state = agent.act(state, jnp.asarray(s), noise, jnp.int32(1), hp)
    r = -37.5
    tr = Transition(
        jnp.asarray(s), jnp.asarray([0.7]), jnp.asarray(r), jnp.asarray(s_next), 0.0, 1.0
    )
    state = agent.observe(state, tr, noise, hp)

    v, _, idx = np_value(x, y, n_valid, s, k, w, ridge)
    v_next, _, _ = np_value(x, y, n_valid, s_next, k, w, ridge)
    delta = r + gamma * v_next - v  # eq. (15)
    trace = gamma * lam * trace0
    trace[idx] = 1.0  # eq. (16), replacing
    y_ref = y + alpha * delta * trace  # eq. (17)
    # the visit's sample, in the next free slot
    y_ref[n_valid] = v + (alpha if insert == "eligible" else 1.0) * delta
    trace[n_valid] = 1.0
    got = state.critic
    np.testing.assert_allclose(np.asarray(got.memory.y[0]), y_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(got.trace), trace, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(got.memory.x[:, n_valid]), s)
    assert int(got.memory.count) == n_valid + 1
    # Traces restart at the end of a trial.
    ended = agent.end_of_trial(state, tr, hp)
    assert float(jnp.abs(ended.critic.trace).max()) == 0.0


def test_llr_critic_terminal_and_masked_steps(x64, rng):
    """A terminal s_{k+1} is not bootstrapped from; a masked step changes nothing."""
    _, agent, hp = setup("pendulum-vgbp-llr", **{"critic.memory": 80, "model.memory": 50})
    state = agent.init(jax.random.PRNGKey(0), hp)
    mem, _, _ = critic_memory(rng, 80, 40)
    state = state._replace(critic=state.critic._replace(memory=mem))
    s, s_next = random_states(rng, 2)
    noise = agent.draw(jax.random.PRNGKey(1), hp)
    _, state = agent.act(state, jnp.asarray(s), noise, jnp.int32(1), hp)
    v = float(state.critic.value)
    tr = Transition(
        jnp.asarray(s), jnp.asarray([0.0]), jnp.asarray(-10.0), jnp.asarray(s_next), 0.0, 1.0
    )
    terminal = agent.observe(state, tr._replace(terminal=1.0, mask=1.0), noise, hp)
    assert float(terminal.critic.memory.y[0, 40]) == pytest.approx(-10.0)  # V + delta = r
    assert float(terminal.critic.memory.y[0, 40]) != pytest.approx(v)
    masked = agent.observe(state, tr._replace(terminal=0.0, mask=0.0), noise, hp)
    for a, b in zip(jax.tree.leaves(masked.critic), jax.tree.leaves(state.critic), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(masked.model.count) == int(state.model.count)


def linear_memory(n_in, n_out, coef, n, rng, n_slots=None, low=-1.0, high=1.0):
    """An LLR memory holding exact samples of the affine map y = coef @ x + 1."""
    x = rng.uniform(low, high, (n, n_in))
    y = x @ coef.T + 1.0
    n_slots = n_slots or n
    xs, ys = np.zeros((n_in, n_slots)), np.zeros((n_out, n_slots))
    xs[:, :n], ys[:, :n] = x.T, y.T
    valid = jnp.arange(n_slots) < n
    return llr.LLRMemory(jnp.asarray(xs), jnp.asarray(ys), valid, jnp.int32(n))


MLAC_OF_6 = {  # the actor-update details of the MLAC code of [6] (agents/mlac.py)
    "eq19": {},
    "reward term": {"actor.reward_term": True},
    "reward term, applied action stored": {"actor.reward_term": True, "actor.store": "applied"},
    "reward term, saturated": {"actor.reward_term": True, "actor.saturation_margin": 0.01},
}


@pytest.mark.parametrize("variant", list(MLAC_OF_6))
def test_mlac_actor_step_matches_eqs_18_19(x64, rng, variant):
    """With an affine critic (slope c) and an affine model (input column b), eq. (19) gives
    g = (c @ b) per action; eq. (18) moves the K actor neighbours of s_k by alpha_a g (clipped)
    and the visit stores sat(pi(s_k) + alpha_a g). With the reward term g = -2 P pi(s_k) +
    gamma c @ b; with pi(s_k) beyond the saturation margin the model slope counts as 0; with
    the applied action stored the new sample is sat(a_k + alpha_a g)."""
    n_actor, k_a, alpha_a = 40, 9, 0.04
    options = MLAC_OF_6[variant]
    cfg, agent, hp = setup(
        "pendulum-mlac",
        **{
            "critic.memory": 300,
            "model.memory": 300,
            "actor.memory": n_actor,
            "critic.ridge": 1e-8,
            "model.ridge": 1e-8,
            **options,
        },
    )
    c = np.array([[30.0, -4.0]])  # dV/ds of the critic
    b = np.array([[0.01, 0.02, 0.013], [0.5, 0.9, 0.88]])  # d(s' - s)/d[theta, theta_dot, a]
    state = agent.init(jax.random.PRNGKey(0), hp)
    critic_mem = linear_memory(2, 1, c, 300, rng, low=-0.5, high=0.5)
    model_mem = linear_memory(3, 2, b, 300, rng, low=-0.5, high=0.5)
    x_a = rng.uniform(-0.5, 0.5, (n_actor - 10, 2))
    a_stored = rng.uniform(-2.9, 2.9, n_actor - 10)
    a_stored[:3] = 2.99  # saturate after the step
    actor_mem = llr.LLRMemory(
        jnp.asarray(np.concatenate([x_a.T, np.zeros((2, 10))], 1)),
        jnp.asarray(np.concatenate([a_stored, np.zeros(10)])[None]),
        jnp.arange(n_actor) < n_actor - 10,
        jnp.int32(n_actor - 10),
    )
    state = state._replace(
        critic=state.critic._replace(memory=critic_mem),
        model=model_mem,
        actor=state.actor._replace(memory=actor_mem),
    )
    s, a = np.array([0.05, 0.1]), np.array([0.3])
    s_next = s + b @ np.concatenate([s, a]) + 1.0  # on the model, so its new sample fits
    noise = agent.draw(jax.random.PRNGKey(3), hp)
    _, state1 = agent.act(state, jnp.asarray(s), noise, jnp.int32(1), hp)
    tr = Transition(
        jnp.asarray(s), jnp.asarray(a), jnp.asarray(-1.0), jnp.asarray(s_next), 0.0, 1.0
    )
    state2 = agent.observe(state1, tr, noise, hp)

    w = np.array(cfg["actor.scaling"])
    idx = ref.llr_nearest(x_a, s, w, k_a, PERIODIC)
    pi_s = ref.llr_fit(ref.llr_offsets(x_a[idx], s, PERIODIC), a_stored[idx, None], 1e-6)[0, -1]
    slope = float(c[0] @ b[:, 2])  # dV/ds beta^P_a
    saturated = abs(pi_s) > cfg["actor.saturation_margin"] * 3.0
    assert saturated == (variant == "reward term, saturated")
    slope = 0.0 if saturated else slope
    g = -2.0 * pi_s + cfg["gamma"] * slope if cfg["actor.reward_term"] else slope  # eq. (19)
    want = np.concatenate([a_stored, np.zeros(10)])
    want[idx] = np.clip(want[idx] + alpha_a * g, -3, 3)  # eq. (18)
    new = a[0] if cfg["actor.store"] == "applied" else pi_s
    want[n_actor - 10] = np.clip(new + alpha_a * g, -3, 3)
    got = np.asarray(state2.actor.memory.y[0])
    assert float(state1.actor.action[0]) == pytest.approx(pi_s, rel=1e-6)
    # (1e-5: the smallest valid ridges, 1e-8, bias the affine fits that little)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert np.sum(got != np.concatenate([a_stored, np.zeros(10)])) == k_a + 1


def test_sarsa_epsilon_schedule():
    """Eq. (43): epsilon = max(0.1, 0.96^(trial - 1))."""
    trials = np.arange(1, 121)
    got = np.asarray(sarsa.epsilon(jnp.asarray(trials, jnp.float32), 0.1, 0.96))
    np.testing.assert_allclose(got, np.maximum(0.1, 0.96 ** (trials - 1.0)), rtol=1e-5)
    assert got[0] == 1.0 and got[-1] == pytest.approx(0.1)


def sarsa_numpy(phis, acts, rewards, terminal, alpha, gamma, lam, n_actions, replacing=False):
    """Eqs. (10), (13), (14) step by step: theta_{a} . phi per action, accumulating traces (or
    replacing ones, each capped at the current activation: e = max(lambda gamma e, dQ/dtheta))."""
    p = phis.shape[1]
    theta = np.zeros((n_actions, p))
    e = np.zeros_like(theta)
    for k in range(len(rewards)):
        q = theta[acts[k]] @ phis[k]
        q_next = 0.0 if terminal[k] else theta[acts[k + 1]] @ phis[k + 1]
        delta = rewards[k] + gamma * q_next - q
        grad = np.zeros_like(theta)
        grad[acts[k]] = phis[k]
        e = np.maximum(lam * gamma * e, grad) if replacing else lam * gamma * e + grad
        theta = theta + alpha * delta * e
    return theta


@pytest.mark.parametrize("trace", ["accumulating", "replacing"])
def test_sarsa_steps_match_numpy(x64, rng, trace):
    """Acting and observing along a random state sequence reproduces the NumPy Sarsa(lambda)
    loop on the actions the agent picked, including a terminal last step."""
    counts = [6, 6]
    cfg, agent, hp = setup("pendulum-sarsa", **{"critic.rbf.counts": counts, "critic.trace": trace})
    grid = ref.make_rbf_grid(counts, cfg["critic.rbf.low"], cfg["critic.rbf.high"], PERIODIC)
    state = agent.init(jax.random.PRNGKey(0), hp)
    states = random_states(rng, 31)
    rewards = -rng.uniform(0, 50, 30)
    terminal = np.zeros(30)
    terminal[-1] = 1.0
    acts = []
    noise = agent.draw(jax.random.PRNGKey(0), hp)
    a, state = agent.act(state, jnp.asarray(states[0]), noise, jnp.int32(0), hp)
    acts.append(int(np.argmin(np.abs(np.asarray(cfg["actions"]) - float(a[0])))))
    for k in range(30):
        tr = Transition(
            jnp.asarray(states[k]),
            a,
            jnp.asarray(rewards[k]),
            jnp.asarray(states[k + 1]),
            jnp.asarray(terminal[k]),
            jnp.asarray(1.0),
        )
        state = agent.observe(state, tr, noise, hp)
        noise = agent.draw(jax.random.PRNGKey(k + 1), hp)
        a, state = agent.act(state, jnp.asarray(states[k + 1]), noise, jnp.int32(k + 1), hp)
        acts.append(int(np.argmin(np.abs(np.asarray(cfg["actions"]) - float(a[0])))))
    phis = np.stack([ref.rbf_features(s, grid) for s in states])
    want = sarsa_numpy(phis, acts, rewards, terminal, 0.5, 0.97, 0.85, 3, trace == "replacing")
    np.testing.assert_allclose(np.asarray(state.theta), want, rtol=1e-9, atol=1e-9)
    assert np.abs(want).max() > 1.0
    assert len(set(acts)) > 1  # epsilon = 1 in the first trial: random actions


def test_sarsa_greedy_picks_the_best_action(x64):
    _, agent, hp = setup("pendulum-sarsa", **{"critic.rbf.counts": [6, 6]})
    state = agent.init(jax.random.PRNGKey(0), hp)
    theta = np.zeros((3, 36))
    theta[2] = 1.0
    state = state._replace(theta=jnp.asarray(theta))
    assert float(agent.greedy(state, jnp.asarray([0.3, 1.0]), hp)[0]) == 3.0
    theta[0] = 2.0
    state = state._replace(theta=jnp.asarray(theta))
    assert float(agent.greedy(state, jnp.asarray([0.3, 1.0]), hp)[0]) == -3.0


def test_learning_rate_schedules(x64):
    """``constant`` steps by alpha; ``polynomial`` by optax's polynomial decay to alpha * end."""
    hp = {"alpha": 0.5, "schedule_end": 0.1, "schedule_power": 2.0}
    params = jnp.zeros(3)
    tx = rates.transformation(hp, "constant", 10)
    opt = tx.init(params)
    p1, opt = rates.ascend(tx, params, jnp.ones(3), opt)
    np.testing.assert_allclose(np.asarray(p1), 0.5)
    tx = rates.transformation(hp, "polynomial", 10)
    opt = tx.init(params)
    steps = []
    p = params
    for _ in range(14):
        p_new, opt = rates.ascend(tx, p, jnp.ones(3), opt)
        steps.append(float(p_new[0] - p[0]))
        p = p_new
    k = np.minimum(np.arange(14), 10)
    want = (0.5 - 0.05) * (1 - k / 10) ** 2 + 0.05
    np.testing.assert_allclose(steps, want, rtol=1e-6)  # optax counts in int32/float32
    with pytest.raises(ValueError, match="schedule"):
        rates.transformation(hp, "cyclic", 10)


@pytest.mark.parametrize(
    ("name", "overrides", "trials", "gain"),
    [
        ("pendulum-sarsa", {}, 80, 1500.0),
        ("pendulum-vgbp-llr", {"critic.memory": 1000, "model.memory": 1500}, 40, 1000.0),
    ],
)
def test_short_runs_learn(name, overrides, trials, gain):
    """A few seeds improve clearly on their first trials (the learning-quality figures come from
    the 20-seed runs in the README)."""
    cfg = config.load(name, {"seeds": 3, "trials": trials, **overrides})
    res = runner.run(cfg)
    first = res.returns[:, :5].mean()
    last = res.returns[:, -10:].mean()
    assert np.isfinite(res.returns).all()
    assert last > first + gain, (first, last)


def test_algorithm_keys_are_checked():
    """A key of another algorithm is refused with a line naming the algorithm."""
    with pytest.raises(config.ConfigError, match="not a setting of algorithm sarsa"):
        config.load("pendulum-sarsa", {"critic.a0": 0.5})
    with pytest.raises(config.ConfigError, match="actions"):
        config.load("pendulum-sarsa", {"actions": [-3.0, 0.0, 4.0]})
    with pytest.raises(config.ConfigError, match=r"actor\.neighbours"):
        config.load("pendulum-mlac", {"actor.neighbours": 50, "actor.memory": 40})
    with pytest.raises(config.ConfigError, match="schedule"):
        config.load("pendulum-mlac", {"actor.schedule": "cyclic"})
    cfg = config.load("pendulum-mlac", {"critic.schedule": "polynomial"})
    assert cfg["critic.schedule"] == "polynomial"
    assert math.isclose(cfg["actor.alpha"], 0.04)
