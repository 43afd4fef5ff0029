"""Agents: each a bundle of pure init / act / observe / end_of_trial functions (see base.py)."""

from __future__ import annotations

from typing import Any

from vgbp_jax.agents import mlac, plan, sarsa, vgbp
from vgbp_jax.agents.base import Agent, Transition

BUILDERS = {
    "vgbp-lstd": vgbp.make,
    "vgbp-llr": vgbp.make,
    "mlac": mlac.make,
    "mlac-lstd": mlac.make,  # MLAC's actor with VGBP-LSTD's critic (the Section VII ablation)
    "sarsa": sarsa.make,
    "vgbp-plan": plan.make,  # beyond the paper: H-step planning through the learned model
}


def make(static: dict[str, Any], env) -> Agent:
    return BUILDERS[static["algorithm"]](static, env)


__all__ = ["Agent", "Transition", "make"]
