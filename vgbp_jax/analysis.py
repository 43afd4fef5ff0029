"""Helpers for the analysis notebooks: find the repository, run an experiment through the CLI
unless a matching run is already saved, load saved runs, and tabulate their measures.

Nothing here imports JAX at import time; ``Run.config`` loads the configuration (and so JAX) on
first use.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

# Settings that do not change a run's results, ignored when a saved run is compared with a request.
_IGNORED_KEYS = ("devices",)


def repo_root(start: Path | None = None) -> Path:
    """The repository root: the first folder at or above ``start`` (default: the current folder)
    holding ``pyproject.toml`` and ``sweeps/``; else the folder above the installed package (an
    editable install); else ``start`` itself."""
    start = Path(start or Path.cwd()).resolve()
    for d in (start, *start.parents):
        if (d / "pyproject.toml").is_file() and (d / "sweeps").is_dir():
            return d
    package_parent = Path(__file__).resolve().parent.parent
    if (package_parent / "sweeps").is_dir():
        return package_parent
    return start


def toml_value(value: Any) -> str:
    """``value`` in the TOML syntax of ``vgbp run --set KEY=VALUE``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string
    return repr(value)


@dataclasses.dataclass
class Run:
    """One experiment run: ``experiment`` (a name in ``sweeps/``) into folder ``out``.

    ``seeds``/``trials`` of None mean the TOML's values; ``overrides`` are dotted-key settings
    (``{"model.memory": 300}``), passed to the CLI as ``--set``.
    """

    experiment: str
    out: Path
    seeds: int | None = None
    trials: int | None = None
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        self.out = Path(self.out)
        self._config = None

    def config(self) -> dict[str, Any]:
        """The complete validated configuration the run uses (as JSON would store it)."""
        if self._config is None:
            from vgbp_jax import config

            extra = {"seeds": self.seeds, "trials": self.trials}
            overrides = {**self.overrides, **{k: v for k, v in extra.items() if v is not None}}
            cfg = config.load(self.experiment, overrides)
            self._config = json.loads(json.dumps(cfg))
        return self._config

    def command(self) -> list[str]:
        """The ``vgbp run`` command line (with this interpreter) that makes the run."""
        cmd = [sys.executable, "-m", "vgbp_jax.cli", "run", self.experiment]
        if self.seeds is not None:
            cmd += ["--seeds", str(self.seeds)]
        if self.trials is not None:
            cmd += ["--trials", str(self.trials)]
        cmd += ["--out", str(self.out), "--no-progress", "--force"]
        for key, value in self.overrides.items():
            cmd += ["--set", f"{key}={toml_value(value)}"]
        return cmd

    def shell_command(self) -> str:
        """The same command as a user would type it (``vgbp run ...``)."""
        args = self.command()[4:]
        quoted = [a if " " not in a and '"' not in a else f"'{a}'" for a in args]
        return "vgbp run " + " ".join(quoted)

    def saved(self) -> bool:
        """Whether ``out`` holds a whole run (summary.json and results.nc) made with this run's
        configuration: the same seeds and trials and the same value of every setting both
        configurations have (so a setting added to the schema later does not invalidate it)."""
        summary_path, results_path = self.out / "summary.json", self.out / "results.nc"
        if not (summary_path.is_file() and results_path.is_file()):
            return False
        try:
            saved = json.loads(summary_path.read_text())["config"]
        except (OSError, ValueError, KeyError):
            return False
        wanted = self.config()
        common = (set(saved) & set(wanted)) - set(_IGNORED_KEYS)
        if not {"seeds", "seed", "trials"} <= common:
            return False
        return all(saved[k] == wanted[k] for k in common)


def ensure(runs: list[Run], jobs: int = 1, verbose: bool = True) -> None:
    """Run every run of ``runs`` that is not saved yet, through the CLI, ``jobs`` at a time.

    A run's folder is overwritten (``--force``) if it holds a different run. Raises RuntimeError
    with the CLI's error output if a run fails; the runs still going are then stopped, as they are
    when the caller is interrupted (the CLI writes no results for a stopped run).
    """
    todo = []
    for r in runs:
        if not r.saved():
            todo.append(r)
        elif verbose:
            print(f"{r.experiment}: loading the saved run in {r.out}")
    root = repo_root()
    pending, active = list(todo), []
    try:
        while pending or active:
            while pending and len(active) < max(1, jobs):
                r = pending.pop(0)
                if verbose:
                    other = (r.out / "summary.json").exists()
                    note = " (replacing the different run there)" if other else ""
                    print(f"$ {r.shell_command()}{note}", flush=True)
                r.out.parent.mkdir(parents=True, exist_ok=True)
                # output to files, not pipes: a pipe that nobody reads can fill and stall the run
                out, err = tempfile.TemporaryFile("w+"), tempfile.TemporaryFile("w+")
                proc = subprocess.Popen(r.command(), cwd=root, stdout=out, stderr=err, text=True)
                active.append((r, proc, out, err))
            time.sleep(0.1)
            for item in list(active):
                r, proc, out, err = item
                if proc.poll() is None:
                    continue
                active.remove(item)
                out.seek(0)
                err.seek(0)
                text, error = out.read().strip(), err.read().strip()
                out.close()
                err.close()
                if proc.returncode != 0:
                    raise RuntimeError(
                        f"{r.shell_command()} failed with status {proc.returncode}:\n{error}"
                    )
                if verbose and text:
                    print(text, flush=True)
    finally:
        for _, proc, out, err in active:
            proc.terminate()  # SIGTERM: the CLI stops at once and writes nothing
            proc.wait()
            out.close()
            err.close()


def load(run_dir: Path | Run) -> tuple[dict[str, Any], Any]:
    """The summary and the results dataset (read into memory, file closed) of a saved run."""
    from vgbp_jax import results

    run_dir = run_dir.out if isinstance(run_dir, Run) else Path(run_dir)
    with results.open_results(run_dir) as ds:
        data = ds.load()
    return results.load_summary(run_dir), data


def greedy_returns(ds) -> np.ndarray:
    """Each seed's greedy return, averaged over the start states."""
    return np.asarray(ds["greedy_return"].mean("start"), float)


def typical_seed(ds) -> int:
    """The seed whose final greedy return (mean over starts) is the median one (the lower of the
    two middle ones for an even number of seeds): a 'typical' policy as the paper's figures show."""
    g = greedy_returns(ds)
    order = np.argsort(g)
    return int(ds.seed.values[order[(len(g) - 1) // 2]])


def first_trial_above(ds, threshold: float) -> np.ndarray:
    """Per seed, the first trial (1-based) whose return exceeds ``threshold``; NaN if none."""
    returns = np.asarray(ds["returns"], float)
    above = returns > threshold
    first = np.argmax(above, axis=1).astype(float) + 1
    first[~above.any(axis=1)] = np.nan
    return first


def median_first_trial_above(ds, threshold: float) -> float | None:
    """The median over seeds of ``first_trial_above`` (a seed that never exceeds the threshold
    counts as later than every trial); None if fewer than half the seeds ever do."""
    first = first_trial_above(ds, threshold)
    first[np.isnan(first)] = np.inf
    median = float(np.median(first))
    return median if np.isfinite(median) else None


def measures(summary: dict[str, Any], ds=None) -> dict[str, Any]:
    """The measures of a run that the notebooks tabulate (None where undefined)."""
    conv = summary.get("convergence_trial")
    conv_s = summary.get("convergence_interaction_seconds")
    lo, hi = [*(summary.get("final_return_ci95") or []), None, None][:2]
    row = {
        "experiment": summary["experiment"],
        "seeds": summary["seeds"],
        "trials": summary["trials"],
        "convergence trial": conv,
        "convergence [min]": None if conv_s is None else conv_s / 60.0,
        "strict convergence trial": summary.get("convergence_trial_strict"),
        "final return": summary["final_return_mean"],
        "final 95% CI low": lo,
        "final 95% CI high": hi,
        "terminal fraction": summary.get("terminal_fraction"),
    }
    if ds is not None and "greedy_return" in ds:
        row["median greedy return"] = float(np.median(greedy_returns(ds)))
    return row


def format_table(rows: list[dict[str, Any]]) -> str:
    """Rows of equal keys as a plain-text table (for when pandas is not installed)."""
    if not rows:
        return ""
    keys = list(rows[0])

    def cell(v):
        if v is None or (isinstance(v, float) and not np.isfinite(v)):
            return "-"
        if isinstance(v, float):
            return f"{v:.1f}" if abs(v) < 100 else f"{v:.0f}"
        return str(v)

    cells = [[cell(r.get(k)) for k in keys] for r in rows]
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    lines = ["  ".join(k.ljust(w) for k, w in zip(keys, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in cells]
    return "\n".join(lines)


def table(rows: list[dict[str, Any]], index: str | None = None):
    """A pandas DataFrame of ``rows`` if pandas is installed, else the plain-text table."""
    try:
        import pandas as pd
    except ImportError:
        return format_table(rows)
    frame = pd.DataFrame(rows)
    return frame.set_index(index) if index else frame
