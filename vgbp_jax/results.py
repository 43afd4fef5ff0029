"""Labelled results, summary statistics and ``summary.json`` (its keys: docs/results.md)."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr
from scipy import special

from vgbp_jax import provenance
from vgbp_jax.files import atomic_write

SUMMARY_KEYS = (
    "experiment",
    "env",
    "algorithm",
    "seeds",
    "trials",
    "trial_seconds",
    "returns_mean",
    "returns_min",
    "returns_max",
    "ci95_low",
    "ci95_high",
    "final_return_mean",
    "final_return_ci95",
    "passive_return",
    "convergence_trial",
    "convergence_trial_strict",
    "convergence_interaction_seconds",
    "compile_seconds",
    "run_seconds",
    "seed_steps_per_second",
    "config",
    "versions",
    "provenance",
)


def mean_ci95(x: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and the two-sided 95% Student-t confidence interval of the mean along ``axis``.

    With a single sample the interval is undefined and returned as NaN.
    """
    x = np.asarray(x, float)
    n = x.shape[axis]
    mean = x.mean(axis)
    if n < 2:
        nan = np.full_like(mean, np.nan)
        return mean, nan, nan
    half = special.stdtrit(n - 1, 0.975) * x.std(axis, ddof=1) / math.sqrt(n)  # Student-t quantile
    return mean, mean - half, mean + half


CONVERGENCE_WINDOW = 5  # trials in the moving average of the convergence criteria
CONVERGENCE_SHARE = 0.10  # how far below the final level, as a share of its gain over R₀


def final_window(n_trials: int) -> int:
    """The number of trials in 'the last 10%' (at least one), rounding halves up (25 -> 3)."""
    return max(1, int(0.1 * n_trials + 0.5))


def trailing_mean(values: np.ndarray, window: int = CONVERGENCE_WINDOW) -> np.ndarray:
    """The trailing ``window``-trial moving average: at trial k the mean of trials k-4 .. k
    (fewer at the start), so a trial's average depends on trials reached by then, never on
    later ones."""
    r = np.asarray(values, float)
    csum = np.concatenate([[0.0], np.cumsum(r)])
    idx = np.arange(1, len(r) + 1)
    lo = np.maximum(idx - window, 0)
    return (csum[idx] - csum[lo]) / (idx - lo)


def first_trial_staying_above(moving: np.ndarray, threshold: float) -> int | None:
    """The first trial k (1-based) from which ``moving`` stays at or above ``threshold``; None
    if its last value is below it."""
    below = np.nonzero(~(moving >= threshold))[0]  # NaN counts as below
    if len(below) == 0:
        return 1
    k = int(below[-1]) + 2  # the trial after the last one below
    return k if k <= len(moving) else None


def convergence_trial(
    returns_mean: np.ndarray, final: float, passive: float, share: float = CONVERGENCE_SHARE
) -> int | None:
    """When the learning curve has reached its final level, as a reader of the paper's plots
    sees it (docs/convergence.md): the first trial k from which the trailing 5-trial average of
    the mean return stays at or above ``final - share * (final - passive)``, 10% of the way back
    from the final level to the passive return R₀ (the zero action held a whole trial). None
    when the final level is no better than R₀: nothing was learned."""
    if not final > passive:
        return None
    return first_trial_staying_above(trailing_mean(returns_mean), final - share * (final - passive))


def convergence_trial_strict(returns_mean: np.ndarray, final: float) -> int | None:
    """The stricter criterion: the first trial k from which the trailing 5-trial average stays
    at or above ``final - 0.05 |final|``. Its band (±55 at a final level of -1100) is far
    narrower than the spread of single seeds, so it mostly measures when the last failed
    seed-trials stop, rather than when the curve levels off."""
    return first_trial_staying_above(trailing_mean(returns_mean), final - 0.05 * abs(final))


GREEDY_TEST_NAME = "return of the greedy policy after the trial (no exploration)"


def dataset(
    returns: np.ndarray,
    seeds: np.ndarray,
    attrs: dict[str, Any],
    evaluation: Any = None,
    env: Any = None,
    dt: float | None = None,
    greedy_returns: np.ndarray | None = None,
) -> xr.Dataset:
    """Returns as an xarray Dataset with dims (seed, trial); ``seed`` holds the seed indices;
    with ``greedy_returns`` (``greedy_test``) also ``greedy_test_returns`` (seed, trial): the
    return of the greedy policy after each trial.

    With an ``evaluation`` (runner.Evaluation) of the final agents it also holds what the
    figures of ``vgbp plot`` need: ``greedy_states`` (seed, time, state), ``greedy_actions``
    (seed, step, action), ``greedy_return`` (seed, start), its mean over the start states
    ``greedy_return_mean`` (seed) and, for a two-dimensional state, ``policy`` (seed,
    <state 0>, <state 1>, action): the greedy action over a grid.
    """
    _n_seeds, n_trials = returns.shape
    ds = xr.Dataset(
        {"returns": (("seed", "trial"), np.asarray(returns, np.float64))},
        coords={
            "seed": np.asarray(seeds, np.int32),
            "trial": np.arange(1, n_trials + 1, dtype=np.int32),
        },
    )
    ds["returns"].attrs.update(long_name="sum of rewards per trial", units="1")
    if greedy_returns is not None:
        ds["greedy_test_returns"] = (("seed", "trial"), np.asarray(greedy_returns, np.float64))
        ds["greedy_test_returns"].attrs.update(long_name=GREEDY_TEST_NAME, units="1")
    if evaluation is not None:
        _add_evaluation(ds, evaluation, env, dt)
    attrs = {**provenance_attrs(), **attrs}
    ds.attrs.update({k: json.dumps(v) if not isinstance(v, str) else v for k, v in attrs.items()})
    return ds


START_LONG_NAME = "start state (trial number modulo the number of starts)"


def _add_evaluation(ds: xr.Dataset, ev: Any, env: Any, dt: float) -> None:
    d, n_a = ev.states.shape[-1], ev.actions.shape[-1]
    names = getattr(env, "state_names", tuple(f"s{i}" for i in range(d)))
    units = getattr(env, "state_units", ("",) * d)
    a_names = getattr(env, "action_names", tuple(f"a{i}" for i in range(n_a)))
    a_units = getattr(env, "action_units", ("",) * n_a)
    steps = ev.actions.shape[2]
    ds.coords["state"] = list(names)
    ds.coords["action"] = list(a_names)
    ds.coords["start"] = np.arange(ev.states.shape[1], dtype=np.int32)
    ds.coords["time"] = np.arange(steps + 1) * dt
    ds.coords["step_time"] = ("step", np.arange(steps) * dt)
    dims = ("seed", "start")
    ds["greedy_states"] = ((*dims, "time", "state"), np.asarray(ev.states, np.float64))
    ds["greedy_actions"] = ((*dims, "step", "action"), np.asarray(ev.actions, np.float64))
    ds["greedy_return"] = (dims, np.asarray(ev.rewards, np.float64).sum(axis=-1))
    ds["greedy_return_mean"] = ds["greedy_return"].mean("start")
    ds["greedy_states"].attrs.update(long_name="greedy trajectory", units=", ".join(units))
    ds["greedy_actions"].attrs.update(long_name="greedy actions", units=", ".join(a_units))
    ds["greedy_return"].attrs.update(long_name="return of the final greedy policy")
    ds["greedy_return_mean"].attrs.update(
        long_name="return of the final greedy policy, mean over the start states"
    )
    ds["start"].attrs.update(long_name=getattr(env, "start_long_name", START_LONG_NAME))
    ds["time"].attrs.update(units="s")
    if ev.policy is not None:
        x0, x1 = (f"map_{n}" for n in names[:2])
        ds.coords[x0] = np.asarray(ev.grid[0], np.float64)
        ds.coords[x1] = np.asarray(ev.grid[1], np.float64)
        ds[x0].attrs.update(units=units[0])
        ds[x1].attrs.update(units=units[1])
        ds["policy"] = (("seed", x0, x1, "action"), np.asarray(ev.policy, np.float64))
        ds["policy"].attrs.update(long_name="greedy action of the final agent", units=a_units[0])


def _none_if_nan(values) -> list:
    return [None if not np.isfinite(v) else float(v) for v in np.atleast_1d(values)]


def versions() -> dict[str, str | None]:
    """The versions a result records (``provenance.versions``)."""
    return provenance.versions()


def provenance_record(cfg: dict[str, Any], n_seeds: int) -> dict[str, Any]:
    """What made a run's rows: its identity (precision, source hash, versions) and the seed
    index of each row, in row order."""
    first = cfg.get("seed", 0)
    seeds = list(range(first, first + n_seeds))
    return {**provenance.identity(), "seed_indices": seeds}


def provenance_attrs() -> dict[str, str]:
    """The identity as attributes of a results.nc (netCDF attributes are text or numbers)."""
    ident = provenance.identity()
    return {**ident, "versions": json.dumps(ident["versions"], sort_keys=True)}


def summarize(
    returns: np.ndarray,
    cfg: dict[str, Any],
    *,
    trial_seconds: float,
    compile_seconds: float,
    run_seconds: float,
    steps: int,
    passive_return: float,
    terminated: np.ndarray | None = None,
    greedy_returns: np.ndarray | None = None,
) -> dict[str, Any]:
    """Every key of ``summary.json`` (``SUMMARY_KEYS``), and ``terminal_fraction``: the fraction
    of the trials in the last 20% that ended early in a terminal state (0 for the pendulum); with
    ``greedy_returns`` (seed, trial; ``greedy_test``) also ``greedy_test_mean`` and
    ``greedy_test_fail_fraction`` per trial (``greedy_summary``)."""
    returns = np.asarray(returns, float)
    n_seeds, n_trials = returns.shape
    mean, lo, hi = mean_ci95(returns, axis=0)
    w = final_window(n_trials)
    final_per_seed = returns[:, -w:].mean(axis=1)
    _final_mean, final_lo, final_hi = mean_ci95(final_per_seed[:, None], axis=0)
    final = float(mean[-w:].mean())
    conv = convergence_trial(mean, final, passive_return)
    return {
        "experiment": cfg["experiment"],
        "env": cfg["env.name"],
        "algorithm": cfg["algorithm"],
        "seeds": int(n_seeds),
        "trials": int(n_trials),
        "trial_seconds": float(trial_seconds),
        "returns_mean": _none_if_nan(mean),
        "returns_min": _none_if_nan(returns.min(axis=0)),
        "returns_max": _none_if_nan(returns.max(axis=0)),
        "ci95_low": _none_if_nan(lo),
        "ci95_high": _none_if_nan(hi),
        "final_return_mean": final,
        "final_return_ci95": _none_if_nan(np.concatenate([final_lo, final_hi])),
        "passive_return": float(passive_return),
        "convergence_trial": conv,
        "convergence_trial_strict": convergence_trial_strict(mean, final),
        "convergence_interaction_seconds": None if conv is None else conv * float(trial_seconds),
        "compile_seconds": float(compile_seconds),
        "run_seconds": float(run_seconds),
        "seed_steps_per_second": float(n_seeds * n_trials * steps / run_seconds),
        "config": cfg,
        "versions": versions(),
        "provenance": provenance_record(cfg, n_seeds),
        "terminal_fraction": terminal_fraction(terminated),
        **({} if greedy_returns is None else greedy_summary(greedy_returns, cfg["env.name"])),
    }


# A failed greedy trial, per system: on the pendulum a swing-up that needs a swing too many
# (about 400 below the learned policies' usual -1100). None for the manipulator, whose returns
# have no such gap (-3000 to -4500 when it works, -40,000 per terminal step).
GREEDY_FAIL = {"pendulum": -1600.0}


def greedy_summary(greedy_returns: np.ndarray, env: str) -> dict[str, list]:
    """The greedy-test mean per trial and, where the system has a failure level (GREEDY_FAIL),
    the share of seeds below it; None where a seed's greedy return is missing (NaN: a sweep
    resumed from chunks computed without it)."""
    g = np.asarray(greedy_returns, float)
    out = {"greedy_test_mean": _none_if_nan(g.mean(axis=0))}
    if env in GREEDY_FAIL:
        failed = (g < GREEDY_FAIL[env]).mean(axis=0)
        out["greedy_test_fail_fraction"] = _none_if_nan(
            np.where(np.isnan(g).any(axis=0), np.nan, failed)
        )
    return out


def final_greedy_summary(greedy_returns: np.ndarray) -> dict[str, Any]:
    """The summary's measure of the final policies, from their greedy returns (seed, start) from
    each start state of the evaluation (one for the pendulum, the four corners of the
    manipulator, 100 random starts of gymnax-pendulum): each seed's mean over the starts, then
    its mean over the seeds with the 95% interval of that mean, and the number of starts."""
    g = np.asarray(greedy_returns, float)
    mean, lo, hi = mean_ci95(g.mean(axis=1)[:, None], axis=0)
    return {
        "final_greedy_return_mean": float(mean[0]),
        "final_greedy_return_ci95": _none_if_nan(np.concatenate([lo, hi])),
        "final_greedy_starts": int(g.shape[1]),
    }


def terminal_fraction(terminated: np.ndarray | None) -> float:
    """The fraction of (seed, trial) pairs in the last 20% of the trials that ended early."""
    if terminated is None:
        return 0.0
    terminated = np.asarray(terminated, bool)
    window = max(1, int(0.2 * terminated.shape[1] + 0.5))
    return float(terminated[:, -window:].mean())


def write_summary(path: Path, summary: dict[str, Any]) -> None:
    atomic_write(path, lambda p: p.write_text(json.dumps(summary, indent=2) + "\n"))


def write_dataset(path: Path, ds: xr.Dataset) -> None:
    """NetCDF-3 through SciPy: readable by ``xarray.open_dataset`` with no HDF5 stack. Its
    attribute ``data_sha256`` is the checksum of its data (``data_checksum``): NetCDF-3 has none
    of its own, and a changed byte in the numbers would otherwise read as another number."""
    ds = ds.assign_attrs(data_sha256=data_checksum(ds))
    atomic_write(path, lambda p: ds.to_netcdf(p, engine="scipy"))


def data_checksum(ds: xr.Dataset) -> str:
    """SHA-256 of every data variable and coordinate of ``ds``: names, shapes and values."""
    digest = hashlib.sha256()
    for name in sorted(map(str, ds.variables)):
        values = np.asarray(ds[name].values)
        if values.dtype.kind in "USO":  # text, however the reader typed it
            values = np.char.encode(values.astype(str), "utf-8")
        digest.update(f"{name}{values.shape}{values.dtype.kind}".encode())
        digest.update(np.ascontiguousarray(values).tobytes())
    return digest.hexdigest()


class DamagedResults(ValueError):
    """A results.nc that cannot be read, or whose data do not match their checksum."""


def open_checked(path: Path) -> xr.Dataset:
    """A results.nc, loaded into memory and checked against its ``data_sha256``;
    ``DamagedResults`` (one line) if it is damaged."""
    try:
        with xr.open_dataset(path) as f:
            ds = f.load()
    except Exception as exc:  # a damaged netCDF file raises any of several errors
        raise DamagedResults(f"{path} is damaged ({type(exc).__name__}: {exc})") from None
    recorded = ds.attrs.get("data_sha256")
    if recorded is not None and recorded != data_checksum(ds):
        raise DamagedResults(f"{path} is damaged: its data do not match their recorded checksum")
    return ds


def load_summary(run_dir: Path) -> dict[str, Any]:
    return json.loads((Path(run_dir) / "summary.json").read_text())


def open_results(run_dir: Path) -> xr.Dataset:
    """The saved (seed, trial) returns of a run directory, checked (``open_checked``)."""
    return open_checked(Path(run_dir) / "results.nc")
