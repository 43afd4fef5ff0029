"""The small sweep behind the settings of rejax's SAC, TD3 and PPO in the comparison with VGBP.

    python benchmarks/deeprl_sweep.py pendulum-sac [--seeds 2] [--trials 150] [--json FILE]

Two stages, within a compute budget a user would spend on a baseline (minutes per method here):
1. the traced settings, learning rate x discount, as one vmapped program at rejax's network
   (two layers of 64) and update ratio (one update per step; PPO's 8 epochs);
2. at the best point of stage 1, a wider network (256) and four times the updates, one at a time.
A point's score is the mean greedy return over the last 10% of its trials (the final policies,
without exploration), averaged over the seeds. Prints one Markdown table row per point.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys

import numpy as np

from vgbp_jax import config, deeprl, results

LEARNING_RATES = (3e-4, 1e-3, 3e-3)
GAMMAS = (0.97, 0.99)


def score(greedy: np.ndarray) -> float:
    """Mean greedy return over the last 10% of the trials, over the seeds."""
    return float(greedy[:, -results.final_window(greedy.shape[1]) :].mean())


def evaluate(cfgs: list[dict]) -> list[dict]:
    res = deeprl.train(cfgs)
    rows = []
    print(f"{len(cfgs)} points, {res['run_seconds']:.0f} s", file=sys.stderr, flush=True)
    for i, cfg in enumerate(cfgs):
        mean = res["returns"][i].mean(axis=0)
        final = float(mean[-results.final_window(len(mean)) :].mean())
        rows.append(
            {
                "learning_rate": cfg["rejax.learning_rate"],
                "gamma": cfg["gamma"],
                "hidden": cfg[f"rejax.{deeprl.HIDDEN}"],
                "num_epochs": cfg["rejax.num_epochs"],
                "greedy": score(res["greedy"][i]),
                "final": final,
                "convergence_trial": results.convergence_trial(mean, final, res["passive"]),
                "seconds": res["run_seconds"] / len(cfgs),
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("experiment")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--trials", type=int, default=150)
    parser.add_argument("--json", help="write the rows to this file")
    args = parser.parse_args(argv)
    # micro-batches of one point's seeds: no padding, and a point's numbers its own
    sizes = {"seeds": args.seeds, "trials": args.trials, "micro_batch": args.seeds}
    base = config.load(args.experiment, sizes)
    grid = [
        {**base, "rejax.learning_rate": lr, "gamma": g}
        for lr, g in itertools.product(LEARNING_RATES, GAMMAS)
    ]
    rows = evaluate(grid)
    best = max(rows, key=lambda r: r["greedy"])
    at_best = {**base, "rejax.learning_rate": best["learning_rate"], "gamma": best["gamma"]}
    epochs = base["rejax.num_epochs"]
    for change in ({f"rejax.{deeprl.HIDDEN}": [256, 256]}, {"rejax.num_epochs": 4 * epochs}):
        rows += evaluate([{**at_best, **change}])
    print("| learning rate | γ | hidden | epochs | greedy (last 10%) | final | conv. | s/point |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['learning_rate']:g} | {r['gamma']} | {r['hidden']} | {r['num_epochs']} "
            f"| {r['greedy']:.0f} | {r['final']:.0f} | {r['convergence_trial']} "
            f"| {r['seconds']:.0f} |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"experiment": args.experiment, "seeds": args.seeds, "rows": rows}, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
