"""A gymnax interface to the paper's two systems, for the programs of the JAX RL ecosystem (rejax's
SAC, TD3 and PPO, or any other code written against gymnax)::

    from vgbp_jax.envs import gymnax
    env, env_params = gymnax.make("pendulum")  # or "manipulator"; make(name, steps=50) etc.

Each system is a subclass of ``gymnax.environments.environment.Environment`` around the engine's own
``step`` (vgbp_jax.envs.pendulum, vgbp_jax.envs.manipulator): the state, the reward and ``done`` of
every transition are the engine's, bit for bit (tests/envs/test_gymnax.py checks it); only what a
network sees and emits is rescaled.

- Observation. Pendulum: ``[cos theta, sin theta, theta_dot / 10 rad/s]``, continuous across the
  wrap of theta and of order one along a swing-up (the optimum peaks near 11.4 rad/s; the speed is
  bounded at 12 pi). Manipulator: the state ``[psi1, psi1_dot, psi2, psi2_dot]`` as it is, already
  of order one (angles within the operating range of +-1.2 rad, speeds below about 1.2 rad/s).
- Action: a vector in [-1, 1] (one entry per actuator), clipped to that box and multiplied by
  ``a_max``: +-3 V for the pendulum, +-0.1 N m per joint for the manipulator.
- Episode: ``max_steps_in_episode`` is the paper's trial length (100 steps = 3 s for the pendulum,
  200 = 10 s for the manipulator), gymnax's ``step`` resets automatically when ``done``. The
  pendulum starts hanging down at rest, the manipulator from one of its four corner states, drawn
  from the reset key (the engine's experiments visit them in turn instead).
- ``done`` is the engine's: the trial's end, or (manipulator) leaving the operating range with a
  reward of -4e4; ``info["terminal"]`` is true only for the latter, a true terminal state, and
  ``info["discount"]`` is gymnax's (0 once done). rejax uses ``done`` alone, so it treats the time
  limit as terminal too, as it does with gymnax's own systems.

Needs the optional extra: ``pip install 'vgbp-jax[baselines]'`` (gymnax 0.0.9, whose ``step``
returns five values as rejax 0.1.3 expects; the core package never imports this module).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from vgbp_jax import envs
from vgbp_jax.envs import base
from vgbp_jax.envs.manipulator import Manipulator, ManipulatorParams
from vgbp_jax.envs.pendulum import Pendulum, PendulumParams

INSTALL = "pip install 'vgbp-jax[baselines]'"

try:
    from flax import struct
    from gymnax.environments import environment, spaces
except ImportError as err:  # one line that says what to install, not a traceback into gymnax
    raise ImportError(f"the gymnax interface needs the optional extra: {INSTALL} ({err})") from None

SPEED_SCALE = 10.0  # rad/s: the pendulum's observed speed is theta_dot / SPEED_SCALE


@struct.dataclass
class EnvState(environment.EnvState):
    """gymnax's state (``time``, the step within the trial) plus the engine's physical state."""

    s: jax.Array


def _checked(cls):
    """A params class whose ``max_steps_in_episode`` must be the engine's trial length
    ``physics.steps`` (both static)."""

    def __post_init__(self):
        steps = getattr(self.physics, "steps", None)  # absent in a vmap in_axes prefix tree
        if steps is not None and steps != self.max_steps_in_episode:
            raise ValueError(
                f"max_steps_in_episode ({self.max_steps_in_episode}) must equal the trial length "
                f"physics.steps ({steps}); use gymnax.make(name, steps=N) to change both"
            )

    cls.__post_init__ = __post_init__
    return struct.dataclass(cls)


@_checked
class PendulumEnvParams(environment.EnvParams):
    """The engine's pendulum parameters and gymnax's episode length (the trial, 100 steps)."""

    max_steps_in_episode: int = struct.field(pytree_node=False, default=PendulumParams.steps)
    physics: PendulumParams = PendulumParams()


@_checked
class ManipulatorEnvParams(environment.EnvParams):
    """The engine's manipulator parameters and gymnax's episode length (the trial, 200 steps)."""

    max_steps_in_episode: int = struct.field(pytree_node=False, default=ManipulatorParams.steps)
    physics: ManipulatorParams = ManipulatorParams()


class _System(environment.Environment):
    """What both systems share: the engine's step behind gymnax's ``step_env``, action scaling."""

    engine: Any  # the engine's environment object (vgbp_jax.envs.Pendulum or Manipulator)
    params_cls: type

    @property
    def default_params(self):
        return self.params_cls()

    def step_env(self, key, state: EnvState, action, params):
        u = params.physics.a_max * jnp.clip(jnp.asarray(action), -1.0, 1.0)
        _, engine_state, reward, done, info = self.engine.step(
            key, base.EnvState(s=state.s, t=state.time), u, params.physics
        )
        state = EnvState(time=engine_state.t, s=engine_state.s)
        info = {
            "discount": self.discount(state, params),  # gymnax's: 0 once done
            "terminal": info.get("terminal", jnp.zeros((), bool)),  # a true terminal state only
        }
        return self.get_obs(state, params), state, reward, done, info

    def reset_env(self, key, params):
        return self.start(params, self.start_trial(key))

    def start(self, params, trial) -> tuple[jax.Array, EnvState]:
        """Observation and state at the start of the engine's trial number ``trial`` (the
        manipulator's corner ``trial % 4``), for evaluating a policy from every start state."""
        _, engine_state = self.engine.reset(None, params.physics, trial)
        state = EnvState(time=engine_state.t, s=engine_state.s)
        return self.get_obs(state, params), state

    def start_trial(self, key) -> jax.Array:
        """Which of the engine's start states a new episode begins from."""
        del key
        return jnp.zeros((), jnp.int32)

    @property
    def start_states(self) -> int:
        """How many start states the engine has (its trials cycle through them)."""
        return getattr(self.engine, "start_states", 1)

    def is_terminal(self, state: EnvState, params) -> jax.Array:
        """The time limit only; the manipulator adds its operating range."""
        return state.time >= params.max_steps_in_episode

    @property
    def name(self) -> str:
        return self.engine.name

    def action_space(self, params=None) -> spaces.Box:
        n = self.engine.action_dim
        return spaces.Box(-1.0, 1.0, shape=(n,), dtype=jnp.result_type(float))

    def observation_space(self, params=None) -> spaces.Box:
        n = self.obs_dim
        return spaces.Box(-jnp.inf, jnp.inf, shape=(n,), dtype=jnp.result_type(float))


class PendulumSwingUp(_System):
    """The paper's pendulum swing-up (Section VI-A) as a gymnax environment."""

    engine = Pendulum()
    params_cls = PendulumEnvParams
    obs_dim = 3

    def get_obs(self, state: EnvState, params=None, key=None) -> jax.Array:
        theta, theta_dot = state.s[0], state.s[1]
        # a product, not a quotient: XLA may turn x / 10 into x * 0.1 in one program but not in
        # another, and the observation should not depend on where it is computed
        return jnp.stack([jnp.cos(theta), jnp.sin(theta), theta_dot * (1.0 / SPEED_SCALE)])


class ManipulatorReach(_System):
    """The paper's 2-DOF manipulator (Section VI-B) as a gymnax environment."""

    engine = Manipulator()
    params_cls = ManipulatorEnvParams
    obs_dim = 4

    def start_trial(self, key) -> jax.Array:
        return jax.random.randint(key, (), 0, self.start_states)

    def get_obs(self, state: EnvState, params=None, key=None) -> jax.Array:
        return state.s

    def is_terminal(self, state: EnvState, params) -> jax.Array:
        return super().is_terminal(state, params) | Manipulator.terminal(state.s, params.physics)


REGISTRY: dict[str, type[_System]] = {"pendulum": PendulumSwingUp, "manipulator": ManipulatorReach}


def make(name: str, **physics: Any) -> tuple[_System, Any]:
    """``(env, env_params)`` for ``name`` in "pendulum", "manipulator"; keyword arguments replace
    fields of the engine's parameters (e.g. ``steps=50``, which sets ``max_steps_in_episode``)."""
    if name not in REGISTRY:  # gymnax's own systems (gymnax-pendulum) are gymnax.make's
        raise ValueError(f"unknown environment {name!r}; known: {', '.join(REGISTRY)}")
    _, defaults = envs.make(name)  # the engine's check of its parameters
    params = dataclasses.replace(defaults, **physics)
    env = REGISTRY[name]()
    return env, env.params_cls(max_steps_in_episode=params.steps, physics=params)


__all__ = [
    "REGISTRY",
    "EnvState",
    "ManipulatorEnvParams",
    "ManipulatorReach",
    "PendulumEnvParams",
    "PendulumSwingUp",
    "make",
]
