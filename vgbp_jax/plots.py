"""Figures drawn as the paper draws them: the learning curve of one run (Fig. 2, Fig. 4), the
comparison of several runs (Fig. 2(h)), a policy map (Fig. 2(b, d, f)) and a greedy trajectory
(Fig. 3)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import IO, Any

import matplotlib.pyplot as plt
import numpy as np

# The optimum of the pendulum with continuous actions and the reward on the state the step starts
# from (a fine-grid value iteration with the exact model: docs/paper-comparison.md).
OPTIMUM = {"pendulum": -749.0}


def learning_curve(summary: dict[str, Any], path: Path | IO[bytes] | None = None) -> plt.Figure:
    """Mean return against trial with the min/max band and the 95% confidence band of the mean,
    saved as a PNG to ``path`` (a file name or a binary file) if given."""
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
    lo, hi = _band(summary["ci95_low"]), _band(summary["ci95_high"])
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
    if summary.get("greedy_test_mean") is not None:  # greedy_test: the policy without exploration
        greedy = np.asarray(summary["greedy_test_mean"], float)
        ax.plot(
            trials, greedy, color="tab:green", lw=1, label="mean, greedy policy after the trial"
        )
    _reference_lines(ax, [summary])
    conv = summary.get("convergence_trial")
    if conv is not None:
        ax.axvline(
            conv, color="tab:red", ls="--", lw=1, label=f"converged: {convergence_label(summary)}"
        )
    bottom, top = ax.get_ylim()
    ax.set_ylim(bottom, max(top, -400.0))  # room for the optimum's label
    ax.set_xlabel("trials")
    ax.set_ylabel("sum of rewards per trial")
    ax.set_xlim(1, max(trials[-1], 2))
    _minutes_axis(ax, summary["trial_seconds"])
    ax.set_title(
        f"{summary['experiment']}: {summary['seeds']} seeds, "
        f"final {summary['final_return_mean']:.0f}",
        fontsize=10,
    )
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def convergence_label(summary: dict[str, Any]) -> str:
    """The convergence trial with the interaction time it means, as the paper gives it:
    "trial 27 (1.4 min)"."""
    minutes = summary["convergence_trial"] * summary["trial_seconds"] / 60.0
    return f"trial {summary['convergence_trial']} ({minutes:.1f} min)"


def _reference_lines(ax: plt.Axes, summaries: list[dict[str, Any]]) -> None:
    """The system's optimum where it is known and the passive return R₀ (the zero action held a
    whole trial) of the first summary, as dotted lines."""
    summary = summaries[0]
    lines = {}
    if summary["env"] in OPTIMUM:
        lines[f"optimum (about {OPTIMUM[summary['env']]:.0f})"] = OPTIMUM[summary["env"]]
    if summary.get("passive_return") is not None:  # summaries written before it was recorded
        lines["zero action"] = summary["passive_return"]
    for label, value in lines.items():
        ax.axhline(value, color="0.4", ls=":", lw=1)
        ax.annotate(
            label, (1, value), xytext=(4, 3), textcoords="offset points", fontsize=8, color="0.3"
        )


def _minutes_axis(ax: plt.Axes, trial_seconds: float) -> None:
    """A second x axis on top: interaction time in minutes."""
    minutes = trial_seconds / 60.0
    top = ax.secondary_xaxis("top", functions=(lambda t: t * minutes, lambda m: m / minutes))
    top.set_xlabel("interaction time [min]")


def _band(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], float)


def comparison(summaries: list[dict[str, Any]], path: Path | None = None) -> plt.Figure:
    """Several runs' mean learning curves with their 95% confidence bands on one axis (Fig. 2(h)),
    interaction time in minutes on the top axis (from the first run's trial length)."""
    fig, ax = plt.subplots(figsize=(7.5, 4.5), layout="constrained")
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, summary in enumerate(summaries):
        colour = colours[i % len(colours)]
        mean = np.asarray(summary["returns_mean"], float)
        trials = np.arange(1, len(mean) + 1)
        lo, hi = _band(summary["ci95_low"]), _band(summary["ci95_high"])
        ax.fill_between(trials, lo, hi, color=colour, alpha=0.25, lw=0)
        label = f"{summary['algorithm']} ({summary['seeds']} seeds"
        if summary.get("convergence_trial") is not None:
            label += f", converged at {convergence_label(summary)}"
        label += ")"
        ax.plot(trials, mean, color=colour, lw=1.4, label=label)
    if len({(s["env"], s.get("passive_return")) for s in summaries}) == 1:
        _reference_lines(ax, summaries[:1])
    ax.set_xlabel("trials")
    ax.set_ylabel("sum of rewards per trial")
    ax.set_xlim(1, max(2, max(len(s["returns_mean"]) for s in summaries)))
    _minutes_axis(ax, summaries[0]["trial_seconds"])
    ax.set_title("mean return with 95% confidence regions for the mean", fontsize=10)
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def policy_map(ds, seed: int | None = None, path: Path | None = None) -> plt.Figure:
    """The greedy action of one seed's final agent over the state grid (Fig. 2(b, d, f))."""
    seed = int(ds.seed[0]) if seed is None else seed
    pol = ds["policy"].sel(seed=seed).isel(action=0)
    x0, x1 = pol.dims
    fig, ax = plt.subplots(figsize=(5.5, 4.2), layout="constrained")
    mesh = ax.pcolormesh(ds[x0], ds[x1], pol.T, cmap="RdBu_r", shading="nearest")
    fig.colorbar(mesh, ax=ax, label=f"action [{ds['policy'].attrs.get('units', '')}]")
    traj = ds["greedy_states"].sel(seed=seed).isel(start=0)
    ax.plot(traj.isel(state=0), traj.isel(state=1), "k.", ms=2, label="greedy trajectory")
    ax.set_xlabel(f"{x0.removeprefix('map_')} [{ds[x0].attrs.get('units', '')}]")
    ax.set_ylabel(f"{x1.removeprefix('map_')} [{ds[x1].attrs.get('units', '')}]")
    ax.set_xlim(float(ds[x0][0]), float(ds[x0][-1]))
    ax.set_ylim(float(ds[x1][0]), float(ds[x1][-1]))
    ax.set_title(f"{ds.attrs.get('experiment', '')}: policy of seed {seed}", fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    return _save(fig, path)


TRAJECTORIES_DRAWN = 4  # the manipulator's four corners; of gymnax-pendulum's 100 starts the first


def trajectory(ds, seed: int | None = None, path: Path | None = None) -> plt.Figure:
    """Trials of one seed's final greedy policy, one line per start state (at most
    TRAJECTORIES_DRAWN; the title's return is the mean over all): every state component and
    action against time (Fig. 3 for the pendulum, Fig. 6 for the manipulator's corners)."""
    seed = int(ds.seed[0]) if seed is None else seed
    states, actions = ds["greedy_states"].sel(seed=seed), ds["greedy_actions"].sel(seed=seed)
    n_s, n_a = states.sizes["state"], actions.sizes["action"]
    fig, axes = plt.subplots(n_s + n_a, 1, figsize=(6, 1.5 * (n_s + n_a) + 0.6), sharex=True)
    units = states.attrs.get("units", "").split(", ")
    a_units = actions.attrs.get("units", "").split(", ")
    drawn = ds["start"].values[:TRAJECTORIES_DRAWN]
    for start in drawn:
        label = f"start {start}" if len(drawn) > 1 else None
        for i, ax in enumerate(axes[:n_s]):
            ax.plot(ds["time"], states.sel(start=start).isel(state=i), lw=1.2, label=label)
        for j, ax in enumerate(axes[n_s:]):
            acts = actions.sel(start=start).isel(action=j)
            ax.step(ds["step_time"], acts, where="post", lw=1.2)
    for i, ax in enumerate(axes[:n_s]):
        ax.set_ylabel(f"{ds.state[i].values!s} [{units[i] if i < len(units) else ''}]")
    for j, ax in enumerate(axes[n_s:]):
        ax.set_ylabel(f"{ds.action[j].values!s} [{a_units[j] if j < len(a_units) else ''}]")
    for ax in axes:
        ax.grid(alpha=0.3)
    if len(drawn) > 1:
        axes[0].legend(fontsize=7, ncol=len(drawn))
    axes[-1].set_xlabel("time [s]")
    ret = float(ds["greedy_return"].sel(seed=seed).mean())
    fig.suptitle(
        f"{ds.attrs.get('experiment', '')}: greedy policy of seed {seed}, return {ret:.0f}",
        fontsize=10,
    )
    fig.tight_layout()
    return _save(fig, path)


def _save(fig: plt.Figure, path: Path | IO[bytes] | None) -> plt.Figure:
    if path is not None:
        fig.savefig(path, dpi=120, format="png" if not isinstance(path, str | Path) else None)
        plt.close(fig)
    return fig


def sensitivity(
    axes: dict[str, list], entries: list[dict], summaries: list[dict], path: Path | None = None
) -> plt.Figure:
    """Final return (with the 95% CI of each point) and convergence trial against each sweep axis:
    one dot per point, the line through the mean over the points with that value."""
    keys = list(axes)
    fig, grid = plt.subplots(
        2, len(keys), figsize=(3.6 * len(keys) + 0.8, 6), squeeze=False, layout="constrained"
    )
    for col, key in enumerate(keys):

        def text(v):
            return json.dumps(v) if isinstance(v, list) else str(v)

        labels = list(dict.fromkeys(text(v) for v in axes[key]))  # unique, in order
        numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in axes[key])
        pos = {t: (float(t) if numeric else i) for i, t in enumerate(labels)}
        for row, measure in enumerate(("final_return_mean", "convergence_trial")):
            ax = grid[row][col]
            xs, ys, lo, hi = [], [], [], []
            for e, s in zip(entries, summaries, strict=True):
                xs.append(pos[text(e["overrides"].get(key, ""))])
                y = s[measure]
                ys.append(np.nan if y is None else float(y))
                ci = s["final_return_ci95"] if measure == "final_return_mean" else [None, None]
                lo.append(np.nan if ci[0] is None else ys[-1] - ci[0])
                hi.append(np.nan if ci[1] is None else ci[1] - ys[-1])
            xs, ys = np.array(xs), np.array(ys)
            err = np.array([lo, hi]) if measure == "final_return_mean" else None
            ax.errorbar(xs, ys, yerr=err, fmt="o", ms=3, alpha=0.6, lw=0.8, capsize=2)
            order = sorted(set(xs))
            means = [
                np.nanmean(ys[xs == x]) if np.any(np.isfinite(ys[xs == x])) else np.nan
                for x in order
            ]
            ax.plot(order, means, "-", color="tab:red", lw=1.5, label="mean over points")
            if not numeric:
                ax.set_xticks(range(len(labels)), [t or "-" for t in labels], rotation=30)
            ax.set_xlabel(key)
            ax.set_ylabel("final return (last 10%), 95% CI" if row == 0 else "convergence trial")
            ax.grid(alpha=0.3)
    grid[0][0].legend(fontsize=8)
    fig.suptitle("sensitivity: one dot per sweep point", fontsize=10)
    return _save(fig, path)
