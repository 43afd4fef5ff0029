"""The ``vgbp`` command line.

    vgbp run EXPERIMENT [--seeds N] [--seed S] [--trials T] [--out DIR] [--set KEY=VALUE ...]
                        [--x64] [--no-progress] [--force]

Bad input exits with status 2 and one line on stderr, before anything is compiled or written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vgbp_jax import config

PROG = "vgbp"


class UsageError(Exception):
    """Bad command-line input: reported in one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not argparse's usage block
        raise UsageError(message)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _nonnegative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be at least 0, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Batched VGBP reinforcement-learning experiments.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", help="run every seed of an experiment as one compiled program")
    run.add_argument("experiment", help="name of a file in sweeps/ (without .toml) or a TOML path")
    run.add_argument("--seeds", type=_positive_int, help="number of seeds (default: the TOML's)")
    run.add_argument("--seed", type=_nonnegative_int, help="first seed index (default 0)")
    run.add_argument("--trials", type=_positive_int, help="trials per seed (default: the TOML's)")
    run.add_argument("--out", type=Path, help="output directory (default runs/EXPERIMENT)")
    run.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a setting by its dotted key, e.g. --set critic.lambda=0.5 (repeatable)",
    )
    run.add_argument("--x64", action="store_true", help="compute in float64")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument("--force", action="store_true", help="overwrite results already in --out")
    return parser


def _run_config(args) -> dict:
    overrides = dict(config.parse_override(o) for o in args.overrides)
    for key in ("seeds", "seed", "trials"):
        if getattr(args, key) is not None:
            overrides[key] = getattr(args, key)
    return config.load(args.experiment, overrides)


def _check_out(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a directory")
    if out.is_dir() and (out / "summary.json").exists() and not force:
        raise UsageError(f"{out} already holds results; pass --force to overwrite them")


def cmd_run(args) -> int:
    cfg = _run_config(args)
    out = args.out or Path("runs") / cfg["experiment"]
    _check_out(out, args.force)

    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)

    import numpy as np
    from tqdm import tqdm

    from vgbp_jax import experiment, plots, results

    trials = cfg["trials"]
    bar = None

    def start_bar():
        # Created once compilation is done, so its rate and time left describe the run itself.
        # It appears only if the run lasts more than a moment (delay), and is advanced once per
        # trial by a host callback from inside the compiled program.
        nonlocal bar
        bar = tqdm(
            total=trials,
            unit="trial",
            desc=cfg["experiment"],
            delay=0.5,
            file=sys.stderr,
            dynamic_ncols=True,
        )

    try:
        res = experiment.run(
            cfg,
            on_trial=None if args.no_progress else (lambda i: bar.update(1)),
            on_compiled=None if args.no_progress else start_bar,
        )
    finally:
        if bar is not None:
            bar.close()

    bad = ~np.isfinite(res.returns)
    if bad.any():
        seed_i, trial_i = np.argwhere(bad)[0]
        print(
            f"{PROG}: error: {cfg['experiment']}: non-finite return at seed {res.seeds[seed_i]}, "
            f"trial {trial_i + 1}; no results written",
            file=sys.stderr,
        )
        return 1

    steps = res.program.steps
    trial_seconds = steps * float(cfg["env.dt"])
    summary = results.summarize(
        res.returns,
        cfg,
        trial_seconds=trial_seconds,
        compile_seconds=res.compile_seconds,
        run_seconds=res.run_seconds,
        steps=steps,
    )
    attrs = {"experiment": cfg["experiment"], "config": cfg}
    out.mkdir(parents=True, exist_ok=True)
    results.write_dataset(out / "results.nc", results.dataset(res.returns, res.seeds, attrs))
    results.atomic_write(out / "learning_curve.png", lambda p: plots.learning_curve(summary, p))
    results.write_summary(out / "summary.json", summary)  # last: its presence marks a whole run
    conv = summary["convergence_trial"]
    lo, hi = summary["final_return_ci95"] if summary["seeds"] > 1 else (None, None)
    ci = f" (95% CI {lo:.0f} .. {hi:.0f})" if lo is not None else ""
    print(
        f"{cfg['experiment']}: {summary['seeds']} seeds x {trials} trials; "
        f"final return {summary['final_return_mean']:.1f}{ci}; "
        f"convergence trial {conv}; compile {res.compile_seconds:.1f} s, run "
        f"{res.run_seconds:.1f} s, {summary['seed_steps_per_second']:,.0f} seed-steps/s; "
        f"wrote {out}"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        return {"run": cmd_run}[args.command](args)
    except (UsageError, config.ConfigError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; no results written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
