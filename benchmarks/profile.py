"""Where a run's time goes, op by op: the engine's program against the straightforward baseline.

    python benchmarks/profile.py [EXPERIMENT] [--seeds 10] [--trials 10] [--set K=V] [--baseline]

Builds the experiment's program for ``--seeds`` runs on one device (10: one micro-batch, what each
core runs in ``vgbp run``), runs it once to warm up, then once under the JAX profiler, and prints
milliseconds per trial by where the op sits (the step loop or the per-trial code) and what it is
(``benchmarks/opprofile.py``). Keep the trials few: the profiler drops events beyond about a million
(30 trials of the baseline lost 40% of its step ops). ``--baseline`` profiles
``benchmarks/straightforward.py`` the same way. The README's performance section shows both.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np
import opprofile  # benchmarks/opprofile.py, beside this script

from vgbp_jax import config, runner

BASELINE_STEPS = 100  # the straightforward baseline's steps per trial (the pendulum's)


def engine(name: str, seeds: int, trials: int, overrides: list[str]):
    sets = dict(config.parse_override(o) for o in overrides)
    cfg = config.load(name, {**sets, "trials": trials, "seeds": seeds, "devices": 1})
    prog = runner.build(config.static_settings(cfg), None, 1)
    args = (np.arange(seeds, dtype=np.uint32), runner.batch_hp(cfg, seeds))
    return prog.fn.lower(*args).compile(), args, prog.steps


def baseline(seeds: int, trials: int):
    sys.path.insert(0, str(Path(__file__).parent))
    import straightforward

    fn, keys = straightforward.build(seeds, trials)
    return fn.lower(keys).compile(), (keys,), BASELINE_STEPS


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("experiment", nargs="?", default="pendulum-vgbp-lstd")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--baseline", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    a = ap.parse_args()
    compiled, args, steps = (
        baseline(a.seeds, a.trials)
        if a.baseline
        else engine(a.experiment, a.seeds, a.trials, a.set)
    )
    jax.block_until_ready(compiled(*args))  # warm up
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    wall = time.perf_counter() - t0
    rows = opprofile.by_category(compiled, opprofile.op_seconds(compiled, args), a.trials, steps)
    what = "straightforward baseline" if a.baseline else a.experiment
    print(f"{what}: {a.seeds} runs x {a.trials} trials on one device, {wall / a.trials * 1e3:.1f}")
    print(f"ms per trial without the profiler\n\n{opprofile.format_table(rows, a.trials, 'ms')}")


if __name__ == "__main__":
    main()
