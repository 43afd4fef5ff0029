"""Figures: the learning curve of one run, drawn as the paper's Fig. 2 and Fig. 4."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt
import numpy as np

# Reference returns (REFERENCE.md): the optimum of the pendulum with continuous actions and the
# reward on the state the step starts from, and the return of applying no voltage at all.
REFERENCE_LINES = {"pendulum": {"optimum (about -749)": -749.0, "zero action": -4934.8}}


def learning_curve(summary: dict[str, Any], path: Path | None = None) -> plt.Figure:
    """Mean return against trial with the min/max band and the 95% confidence band of the mean."""
    mean = np.asarray(summary["returns_mean"], float)
    trials = np.arange(1, len(mean) + 1)
    fig, ax = plt.subplots(figsize=(7, 4.2), layout="constrained")
    ax.fill_between(
        trials,
        summary["returns_min"],
        summary["returns_max"],
        color="tab:blue",
        alpha=0.15,
        lw=0,
        label="max and min bounds",
    )
    lo = np.array([np.nan if v is None else v for v in summary["ci95_low"]], float)
    hi = np.array([np.nan if v is None else v for v in summary["ci95_high"]], float)
    ax.fill_between(
        trials,
        lo,
        hi,
        color="tab:blue",
        alpha=0.4,
        lw=0,
        label="95% confidence region for the mean",
    )
    ax.plot(trials, mean, color="tab:blue", lw=1.5, label="mean")
    for label, value in REFERENCE_LINES.get(summary["env"], {}).items():
        ax.axhline(value, color="0.4", ls=":", lw=1)
        ax.annotate(
            label,
            (trials[0], value),
            xytext=(4, 3),
            textcoords="offset points",
            ha="left",
            va="bottom",
            fontsize=8,
            color="0.3",
        )
    conv = summary.get("convergence_trial")
    if conv is not None:
        ax.axvline(conv, color="tab:red", ls="--", lw=1, label=f"convergence (trial {conv})")
    bottom, top = ax.get_ylim()
    ax.set_ylim(bottom, max(top, -400.0))  # room for the optimum's label
    ax.set_xlabel("trials")
    ax.set_ylabel("sum of rewards per trial")
    ax.set_xlim(1, max(trials[-1], 2))
    minutes = summary["trial_seconds"] / 60.0
    top = ax.secondary_xaxis("top", functions=(lambda t: t * minutes, lambda m: m / minutes))
    top.set_xlabel("interaction time [min]")
    ax.set_title(
        f"{summary['experiment']}: {summary['seeds']} seeds, "
        f"final {summary['final_return_mean']:.0f}",
        fontsize=10,
    )
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    if path is not None:
        fig.savefig(path, dpi=120)
        plt.close(fig)
    return fig
