"""Environments that nobody here wrote: a gymnax environment and its known reward function as one
of the engine's systems, so that the agents (VGBP, MLAC, Sarsa) run on it unchanged.

``FromGymnax`` is the adapter: every transition is gymnax's own ``step_env`` from gymnax's own
state, every start gymnax's own ``reset_env``; the adapter only adds what the engine's agents need
and gymnax does not give:

- the engine's state vector ``s`` (what the agents see; the angles wrapped to [-pi, pi) so that
  the critic's periodic RBF grid and the LLR memories' wrapped distances apply);
- the reward as a known function ``reward(s, a, params)`` of that state (the model-learning agents
  plan with it, Section V of the paper); the returns recorded are gymnax's rewards, not this;
- the engine's parameter names (``a_max``, ``dt``, ``steps``, ...) as settings ``env.*``.

A subclass names the gymnax environment and says how to turn gymnax's state into ``s`` and back,
and what the reward is. ``GymnaxPendulum`` is gymnax's ``Pendulum-v1``
(docs/gymnax-pendulum.md).

Starts are random: trial ``k`` starts from gymnax's reset with the trial's reset key, drawn from
the run's key stream (so a seed's starts are the same alone, in a batch or on several devices),
and the greedy evaluations play from a fixed set of random starts (``loop.start_keys``),
the same for every seed, run and method: ``start_states`` of them for the final policies,
``test_starts`` for the greedy test after every trial.

gymnax is imported only when an environment is first used: the core package imports without it,
and ``missing_extra`` says in one line what to install (the configuration refuses the
environment with it, exit status 2).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from vgbp_jax.envs.base import quadratic_reward, wrap_angle

INSTALL = "pip install 'vgbp-jax[baselines]'"


def missing_extra() -> str | None:
    """None if gymnax imports; else one line saying what to install."""
    try:
        import gymnax  # noqa: F401
    except ImportError as err:
        return f"needs the optional extra gymnax: {INSTALL} ({err})"
    return None


class GymnaxState(NamedTuple):
    """The engine's view (``s``, ``t``) of gymnax's own state ``inner``, which the next step
    continues from (``s`` is computed from it; gymnax's angle is not wrapped)."""

    s: jax.Array
    t: jax.Array
    inner: Any


class FromGymnax:
    """A gymnax environment as an engine environment (``vgbp_jax.envs.base.Environment``).

    Subclasses set ``gymnax_id`` (the name for ``gymnax.make``), ``params_type`` (a dataclass of
    the engine's parameter names, ``steps`` static), ``state_dim``, ``action_dim`` and define
    ``gymnax_params``, ``state_vector``, ``gymnax_state``, ``reward`` and ``periodic``."""

    name: str
    gymnax_id: str
    params_type: type
    state_dim: int
    action_dim: int
    # The greedy evaluations' random starts (loop.start_keys, a fixed set; the rejax
    # baselines' too): of the final policies, and of the greedy test after every trial
    start_states = 100
    test_starts = 10
    start_long_name = "random start: gymnax's reset with the key loop.start_keys(100)[start]"
    # gymnax's step stops gradients: an exact model (model.kind = "exact") would be all zeros
    differentiable = False

    @functools.cached_property
    def gymnax_env(self):
        import gymnax

        env, _ = gymnax.make(self.gymnax_id)
        return env

    def default_params(self):
        return self.params_type()

    def gymnax_params(self, params) -> Any:
        """gymnax's EnvParams for the engine's ``params``."""
        raise NotImplementedError

    def state_vector(self, inner) -> jax.Array:
        """The engine's state ``s`` of gymnax's state ``inner``."""
        raise NotImplementedError

    def gymnax_state(self, s: jax.Array, params) -> Any:
        """A gymnax state at the engine's state ``s`` (for ``dynamics``)."""
        raise NotImplementedError

    def _view(self, inner) -> tuple[jax.Array, GymnaxState]:
        s = self.state_vector(inner)
        return s, GymnaxState(s, jnp.asarray(inner.time, jnp.int32), inner)

    def reset(self, key: jax.Array, params, trial=0) -> tuple[jax.Array, GymnaxState]:
        """gymnax's random start for ``key``; ``trial`` plays no part."""
        del trial
        _, inner = self.gymnax_env.reset_env(key, self.gymnax_params(params))
        # gymnax starts the step counter as a Python 0: a fixed-type array for the scan's carry
        return self._view(inner.replace(time=jnp.zeros((), jnp.int32)))

    def step(self, key, state: GymnaxState, action, params):
        """gymnax's ``step_env`` from its own state: gymnax's next state, reward and ``done``.
        ``info["terminal"]``: done before the time limit, a true terminal state (the engine's
        loop stops rewarding after it); never, for an environment with only a time limit."""
        action = jnp.reshape(jnp.asarray(action, dtype=state.s.dtype), (self.action_dim,))
        _, inner, r, done, _ = self.gymnax_env.step_env(
            key, state.inner, action, self.gymnax_params(params)
        )
        s, view = self._view(inner)
        terminal = jnp.logical_and(done, view.t < params.steps)
        return s, view, jnp.asarray(r, s.dtype), done, {"terminal": terminal}

    def dynamics(self, s: jax.Array, a: jax.Array, params) -> jax.Array:
        """gymnax's step from ``s`` (the protocol's one-step map; not differentiable, see
        ``differentiable``)."""
        inner = self.gymnax_state(s, params)
        a = jnp.reshape(a, (self.action_dim,))
        _, inner, _, _, _ = self.gymnax_env.step_env(
            jax.random.PRNGKey(0), inner, a, self.gymnax_params(params)
        )
        return self.state_vector(inner)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class GymnaxPendulumParams:
    """gymnax's ``Pendulum-v1`` parameters (gymnax's names in the comments) under the engine's
    names, the settings ``env.*``. The reward's weights and the range of the random starts are
    fixed in gymnax's code, so they are no settings: ``q`` and ``p`` say what they are."""

    max_speed: float = 8.0  # max_speed, rad/s: theta_dot is clipped to it after every step
    a_max: float = 2.0  # max_torque, N m: the action is clipped to [-a_max, a_max]
    dt: float = 0.05  # dt, s: one Euler step per control step
    gravity: float = 10.0  # g, m/s^2
    mass: float = 1.0  # m, kg
    length: float = 1.0  # l, m
    steps: int = dataclasses.field(default=200, metadata=dict(static=True))  # max_steps_in_episode

    @property
    def q(self) -> jax.Array:
        """diag(Q) of gymnax's reward: angle_normalize(theta)^2 + 0.1 theta_dot^2."""
        return jnp.asarray(PENDULUM_Q, jnp.result_type(self.dt))

    @property
    def p(self) -> jax.Array:
        """diag(P) of gymnax's reward: 0.001 u^2 (VGBP's action, eq. (42), divides by it)."""
        return jnp.asarray(PENDULUM_P, jnp.result_type(self.dt))


PENDULUM_Q = (1.0, 0.1)
PENDULUM_P = (0.001,)


class GymnaxPendulum(FromGymnax):
    """gymnax's ``Pendulum-v1``: s = [theta wrapped to [-pi, pi), theta_dot], theta = 0 upright;
    the action is the torque u; reward -(theta^2 + 0.1 theta_dot^2 + 0.001 u^2), on the state the
    step starts from and the clipped torque; starts uniform in [-pi, pi] x [-1, 1]."""

    name = "gymnax-pendulum"
    gymnax_id = "Pendulum-v1"
    params_type = GymnaxPendulumParams
    state_dim = 2
    action_dim = 1
    state_names = ("theta", "theta_dot")
    state_units = ("rad", "rad/s")
    action_names = ("u",)
    action_units = ("N m",)
    map_bounds = ((-math.pi, math.pi), (-8.0, 8.0))  # the domain of policy maps

    def periodic(self) -> tuple[bool, ...]:
        return (True, False)

    def gymnax_params(self, params: GymnaxPendulumParams):
        from gymnax.environments.classic_control.pendulum import EnvParams

        return EnvParams(
            max_speed=params.max_speed,
            max_torque=params.a_max,
            dt=params.dt,
            g=params.gravity,
            m=params.mass,
            l=params.length,
            max_steps_in_episode=params.steps,
        )

    def state_vector(self, inner) -> jax.Array:
        return jnp.stack([wrap_angle(inner.theta), inner.theta_dot])

    def gymnax_state(self, s: jax.Array, params):
        from gymnax.environments.classic_control.pendulum import EnvState

        zero = jnp.zeros((), s.dtype)
        return EnvState(theta=s[0], theta_dot=s[1], last_u=zero, time=jnp.zeros((), jnp.int32))

    def reward(self, s: jax.Array, a: jax.Array, params: GymnaxPendulumParams) -> jax.Array:
        """gymnax's reward as a function of the engine's state (equal to it up to the rounding of
        the wrapped angle: tests/envs/test_from_gymnax.py)."""
        a = jnp.clip(a, -params.a_max, params.a_max)
        return quadratic_reward(s, a, params.q, params.p)


REGISTRY: dict[str, type[FromGymnax]] = {"gymnax-pendulum": GymnaxPendulum}
