"""A plain NumPy reference implementation of VGBP-LSTD on the pendulum (no JAX).

Single seed, float64, one Python step at a time, written from the paper's equations: the oracle the
JAX kernels are tested against and the baseline "what a Python user would write" for the
benchmarks. It follows the conventions of the JAX engine (see ``vgbp_lstd``'s docstring), so its
learning curves are statistically comparable with the engine's.
"""

from vgbp_jax.reference.kernels import (
    DEFAULT_GRID,
    LLRMemory,
    RBFGrid,
    explore,
    greedy_action,
    llr_fit,
    llr_predict,
    llr_query,
    lstd_accumulate,
    lstd_init,
    lstd_solve,
    lstd_trace,
    lstd_trial,
    make_rbf_grid,
    rbf_features,
    rbf_gradient,
    rbf_value,
    value_gradient,
)
from vgbp_jax.reference.pendulum import (
    PendulumParams,
    pendulum_reset,
    pendulum_reward,
    pendulum_step,
    wrap_angle,
)
from vgbp_jax.reference.vgbp_lstd import (
    Settings,
    VGBPLSTDAgent,
    make_settings,
    run_trial,
    run_vgbp_lstd,
    seed_steps_per_second,
)

__all__ = [
    "DEFAULT_GRID",
    "LLRMemory",
    "PendulumParams",
    "RBFGrid",
    "Settings",
    "VGBPLSTDAgent",
    "explore",
    "greedy_action",
    "llr_fit",
    "llr_predict",
    "llr_query",
    "lstd_accumulate",
    "lstd_init",
    "lstd_solve",
    "lstd_trace",
    "lstd_trial",
    "make_rbf_grid",
    "make_settings",
    "pendulum_reset",
    "pendulum_reward",
    "pendulum_step",
    "rbf_features",
    "rbf_gradient",
    "rbf_value",
    "run_trial",
    "run_vgbp_lstd",
    "seed_steps_per_second",
    "value_gradient",
    "wrap_angle",
]
