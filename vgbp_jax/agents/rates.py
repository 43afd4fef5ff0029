"""Learning rates as optax gradient transformations.

Sarsa, MLAC and VGBP-LLR take steps theta <- theta + alpha_k d_k along an ascent direction d_k
(delta_k e_k for a TD learner, eqs. (14) and (17); the policy gradient for the actor, eq. (18)).
Each is written as an optax update of a parameter pytree, so the rate alpha_k is a schedule a user
can change with one key (``critic.schedule=polynomial``) instead of code: the contrast the paper
draws with VGBP-LSTD, which has no rate at all.

Optax minimises, so the transformation is fed the descent direction -d_k. Everything but the
schedule's kind and length is traced: the rate, the final fraction and the exponent can be vmap
axes of a sweep.
"""

from __future__ import annotations

from typing import Any

import jax
import optax


def transformation(hp: dict[str, Any], schedule: str, steps: int) -> optax.GradientTransformation:
    """SGD with the learning rate of ``hp`` (one learner's section: alpha, schedule_end, ...).

    ``constant``: alpha_k = alpha. ``polynomial``: alpha_k decays from alpha to
    alpha * schedule_end over ``steps`` updates as (1 - k / steps)^schedule_power, then stays
    (``optax.polynomial_schedule``); a decaying rate is what the Robbins-Monro conditions (12) ask.
    """
    alpha = hp["alpha"]
    if schedule == "constant":
        return optax.sgd(alpha)
    if schedule == "polynomial":
        return optax.sgd(
            optax.polynomial_schedule(
                init_value=alpha,
                end_value=alpha * hp["schedule_end"],
                power=hp["schedule_power"],
                transition_steps=steps,
            )
        )
    raise ValueError(f"unknown learning-rate schedule {schedule!r}")


def ascend(
    tx: optax.GradientTransformation, params: Any, direction: Any, opt_state: Any
) -> tuple[Any, Any]:
    """One step params + alpha_k direction; returns (params, opt_state)."""
    updates, opt_state = tx.update(jax.tree.map(lambda d: -d, direction), opt_state, params)
    return optax.apply_updates(params, updates), opt_state
