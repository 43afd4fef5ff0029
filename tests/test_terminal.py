"""Terminal states inside fixed-length scans (the manipulator): a trial that ends early is inert
for its remaining steps, seeds that stop at different steps share one program, and the summary
reports the fraction of trials that ended outside the operating range."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from vgbp_jax import config, results, runner

TINY = {
    "seeds": 3,
    "trials": 4,
    "model.memory": 3000,
    "model.neighbours": 20,
    "env.angle_limit": 1.02,  # the corners lie at 1 rad: exploration soon leaves the range
    "explore.sigma": 0.1,
}


def test_early_terminations_are_masked_per_seed():
    cfg = config.load("manipulator-vgbp-lstd", TINY)
    res = runner.run(cfg)
    assert res.terminated.shape == (3, 4)
    assert res.terminated.any(), "the tiny range should end some trials early"
    # Every stored model sample is a step that happened: a terminated trial stored fewer than
    # its 200 steps, and after the terminal step nothing more (the memory is not full yet).
    count = np.asarray(res.final_state.model.count)
    steps = res.program.steps
    assert np.all(count <= 4 * steps)
    for seed in range(3):
        if res.terminated[seed].any():
            assert count[seed] < 4 * steps
        else:
            assert count[seed] == 4 * steps
    # Returns of terminated trials carry the penalty once, not once per remaining step.
    penalty = cfg["env.penalty"]
    assert np.all(res.returns[res.terminated] > -2.0 * penalty - 200 * 300.0)
    assert np.all(res.returns[res.terminated] <= -penalty)


def test_terminal_fraction_counts_the_last_fifth():
    terminated = np.zeros((4, 10), bool)
    terminated[0, -1] = True
    terminated[1, 0] = True  # outside the last 20%
    assert results.terminal_fraction(terminated) == 1 / 8
    assert results.terminal_fraction(None) == 0.0


@pytest.mark.slow
def test_greedy_trajectories_stop_at_a_terminal_state():
    cfg = config.load("manipulator-vgbp-lstd", {**TINY, "trials": 2})
    res = runner.run(cfg)
    ev = runner.evaluate(res.program, res.final_state, res.hp)
    assert ev.states.shape == (3, 4, 201, 4)  # every seed from each of the four corners
    np.testing.assert_allclose(ev.states[0, :, 0], np.reshape(cfg["env.s0"], (4, 4)))
    for seed, start in np.ndindex(3, 4):
        s = ev.states[seed, start]
        out = np.nonzero(np.maximum(np.abs(s[:, 0]), np.abs(s[:, 2])) > 1.02)[0]
        if len(out):
            k = out[0]
            np.testing.assert_array_equal(s[k:], np.broadcast_to(s[k], s[k:].shape))
            assert np.all(ev.rewards[seed, start, k:] == 0.0)
    ds = results.dataset(res.returns, res.seeds, {}, ev, res.program.env, 0.05)
    assert isinstance(ds, xr.Dataset)
    assert ds["greedy_states"].dims == ("seed", "start", "time", "state")
    assert list(ds["state"].values) == ["psi1", "psi1_dot", "psi2", "psi2_dot"]
    assert "policy" not in ds  # no map for a four-dimensional state


@pytest.mark.slow
def test_terminal_init_gives_known_terminal_states_a_low_value():
    """``critic.terminal_init``: V starts near -penalty just outside the range, near 0 inside."""
    import jax
    import jax.numpy as jnp

    from vgbp_jax import agents, envs

    for solver in ("woodbury", "solve"):
        cfg = config.load(
            "manipulator-vgbp-lstd",
            {"critic.terminal_init": True, "critic.solver": solver, "critic.terminal_weight": 1.0},
        )
        static = config.static_settings(cfg)
        env, _ = envs.make("manipulator")
        agent = agents.make(static, env)
        hp = config.traced_part(cfg)
        hp["env"] = config.env_params(cfg)
        hp = jax.tree.map(jnp.asarray, hp)
        critic = agents.components.lstd_critic(static, env)
        state = agent.init(jax.random.PRNGKey(0), hp)
        edge = critic.value(state.critic, jnp.asarray([1.21, 0.0, 0.0, 0.0]), hp)
        centre = critic.value(state.critic, jnp.asarray([0.0, 0.0, 0.0, 0.0]), hp)
        assert float(edge) < -0.3 * cfg["env.penalty"], solver
        assert abs(float(centre)) < 0.01 * cfg["env.penalty"], solver
    with np.testing.assert_raises(config.ConfigError):
        config.load("pendulum-vgbp-lstd", {"critic.terminal_init": True})
