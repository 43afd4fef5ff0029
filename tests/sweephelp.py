"""A tiny sweep for the tests of provenance, resume and shared sweeps, their one-line error check,
and what they compare."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vgbp_jax import results

TINY = """
[sweep]
experiment = "pendulum-vgbp-lstd"
seeds = 2
[sweep.set]
trials = 4
"model.memory" = 200
"model.neighbours" = 10
"critic.rbf.counts" = [10, 10]
[sweep.axes]
"critic.lambda" = [0.0, 0.5, 0.9]
"""  # 3 points, 2 seeds, 4 trials: one program, seconds


def one_error_line(err: str) -> str:
    """The one line of a refused command (status 2), checked to be just that."""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vgbp: error:"), err
    return lines[0]


def nc_bytes(out: Path) -> bytes:
    """The numbers of a sweep's results.nc, as bytes: equal means bitwise equal."""
    ds = results.open_checked(out / "results.nc")
    return b"".join(np.ascontiguousarray(ds[k].values).tobytes() for k in ("returns", "terminated"))


def chunk_files(out: Path) -> list[Path]:
    return sorted((out / "chunks").glob("*.npz"))
