"""vgbp-jax: batched JAX experiments for Value-Gradient Based Policy reinforcement learning."""

__version__ = "0.1.0"
