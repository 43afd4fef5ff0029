"""What the tests of whole runs compare: two runs' numbers, bit for bit."""

from __future__ import annotations

import jax
import numpy as np


def assert_same_run(a, b) -> None:
    """Two runner.RunResults give bitwise the same returns, terminations and final agents."""
    np.testing.assert_array_equal(a.returns, b.returns)
    np.testing.assert_array_equal(a.terminated, b.terminated)
    leaves = zip(jax.tree.leaves(a.final_state), jax.tree.leaves(b.final_state), strict=True)
    for x, y in leaves:
        np.testing.assert_array_equal(x, y)
