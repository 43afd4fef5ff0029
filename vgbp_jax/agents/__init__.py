"""Agents: each a bundle of pure init / act / observe / end_of_trial functions (see base.py).

``ALGORITHMS`` is the one registry of the engine's algorithms: each name with its components
(the settings dataclasses of vgbp_jax/settings.py, whose keys and defaults make the algorithm's
schema, in this order) and the function that builds its agent. config, the runner and ``make``
read it; a new algorithm is one entry here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from vgbp_jax import settings as s
from vgbp_jax.agents import mlac, plan, sarsa, vgbp
from vgbp_jax.agents.base import Agent, Transition


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """One registered algorithm."""

    make: Callable[[dict[str, Any], Any], Agent]  # (static settings, environment) -> Agent
    components: tuple[type, ...]  # settings dataclasses (with a ``prefix``), in schema order
    doc: str


ALGORITHMS = {
    "vgbp-lstd": Algorithm(
        vgbp.make,
        (s.LSTDCritic, s.Model, s.GaussianExploration, s.VGBPAction),
        "VGBP with LSTD(lambda) over a normalised RBF grid, eqs. (36)-(39)",
    ),
    "vgbp-llr": Algorithm(
        vgbp.make,
        (s.LLRCritic, s.Model, s.GaussianExploration, s.VGBPAction),
        "Section V-B: the VGBP action with an LLR critic",
    ),
    "mlac": Algorithm(
        mlac.make,
        (s.LLRCritic, s.MLACActor, s.Model, s.GaussianExploration),
        "model-learning actor-critic, Section III-B, Table II",
    ),
    "mlac-lstd": Algorithm(
        mlac.make,
        (s.LSTDCritic, s.MLACActor, s.Model, s.GaussianExploration),
        "MLAC's actor with VGBP-LSTD's critic (the Section VII ablation)",
    ),
    "sarsa": Algorithm(
        sarsa.make,
        (s.SarsaCritic, s.DiscreteActions, s.EpsilonGreedy),
        "Sarsa(lambda), Section III-A and VI-A.3, eqs. (10)-(14), (43)",
    ),
    "vgbp-plan": Algorithm(
        plan.make,
        (s.LSTDCritic, s.PlanModel, s.GaussianExploration, s.Planner),
        "beyond the paper: VGBP-LSTD's learning, H-step planning through the learned model",
    ),
}

# The builders by name, read by ``make`` (a test replaces one to inject a fault)
BUILDERS = {name: algorithm.make for name, algorithm in ALGORITHMS.items()}


def make(static: dict[str, Any], env) -> Agent:
    return BUILDERS[static["algorithm"]](static, env)


__all__ = ["ALGORITHMS", "Agent", "Algorithm", "Transition", "make"]
