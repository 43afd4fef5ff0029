"""Reliability: bad input, damaged files, interruptions and numerical edge cases.

1. Reproducibility: the same command gives the same numbers, and a seed gives bitwise the same
   numbers alone (``--seeds 1 --seed s``) as inside a batch (``--seeds 4``), for every algorithm
   (fixed micro-batches: each run is computed by the same code whatever runs beside it).
2. Numerical robustness: the kernels (LLR, LSTD, RBF) under degenerate input, and whole tiny runs
   under extreme but valid settings (the ends of the schema's ranges), give no NaN or Inf.
3. Validated configuration (hypothesis): values inside the schema's ranges are accepted (and a few
   of them run with finite returns); values outside, wrong types, unknown keys, K > N and wrong
   list lengths are refused by ``vgbp run`` with status 2, one line on stderr and nothing written.
   The strategies read the ranges from ``config.schema``; the float32-sensitive ranges themselves
   (LLR ridges, ``critic.a0``, learning rates) are pinned by a test of their own.
4. Files: results in ``--out`` are kept without ``--force`` and replaced with it, a run leaves no
   temporary file behind, and an ``--out`` that cannot be a folder is refused before the run.

What does not hold yet is marked ``xfail(strict=True)`` with what was measured, so that a fix
shows up as an unexpected pass.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import hypothesis
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr
from llrhelp import empty, spec_of

from vgbp_jax import cli, config, envs, runner
from vgbp_jax.approx import llr, lstd, rbf

NAME = "pendulum-vgbp-lstd"
BASELINES = ("pendulum-vgbp-llr", "pendulum-mlac", "pendulum-sarsa")
SMALL_MODEL = {"model.memory": 200, "model.neighbours": 10}
SMALL_CRITIC = {"critic.memory": 200, "critic.neighbours": 10}
TINY = {  # settings that keep a run fast: small memories and RBF grids
    "pendulum-vgbp-lstd": {**SMALL_MODEL, "critic.rbf.counts": [6, 6]},
    "pendulum-vgbp-llr": {**SMALL_MODEL, **SMALL_CRITIC},
    "pendulum-mlac": {**SMALL_MODEL, **SMALL_CRITIC, "actor.memory": 200},
    "pendulum-sarsa": {"critic.rbf.counts": [6, 6]},
}
TRIALS = 3


def toml_value(v) -> str:
    """VALUE of ``--set KEY=VALUE`` in TOML syntax."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, str):
        return json.dumps(v)
    return repr(v)


def set_args(overrides: dict) -> list[str]:
    return [a for k, v in overrides.items() for a in ("--set", f"{k}={toml_value(v)}")]


def run_main(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    return rc, out.getvalue(), err.getvalue()


def assert_one_error_line(err: str):
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("vgbp: error:"), err
    assert len(lines[0]) > len("vgbp: error: "), err


def nc_returns(out: Path) -> tuple[np.ndarray, np.ndarray]:
    with xr.open_dataset(out / "results.nc") as ds:
        return ds["returns"].values.copy(), ds["seed"].values.copy()


def snapshot(folder: Path) -> dict:
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.iterdir())}


def hidden_files(folder: Path) -> list[str]:
    return [str(p) for p in folder.rglob("*") if p.name.startswith(".")]


def tiny_config(name: str, overrides: dict | None = None) -> dict:
    return config.load(name, {**TINY[name], "trials": TRIALS, "devices": 1, **(overrides or {})})


@pytest.fixture(scope="module", autouse=True)
def compilation_cache():
    """The persistent compilation cache, as every ``vgbp run`` turns it on (the test session's
    own folder, see conftest.py): programs whose static part repeats load instead of compiling."""
    cli.enable_compilation_cache()


# ------------------------------------------------------------------------------------------------
# 1. Reproducibility

CLI_RUN = [
    "run",
    NAME,
    "--seeds",
    "4",
    "--seed",
    "0",
    "--trials",
    str(TRIALS),
    "--devices",
    "1",
    "--no-progress",
    *set_args(TINY[NAME]),
]


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reliability") / "first"
    rc, _, stderr = run_main([*CLI_RUN, "--out", str(out)])
    assert rc == 0, stderr
    return out


@pytest.mark.slow
def test_the_same_command_twice_gives_identical_results(first_run, tmp_path):
    out = tmp_path / "second"
    rc, _, stderr = run_main([*CLI_RUN, "--out", str(out)])
    assert rc == 0, stderr
    old = json.loads((first_run / "summary.json").read_text())
    new = json.loads((out / "summary.json").read_text())
    for key in ("returns_mean", "returns_min", "returns_max", "final_return_mean"):
        assert new[key] == old[key], key
    assert len(new["returns_mean"]) == TRIALS
    (r_old, s_old), (r_new, s_new) = nc_returns(first_run), nc_returns(out)
    assert r_old.shape == (4, TRIALS)
    np.testing.assert_array_equal(s_new, s_old)
    np.testing.assert_array_equal(r_new, r_old)


def test_a_seed_alone_equals_the_seed_in_a_batch_on_the_command_line(first_run, tmp_path):
    """``--seeds 1 --seed 2`` against seed 2 of ``--seeds 4 --seed 0``, every trial."""
    out = tmp_path / "alone"
    argv = [*CLI_RUN, "--out", str(out)]
    argv[argv.index("--seeds") + 1], argv[argv.index("--seed") + 1] = "1", "2"
    rc, _, stderr = run_main(argv)
    assert rc == 0, stderr
    alone, seeds = nc_returns(out)
    batch, batch_seeds = nc_returns(first_run)
    np.testing.assert_array_equal(seeds, [2])
    np.testing.assert_array_equal(batch_seeds, [0, 1, 2, 3])
    np.testing.assert_array_equal(alone[0], batch[2])  # bitwise: fixed micro-batches


@pytest.mark.parametrize("name", BASELINES)
def test_a_seed_alone_equals_the_seed_in_a_batch(name):
    """Bitwise, every trial (the default micro-batch: see runner.build)."""
    batch = runner.run(tiny_config(name, {"seeds": 4, "seed": 0})).returns
    alone = runner.run(tiny_config(name, {"seeds": 1, "seed": 2})).returns
    assert batch.shape == (4, TRIALS) and alone.shape == (1, TRIALS)
    assert np.all(np.isfinite(batch))
    assert len(np.unique(batch[:, 0])) == 4  # the seeds differ, so the comparison means something
    np.testing.assert_array_equal(alone[0], batch[2])


MICRO_BATCH_REASON = (
    "measured with micro_batch=0 (every run of a device at once, so the batch shape follows the "
    "number of seeds): trial 3 of seed 2 alone differs from seed 2 in a batch of 4 by 2.6e-5 "
    "(VGBP-LSTD) and 2.3e-2 (MLAC) relative; trials 1-2 agree to 1.1e-7; VGBP-LLR agrees "
    "exactly and Sarsa to 1.1e-7. Cause: XLA:CPU contracts a*b+c into an FMA within a fusion "
    "only, and fusions differ for a batch of 1 (whose run axis XLA removes) and of 4: e.g. "
    "MLAC's actor update pi(s) + alpha*g rounds once alone, twice in the batch; the reward "
    "-(q s s + p a a) and RBF features differ the same way; and llr.fit's neighbour means "
    "dx @ w, y @ w become [3,K]x[K] dots alone and [4,3,K]x[4,K] batched dots, summed in another "
    "order. With --xla_cpu_max_isa=AVX (no FMA instructions) trial 3 differs by 6.0e-6 "
    "(VGBP-LSTD) and 6.0e-8 (MLAC) only, and Sarsa agrees bitwise"
)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=MICRO_BATCH_REASON)
@pytest.mark.parametrize("name", ["pendulum-vgbp-lstd", "pendulum-mlac"])
def test_a_seed_alone_equals_the_seed_in_a_batch_without_micro_batches(name):
    if "micro_batch" not in config.schema():
        pytest.skip("no micro_batch setting")
    batch = runner.run(tiny_config(name, {"seeds": 4, "seed": 0, "micro_batch": 0})).returns
    alone = runner.run(tiny_config(name, {"seeds": 1, "seed": 2, "micro_batch": 0})).returns
    np.testing.assert_allclose(alone[0], batch[2], rtol=1e-5)


# ------------------------------------------------------------------------------------------------
# 2. Numerical robustness: the kernels

PERIODIC = (True, False, False)  # the pendulum model's inputs: angle, velocity, action
SCALING = np.array([1.0, 0.1, 1.0], np.float32)
K = 10
Q = np.array([3.1, -0.5, 0.0], np.float32)  # near the wrap at +-pi
SLOPES = np.array([[0.1, 0.03, 0.02], [-0.5, 0.9, 0.7]], np.float32)
INTERCEPT = np.array([0.05, -0.2], np.float32)

llr_query = jax.jit(llr.query, static_argnums=0)  # the spec is static


def offsets(x: np.ndarray, q: np.ndarray) -> np.ndarray:
    d = (x - q[:, None]).astype(np.float64)
    d[0] = (d[0] + np.pi) % (2 * np.pi) - np.pi
    return d


def affine(x: np.ndarray) -> np.ndarray:
    """The true local model around Q: y = SLOPES (x - Q) + INTERCEPT (angle wrapped)."""
    return (SLOPES @ offsets(x, Q) + INTERCEPT[:, None]).astype(np.float32)


def memory(x: np.ndarray, y: np.ndarray, slots: int = 50) -> llr.LLRMemory:
    """An LLR memory of ``slots`` slots holding the columns of x, y as its valid samples."""
    n = x.shape[1]
    xs, ys, valid = np.zeros((3, slots)), np.zeros((2, slots)), np.zeros(slots, bool)
    xs[:, :n], ys[:, :n], valid[:n] = x, y, True
    return llr.LLRMemory(
        jnp.asarray(xs, jnp.float32),
        jnp.asarray(ys, jnp.float32),
        jnp.asarray(valid),
        jnp.asarray(n, jnp.int32),
    )


def query(mem, q=Q, ridge=1e-6) -> np.ndarray:
    spec = spec_of(mem, K, PERIODIC)
    beta = llr_query(spec, mem, jnp.asarray(q), jnp.asarray(SCALING), jnp.float32(ridge))
    beta = np.asarray(beta)
    assert beta.shape == (2, 4)
    assert np.all(np.isfinite(beta)), beta
    return beta


def near_q(rng, n: int, spread=(0.1, 1.0, 0.5)) -> np.ndarray:
    x = Q[:, None] + np.asarray(spread)[:, None] * rng.normal(size=(3, n))
    x[0] = (x[0] + np.pi) % (2 * np.pi) - np.pi  # stored angles are wrapped
    return x.astype(np.float32)


def test_llr_with_fewer_valid_samples_than_k(rng):
    """Four samples (n + 1: an affine fit in 3 inputs is exactly determined) in a 50-slot memory,
    K = 10: the six empty slots picked get weight 0 and the fit recovers the affine function."""
    x = near_q(rng, 4)
    mem = memory(x, affine(x))
    _, weight = llr.nearest(spec_of(mem, K, PERIODIC), mem, jnp.asarray(Q), jnp.asarray(SCALING))
    assert float(jnp.sum(weight)) == 4.0
    beta = query(mem)
    np.testing.assert_allclose(beta[:, :3], SLOPES, atol=2e-3)
    np.testing.assert_allclose(beta[:, 3], INTERCEPT, atol=1e-4)


def test_llr_with_one_or_two_samples(rng):
    x = near_q(rng, 1)
    beta = query(memory(x, affine(x)))
    np.testing.assert_array_equal(beta[:, :3], 0.0)  # no spread: no slope
    np.testing.assert_allclose(beta[:, 3], affine(x)[:, 0], rtol=1e-6)
    x = near_q(rng, 2)
    beta = query(memory(x, affine(x)))  # under-determined: the ridge picks a small solution
    assert np.max(np.abs(beta)) < 10.0


def test_llr_with_identical_neighbours(rng):
    x = np.repeat(near_q(rng, 1), 30, axis=1)
    y = np.repeat(np.array([[0.1], [-0.3]], np.float32), 30, axis=1)
    beta = query(memory(x, y))
    np.testing.assert_array_equal(beta[:, :3], 0.0)
    np.testing.assert_allclose(beta[:, 3], [0.1, -0.3], rtol=1e-6)
    # the same input with different outputs: no slope, the prediction an average of them
    y = rng.normal(size=(2, 30)).astype(np.float32)
    beta = query(memory(x, y))
    np.testing.assert_array_equal(beta[:, :3], 0.0)
    assert np.all(y.min(axis=1) <= beta[:, 3]) and np.all(beta[:, 3] <= y.max(axis=1))


def test_llr_with_the_same_action_in_every_neighbour(rng):
    """Rank-deficient: no spread in the action. The state slopes are fitted, the action slope is
    0 (the documented behaviour of the centred ridge fit), nothing is NaN."""
    x = near_q(rng, 30)
    x[2] = 0.5
    beta = query(memory(x, affine(x)))
    np.testing.assert_allclose(beta[:, :2], SLOPES[:, :2], atol=2e-3)
    np.testing.assert_allclose(beta[:, 2], 0.0, atol=1e-6)


def test_llr_with_an_empty_memory():
    mem = empty(50, 3, 2)
    idx, weight = llr.nearest(spec_of(mem, K, PERIODIC), mem, jnp.asarray(Q), jnp.asarray(SCALING))
    np.testing.assert_array_equal(np.asarray(weight), 0.0)
    assert idx.shape == (K,)
    np.testing.assert_array_equal(query(mem), 0.0)


# The two valid samples the MLAC process model holds at step 1 of seed 0 (tiny settings), and the
# query MLAC makes there, (s_1, a_1): two samples have a rank-one centred covariance.
TWO_SAMPLES = (
    np.array([[-np.pi, 3.128167], [0.0, -0.8800235], [-1.0353731, 0.0]], np.float32),
    np.array([[-0.01342583, -0.0246222], [-0.8800235, 0.1321432]], np.float32),
    np.array([3.128167, -0.8800235, 0.0], np.float32),
)

# The smallest valid LLR ridge (the schema's, 1e-8 for model, critic and actor). At 1e-9 the
# collinear inputs gave |beta| = 1.4e7: in float32 the ridge was lost against offset variances of
# 0.04-0.15 (measured), which is why the schema stops at 1e-8 (|beta| = 1.2 there).
MIN_RIDGE = config.schema("pendulum", "mlac")["model.ridge"].lo


def _collinear(rng):
    """30 samples whose action is half their velocity: collinear inputs, up to rounding."""
    x = near_q(rng, 30)
    x[2] = 0.5 * x[1]
    return x, affine(x), Q


@pytest.mark.parametrize(
    ("case", "ridge"),
    [
        ("two samples", 1e-6),
        ("two samples", MIN_RIDGE),
        ("collinear", 1e-6),
        ("collinear", MIN_RIDGE),
    ],
)
def test_llr_rank_deficient_fit_stays_bounded(case, ridge, rng):
    """Two samples (a rank-one covariance) or collinear inputs, down to the smallest valid ridge:
    the slopes stay finite and bounded (the pivot floor of llr.spd_solve)."""
    config.load("pendulum-mlac", {"model.ridge": ridge})  # a valid ridge
    x, y, q = TWO_SAMPLES if case == "two samples" else _collinear(rng)
    beta = query(memory(x, y, slots=200), q=q, ridge=ridge)
    assert np.max(np.abs(beta)) < 1e3, beta


@pytest.mark.parametrize("case", ["two samples", "collinear"])
def test_llr_pivot_floor_keeps_a_ridgeless_fit_finite(case, rng):
    """The kernel with no ridge at all (below anything the schema accepts): llr.spd_solve floors
    each Cholesky pivot at eps^2 |a_jj| + tiny, so a pivot that cancels gives large but finite
    slopes (measured 1.6e20 and 1.4e7; with a floor of finfo.tiny only, NaN and 6.3e29)."""
    x, y, q = TWO_SAMPLES if case == "two samples" else _collinear(rng)
    beta = query(memory(x, y, slots=200), q=q, ridge=0.0)  # finite (query asserts it)
    assert np.max(np.abs(beta)) < 1e25, beta


def collinear_features(rng, steps=100, p=12, eps=0.0) -> tuple[np.ndarray, np.ndarray]:
    """Normalised features whose columns are all (nearly, for eps > 0) the same: a rank-one
    (nearly) E^T D, so A = a0 I + E^T D is as ill-conditioned as a0 makes it."""
    base = rng.random((steps + 1, 1))
    feats = base * np.ones((1, p)) + eps * rng.random((steps + 1, p))
    feats = (feats / feats.sum(axis=1, keepdims=True)).astype(np.float32)
    r = (-10.0 * rng.random(steps)).astype(np.float32)
    return feats, r


def lstd_trials(feats, r, a0, solver, trials=5, gamma=0.97, lam=0.3) -> lstd.LSTDState:
    steps = len(r)
    ones = jnp.ones(steps, jnp.float32)

    @jax.jit
    def update(state):
        g, lam_ = jnp.float32(gamma), jnp.float32(lam)
        e, d, eb = lstd.trial_statistics(feats[:-1], feats[1:], r, ones, g, lam_, ones)
        return lstd.update(state, e, d, eb, solver)

    state = lstd.init(feats.shape[1], jnp.float32(a0), solver, jnp.float32)
    for _ in range(trials):
        state = update(state)
    return state


def lstd_reference(feats, r, a0, trials=5, gamma=0.97, lam=0.3) -> np.ndarray:
    """theta = A^-1 b in float64, eqs. (36)-(39) written out."""
    phi, phi_next = feats[:-1].astype(np.float64), feats[1:].astype(np.float64)
    k = np.arange(len(r))
    lag = k[:, None] - k[None, :]
    e = np.where(lag >= 0, (lam * gamma) ** np.maximum(lag, 0), 0.0) @ phi
    a = a0 * np.eye(phi.shape[1]) + trials * e.T @ (phi - gamma * phi_next)
    return np.linalg.solve(a, trials * e.T @ r.astype(np.float64))


# The smallest valid critic.a0 (1e-4: A_0^-1 = I / a0 is carried in float32).
MIN_A0 = config.schema("pendulum", "vgbp-lstd")["critic.a0"].lo


def stationary_features(steps=100) -> tuple[np.ndarray, np.ndarray]:
    """Every step at the hanging state: identical feature rows, the reward of that state."""
    grid = rbf.make_grid([6, 6], [-np.pi, -25.0], [np.pi, 25.0], (True, False), jnp.float32)
    phi = np.asarray(rbf.features(grid, jnp.asarray([-np.pi, 0.0], jnp.float32)))
    return np.repeat(phi[None], steps + 1, axis=0), np.full(steps, -49.348, np.float32)


def ill_conditioned(case: str, rng) -> tuple[np.ndarray, np.ndarray, dict]:
    """Features, rewards and lstd_trials' keywords of a case: (nearly) collinear features over 5
    trials, or one trial spent at one state with gamma = 0 (explore.sigma = 0 keeps the pendulum
    hanging at rest: every feature row the same, E^T D rank one)."""
    if case == "stationary":
        return (*stationary_features(), {"trials": 1, "gamma": 0.0})
    eps = {"collinear": 0.0, "nearly-1e-6": 1e-6, "nearly-1e-3": 1e-3}[case]
    return (*collinear_features(rng, eps=eps), {})


@pytest.mark.parametrize("solver", lstd.SOLVERS)
@pytest.mark.parametrize("case", ["collinear", "nearly-1e-6", "nearly-1e-3", "stationary"])
def test_lstd_with_an_ill_conditioned_a_stays_finite(solver, case, rng):
    """a0 at the smallest value the schema accepts (1e-4) and an A as ill-conditioned as the
    features make it: every leaf of the LSTD state and V = phi theta stay finite."""
    assert config.load(NAME, {"critic.a0": MIN_A0})["critic.a0"] == MIN_A0
    feats, r, kwargs = ill_conditioned(case, rng)
    state = lstd_trials(feats, r, MIN_A0, solver, **kwargs)
    for name, x in zip(state._fields, state, strict=True):
        assert np.all(np.isfinite(np.asarray(x))), name
    assert np.all(np.isfinite(feats[:-1] @ np.asarray(state.theta)))


WOODBURY_REASON = (
    "measured: one trial at one state with gamma = 0 and a0 = 1e-4 (the smallest valid a0): the "
    "Woodbury solver gives V = -63.15 where float64 gives -49.35 (relative error 0.28; 0.21 at "
    "a0 = 1e-3, 6e-6 at 0.5), the solve solver is within 7e-7. Woodbury carries C = A^-1 = "
    "I / a0 = 1e4 I in float32 and subtracts from it, chunk by chunk, rank-20 corrections of "
    "nearly its own size along the one feature direction, which cancel in float32 (for the "
    "collinear features at a0 = 1e-4 it is within 7.9e-5)"
)


@pytest.mark.parametrize(
    ("case", "solver", "a0"),
    [
        ("collinear", "solve", 0.5),
        ("collinear", "woodbury", 0.5),
        ("collinear", "solve", MIN_A0),
        ("collinear", "woodbury", MIN_A0),
        ("stationary", "solve", 0.5),
        ("stationary", "woodbury", 0.5),
        ("stationary", "solve", MIN_A0),
        pytest.param(
            "stationary",
            "woodbury",
            MIN_A0,
            marks=pytest.mark.xfail(strict=True, reason=WOODBURY_REASON),
        ),
    ],
)
def test_lstd_values_match_float64_for_an_ill_conditioned_a(case, solver, a0, rng):
    """V = phi theta within 1e-3 (relative to max |V|) of eqs. (36)-(39) in float64."""
    feats, r, kwargs = ill_conditioned(case, rng)
    theta = np.asarray(lstd_trials(feats, r, a0, solver, **kwargs).theta)
    v_ref = feats[:-1].astype(np.float64) @ lstd_reference(feats, r, a0, **kwargs)
    v = feats[:-1] @ theta
    assert np.max(np.abs(v - v_ref)) <= 1e-3 * np.max(np.abs(v_ref))


FAR = [(1e6, 1e4), (-1e6, -1e4), (1e6, -1e4), (0.0, 1e4), (-1e6, 0.0), (np.pi, -1e4)]


@pytest.mark.parametrize("counts", [(20, 20), (6, 6)], ids=["20x20", "6x6"])
@pytest.mark.parametrize("state", FAR, ids=[f"{a:g},{b:g}" for a, b in FAR])
def test_rbf_far_outside_the_grid(counts, state, rng):
    grid = rbf.make_grid(counts, [-np.pi, -25.0], [np.pi, 25.0], (True, False), jnp.float32)
    s = jnp.asarray(state, jnp.float32)
    theta = jnp.asarray(rng.normal(size=math.prod(counts)), jnp.float32)
    phi, jac = jax.jit(rbf.features_and_jacobian)(grid, s)
    grad = jax.jit(rbf.value_gradient)(theta, grid, s)
    value = jax.jit(rbf.value)(theta, grid, s)
    for x in (phi, jac, grad, value):
        assert np.all(np.isfinite(np.asarray(x)))
    assert np.all(np.asarray(phi) >= 0.0)
    assert float(jnp.sum(phi)) == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose(grad, theta @ jac, rtol=1e-4, atol=1e-4)
    if abs(state[1]) > 25.0:  # saturated on the outermost velocity centre
        edge = jnp.asarray([state[0], np.sign(state[1]) * 1e3], jnp.float32)
        # (jitted both: a float32 angle of 1e6 wraps with an error of its ulp, 0.06, which
        # differs between compiled and eager evaluation)
        np.testing.assert_allclose(phi, jax.jit(rbf.features)(grid, edge), atol=1e-6)


def test_rbf_far_outside_a_four_dimensional_grid():
    env, _ = envs.make("manipulator")
    low, high = [-1.2, -0.8, -1.2, -0.8], [1.2, 0.8, 1.2, 0.8]
    grid = rbf.make_grid([5, 3, 5, 3], low, high, env.periodic(), jnp.float32)
    for s in ([1e6, 1e4, -1e6, -1e4], [-1e6, 0.0, 0.0, 1e4]):
        phi, jac = rbf.features_and_jacobian(grid, jnp.asarray(s, jnp.float32))
        assert np.all(np.isfinite(np.asarray(phi))) and np.all(np.isfinite(np.asarray(jac)))
        assert float(jnp.sum(phi)) == pytest.approx(1.0, abs=1e-5)


# ------------------------------------------------------------------------------------------------
# 2. Numerical robustness: whole runs with extreme but valid settings
#
# One compiled program per algorithm: the extreme settings are traced, so they are rows of the
# run axis of one program (as the points of a sweep are), each row one setting.

_PROGRAMS: dict = {}


def run_rows(name: str, rows: list[dict]) -> tuple[np.ndarray, list[list[str]]]:
    """Returns (R, trials) and, per row, the final agent-state leaves that are not finite."""
    cfgs = [tiny_config(name, {"seeds": 1, **row}) for row in rows]
    static = config.static_part(cfgs[0])
    assert all(config.static_part(c) == static for c in cfgs), "only traced settings may vary"
    if static not in _PROGRAMS:
        _PROGRAMS[static] = runner.build(
            {k: list(v) if isinstance(v, tuple) else v for k, v in static}
        )
    prog = _PROGRAMS[static]
    size = cfgs[0].get("micro_batch") or 8  # one shape for every call: compiled once
    returns, bad = [], []
    for lo in range(0, len(cfgs), size):
        chunk = cfgs[lo : lo + size]
        n = len(chunk)
        chunk = chunk + [chunk[-1]] * (size - n)
        hp = jax.tree.map(lambda *xs: np.concatenate(xs), *[runner.batch_hp(c, 1) for c in chunk])
        seeds = np.array([c["seed"] for c in chunk], np.uint32)
        r, *_, state = prog.fn(seeds, prog.place(hp))
        returns.append(np.asarray(r)[:n])
        leaves = jax.tree_util.tree_leaves_with_path(state)
        for i in range(n):
            bad.append(
                [
                    jax.tree_util.keystr(path)
                    for path, x in leaves
                    if jnp.issubdtype(x.dtype, jnp.floating)
                    and not np.all(np.isfinite(np.asarray(x)[i]))
                ]
            )
    return np.concatenate(returns), bad


def range_lo(name: str, key: str) -> float:
    return config.schema("pendulum", name.removeprefix("pendulum-"))[key].lo


def range_hi(name: str, key: str) -> float:
    return config.schema("pendulum", name.removeprefix("pendulum-"))[key].hi


def at_bounds(name: str, *keys: str, ends=("lo", "hi")) -> dict:
    """``KEY=VALUE``: {KEY: VALUE} rows at the ends of the keys' (closed) ranges."""
    rows = {}
    for key in keys:
        for end in ends:
            value = (range_lo if end == "lo" else range_hi)(name, key)
            rows[f"{key}={value:g}"] = {key: value}
    return rows


LSTD, LLR, MLAC, SARSA = (
    "pendulum-vgbp-lstd",
    "pendulum-vgbp-llr",
    "pendulum-mlac",
    "pendulum-sarsa",
)
COMMON = {
    "lambda=0": {"critic.lambda": 0.0},
    "lambda=1": {"critic.lambda": 1.0},
    "sigma=0": {"explore.sigma": 0.0},
    "gamma=0": {"gamma": 0.0},
}
EXTREMES = {  # ridges of 1e-9 and 1e3, a0 of 1e-4 and 1e6, learning rates of 10 (the schema's)
    LSTD: {
        **COMMON,
        **at_bounds(LSTD, "model.ridge", "critic.a0"),
        # found by hypothesis with a0 = 1e-7 (then valid): the pendulum never leaves the
        # hanging state, every feature row is the same (see test_lstd_with_an_ill_...[stationary])
        "sigma=0,gamma=0,a0=min": {
            "explore.sigma": 0.0,
            "gamma": 0.0,
            "critic.a0": range_lo(LSTD, "critic.a0"),
        },
    },
    LLR: {
        **COMMON,
        **at_bounds(LLR, "model.ridge", ends=("lo",)),
        **at_bounds(LLR, "critic.ridge"),
        **at_bounds(LLR, "critic.alpha", ends=("hi",)),
    },
    MLAC: {
        **COMMON,
        **at_bounds(MLAC, "model.ridge", "critic.ridge", "actor.ridge", ends=("lo",)),
        **at_bounds(MLAC, "critic.alpha", "actor.alpha", ends=("hi",)),
    },
    SARSA: {
        "lambda=0": {"critic.lambda": 0.0},
        "lambda=1": {"critic.lambda": 1.0},
        "gamma=0": {"gamma": 0.0},
        "greedy": {"explore.epsilon_min": 0.0, "explore.epsilon_decay": 0.0},
        "random": {"explore.epsilon_min": 1.0},
        **at_bounds(SARSA, "critic.alpha", ends=("hi",)),
    },
}
ALPHA_REASON = (
    "measured (tiny settings, 3 trials, seed 0): critic.alpha = 10, the largest the schema "
    "accepts, gives NaN returns from trial 2 for VGBP-LLR and MLAC (critic, actor and model "
    "memories NaN) and a non-finite Sarsa theta after trial 3 (its returns still finite); "
    "critic.alpha = 5 and below is finite for all three, and MLAC's actor.alpha = 10 too. The TD "
    "step alpha * delta likely overshoots, growing the values until they overflow"
)
KNOWN = {
    (LLR, "critic.alpha=10"): ALPHA_REASON,
    (MLAC, "critic.alpha=10"): ALPHA_REASON,
    (SARSA, "critic.alpha=10"): ALPHA_REASON,
}


@functools.cache
def extreme_runs(name: str) -> dict:
    returns, bad = run_rows(name, list(EXTREMES[name].values()))
    return dict(zip(EXTREMES[name], zip(returns, bad, strict=True), strict=True))


def _extreme_params():
    for name, rows in EXTREMES.items():
        for label in rows:
            reason = KNOWN.get((name, label))
            marks = [pytest.mark.xfail(strict=True, reason=reason)] if reason else []
            yield pytest.param(
                name, label, marks=marks, id=f"{name.removeprefix('pendulum-')}-{label}"
            )


@pytest.mark.parametrize(("name", "label"), list(_extreme_params()))
def test_extreme_but_valid_settings_give_finite_runs(name, label):
    returns, bad_state = extreme_runs(name)[label]
    assert returns.shape == (TRIALS,)
    assert np.all(np.isfinite(returns)), returns
    assert not bad_state, f"non-finite final state: {bad_state}"


def test_zero_exploration_never_moves_the_pendulum():
    """sigma = 0: the optimistic critic's gradient is 0, so the first actions are 0; the model
    then holds action 0 only, so its action slope is 0 (rank-deficient fit) and so is every later
    action: every trial is the zero-action trial."""
    for name in ("pendulum-vgbp-lstd", "pendulum-mlac"):
        returns, _ = extreme_runs(name)["sigma=0"]
        np.testing.assert_allclose(returns, -4934.8, rtol=1e-4)  # the zero-action return


# ------------------------------------------------------------------------------------------------
# 3. Validated configuration, property-based


def floats_in(lo=None, hi=None, *, lo_open=False, hi_open=False):
    """Floats in the range that float32 can hold too: a smaller magnitude than its smallest normal
    number would become 0 or lose its digits, which the command line refuses without --x64."""
    return st.floats(
        min_value=lo,
        max_value=hi,
        exclude_min=lo_open,
        exclude_max=hi_open,
        allow_nan=False,
        allow_infinity=False,
    ).filter(lambda v: v == 0 or abs(v) >= np.finfo(np.float32).tiny)


def log_uniform(lo: float, hi: float):
    """Floats spread evenly over the decades of [lo, hi] (clamped: 10**log10(lo) may round)."""
    exponents = st.floats(math.log10(lo), math.log10(hi))
    return exponents.map(lambda e: min(max(float(10.0**e), lo), hi))


SCHEMA = config.schema("pendulum", "vgbp-lstd")
SCHEMAS = {
    name: config.schema("pendulum", name.removeprefix("pendulum-")) for name in (NAME, *BASELINES)
}


RIDGES = [
    (LSTD, "model.ridge"),
    (LLR, "model.ridge"),
    (LLR, "critic.ridge"),
    (MLAC, "model.ridge"),
    (MLAC, "critic.ridge"),
    (MLAC, "actor.ridge"),
]
RATE_KEYS = [
    (LLR, "critic.alpha"),
    (MLAC, "critic.alpha"),
    (MLAC, "actor.alpha"),
    (SARSA, "critic.alpha"),
]


def in_range(key: str, schema: dict | None = None):
    """Valid values of a setting, from its schema entry: its choices, or its kind and range (a
    list as long as the default). A float range with positive ends is sampled over its decades
    too: the small ridges and a0 are where float32 breaks down."""
    s = (schema or SCHEMA)[key]
    if s.choices is not None:
        return st.sampled_from(s.choices)
    kind = s.kind.removesuffix("[]")
    if kind == "int":
        item = st.integers(s.lo, s.hi)
    else:
        item = floats_in(s.lo, s.hi, lo_open=s.lo_open, hi_open=s.hi_open)
        if s.lo is not None and s.lo > 0 and s.hi is not None:
            item = st.one_of(item, log_uniform(s.lo, s.hi))
    if s.kind.endswith("[]"):
        return st.lists(item, min_size=len(s.default), max_size=len(s.default))
    return item


VALID_KEYS = (  # keys of pendulum-vgbp-lstd, static and traced
    "gamma",
    "critic.lambda",
    "critic.a0",
    "critic.solver",
    "explore.sigma",
    "explore.every",
    "model.ridge",
    "model.scaling",
    "model.replace",
    "model.query_action",
    "env.dt",
    "env.a_max",
    "env.q",
    "env.substeps",
    "env.steps",
    "trials",
    "seeds",
    "seed",
)  # (not devices: critic.solver = solve refuses devices > 1)
VALID = {key: in_range(key) for key in VALID_KEYS}


@st.composite
def valid_overrides(draw) -> dict:
    keys = draw(st.lists(st.sampled_from(sorted(VALID)), max_size=6, unique=True))
    overrides = {k: draw(VALID[k]) for k in keys}
    if draw(st.booleans()):  # K <= N
        n = draw(st.integers(1, 10_000_000))
        overrides["model.memory"] = n
        overrides["model.neighbours"] = draw(st.integers(1, n))
    if draw(st.booleans()):  # at most 20000 basis functions
        a = draw(st.integers(1, 10_000))
        overrides["critic.rbf.counts"] = [a, draw(st.integers(1, min(10_000, 20_000 // a)))]
    if "seed" in overrides:  # the last seed index below the limit (else refused: test_provenance)
        seeds = overrides.get("seeds", config.load(NAME)["seeds"])
        overrides["seed"] = min(overrides["seed"], config.SEED_LIMIT - seeds)
    return overrides


@hypothesis.settings(max_examples=60, deadline=None)
@hypothesis.given(valid_overrides())
def test_valid_overrides_are_accepted(overrides):
    cfg = config.load(NAME, overrides)
    for key, value in overrides.items():
        assert cfg[key] == value, key
    # the same through the command line's KEY=VALUE syntax: floats survive the round trip exactly
    parsed = dict(config.parse_override(f"{k}={toml_value(v)}") for k, v in overrides.items())
    assert config.load(NAME, parsed) == cfg


BASELINE_KEYS = [*RATE_KEYS, *[(name, key) for name, key in RIDGES if name != LSTD]]
RATES = {  # the baselines' learning rates and LLR ridges, by experiment
    name: {key: in_range(key, SCHEMAS[name]) for n, key in BASELINE_KEYS if n == name}
    for name in dict.fromkeys(n for n, _ in BASELINE_KEYS)
}


@hypothesis.settings(max_examples=30, deadline=None)
@hypothesis.given(
    st.sampled_from(sorted(RATES)).flatmap(
        lambda name: st.tuples(st.just(name), st.fixed_dictionaries({}, optional=RATES[name]))
    )
)
def test_valid_rates_and_ridges_of_the_baselines_are_accepted(case):
    name, overrides = case
    cfg = config.load(name, overrides)
    for key, value in overrides.items():
        assert cfg[key] == value, key


# The ranges float32 sets (config.py): every LLR ridge in [1e-8, 1e3], critic.a0 in [0.01, 1e6]
# (A_0^-1 is carried in float32), the learning rates in (0, 10]. Pinned here: the strategies
# above and below read the schema, so they follow it wherever it goes.
PINNED = [
    *[(name, key, 1e-8, 1e3, False) for name, key in RIDGES],
    (LSTD, "critic.a0", 0.01, 1e6, False),
    *[(name, key, 0.0, 2.0, True) for name, key in RATE_KEYS],
]


@pytest.mark.parametrize(
    ("name", "key", "lo", "hi", "lo_open"),
    PINNED,
    ids=[f"{n.removeprefix('pendulum-')}-{k}" for n, k, *_ in PINNED],
)
def test_the_float32_sensitive_ranges(name, key, lo, hi, lo_open):
    """The schema's range, and config.load at its edges: lo (unless open) and hi accepted, the
    next floats beyond them refused."""
    s = SCHEMAS[name][key]
    assert (s.lo, s.hi, s.lo_open, s.hi_open) == (lo, hi, lo_open, False)
    if not lo_open:
        assert config.load(name, {key: lo})[key] == lo
    assert config.load(name, {key: hi})[key] == hi
    for bad in (lo if lo_open else math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf)):
        with pytest.raises(config.ConfigError, match=key.replace(".", r"\.")):
            config.load(name, {key: bad})


# Traced keys only: every example runs on one compiled program. critic.a0 and model.ridge over
# their whole ranges (by decade); explore.sigma and explore.every capped to keep a run sensible.
TRACED = {
    "gamma": in_range("gamma"),
    "critic.lambda": in_range("critic.lambda"),
    "explore.sigma": floats_in(0.0, 10.0),
    "explore.every": st.integers(1, 200),
    "critic.a0": log_uniform(SCHEMA["critic.a0"].lo, SCHEMA["critic.a0"].hi),
    "model.ridge": log_uniform(SCHEMA["model.ridge"].lo, SCHEMA["model.ridge"].hi),
}


@hypothesis.settings(max_examples=20, deadline=None)
@hypothesis.given(st.fixed_dictionaries({}, optional=TRACED))
def test_valid_traced_settings_run_with_finite_returns(overrides):
    returns, bad = run_rows(NAME, [{**overrides, "seed": 0}, {**overrides, "seed": 1}])
    assert np.all(np.isfinite(returns)), returns
    assert not any(bad), bad


FLOAT_KEYS = [  # (experiment, key): the bounded float settings the invalid strategies pick from
    *[
        (NAME, k)
        for k in (
            "gamma",
            "critic.lambda",
            "explore.sigma",
            "critic.a0",
            "model.ridge",
            "env.dt",
            "env.a_max",
            "env.damping",
        )
    ],
    ("pendulum-vgbp-llr", "critic.ridge"),
    ("pendulum-vgbp-llr", "critic.alpha"),
    ("pendulum-mlac", "actor.ridge"),
    ("pendulum-mlac", "actor.alpha"),
    ("pendulum-sarsa", "critic.alpha"),
]
INT_KEYS = [
    "explore.every",
    "model.memory",
    "model.neighbours",
    "env.steps",
    "env.substeps",
    "seeds",
    "trials",
    "seed",
    "devices",
    "micro_batch",
]
LIST_LENGTHS = {  # key: (length, a valid element)
    "model.scaling": (3, 1.0),
    "critic.rbf.counts": (2, 6),
    "critic.rbf.low": (2, -1.0),
    "env.q": (2, 1.0),
    "env.p": (1, 1.0),
    "env.s0": (2, 0.0),
}
NOT_A_NUMBER = ['"0.5"', "true", "[0.5]", "{ a = 1 }", "fast", "1979-05-27"]
NOT_AN_INT = ["1.5", "3.0", "true", '"3"', "[3]", "fast"]
NOT_A_LIST = ["1.0", "3", '"a"', "true", "{ a = 1 }"]
NOT_A_STR = ["1", "2.5", "true", "[1]"]


@st.composite
def out_of_range_float(draw):
    name, key = draw(st.sampled_from(FLOAT_KEYS))
    s = SCHEMAS[name][key]
    below = floats_in(hi=s.lo).filter(lambda v: v < s.lo or (s.lo_open and v == s.lo))
    if s.lo > 0:  # just below a positive bound too (1e-12 for a ridge, 1e-8 for a0)
        below = st.one_of(below, log_uniform(s.lo * 1e-6, s.lo).filter(lambda v: v < s.lo))
    above = (
        floats_in(lo=s.hi).filter(lambda v: v > s.hi or (s.hi_open and v == s.hi))
        if s.hi is not None
        else below
    )
    if s.hi is not None and s.hi > 0:  # just above (100 for a learning rate)
        above = st.one_of(above, log_uniform(s.hi, s.hi * 1e6).filter(lambda v: v > s.hi))
    return name, [f"{key}={draw(st.one_of(below, above))!r}"]


@st.composite
def non_finite(draw):
    name, key = draw(st.sampled_from([*FLOAT_KEYS, (NAME, "model.scaling")]))
    value = draw(st.sampled_from(["nan", "inf", "-inf", "+inf", "-nan"]))
    return name, [f"{key}=[1.0, {value}, 1.0]" if key == "model.scaling" else f"{key}={value}"]


@st.composite
def out_of_range_int(draw):
    key = draw(st.sampled_from(INT_KEYS))
    lo, hi = SCHEMA[key].lo, SCHEMA[key].hi
    value = draw(st.one_of(st.integers(max_value=lo - 1), st.integers(min_value=hi + 1)))
    return NAME, [f"{key}={value}"]


@st.composite
def wrong_type(draw):
    kind = draw(st.sampled_from(["float", "int", "list", "str"]))
    if kind == "float":
        name, key = draw(st.sampled_from(FLOAT_KEYS))
        return name, [f"{key}={draw(st.sampled_from(NOT_A_NUMBER))}"]
    if kind == "int":
        return NAME, [f"{draw(st.sampled_from(INT_KEYS))}={draw(st.sampled_from(NOT_AN_INT))}"]
    if kind == "list":
        key = draw(st.sampled_from(sorted(LIST_LENGTHS)))
        n, item = LIST_LENGTHS[key]
        bad_item = '"a"' if draw(st.booleans()) else ("1.5" if isinstance(item, int) else "true")
        items = [toml_value(item)] * n
        items[draw(st.integers(0, n - 1))] = bad_item
        value = draw(st.sampled_from([*NOT_A_LIST, "[" + ", ".join(items) + "]"]))
        return NAME, [f"{key}={value}"]
    key = draw(st.sampled_from(["critic.solver", "model.replace", "model.query_action"]))
    word = st.from_regex(r"[a-z][a-z_]{0,12}", fullmatch=True).filter(
        lambda w: w not in SCHEMA[key].choices and w not in ("true", "false", "inf", "nan")
    )
    return NAME, [f"{key}={draw(st.one_of(st.sampled_from(NOT_A_STR), word))}"]


@st.composite
def unknown_key(draw):
    key = draw(
        st.from_regex(r"[a-z][a-z_]{0,10}(\.[a-z][a-z_]{0,10}){0,2}", fullmatch=True).filter(
            lambda k: k not in SCHEMA
        )
    )
    return NAME, [f"{key}={draw(st.sampled_from(['1', '0.5', 'true', '[1]']))}"]


@st.composite
def k_above_n(draw):
    name, prefix = draw(
        st.sampled_from(
            [
                ("pendulum-vgbp-lstd", "model"),
                ("pendulum-vgbp-llr", "model"),
                ("pendulum-vgbp-llr", "critic"),
                ("pendulum-mlac", "critic"),
                ("pendulum-mlac", "actor"),
            ]
        )
    )
    n = draw(st.integers(1, 10_000))
    k = draw(st.integers(n + 1, 10_000_000))
    return name, [f"{prefix}.memory={n}", f"{prefix}.neighbours={k}"]


@st.composite
def wrong_length(draw):
    key = draw(st.sampled_from(sorted(LIST_LENGTHS)))
    n, item = LIST_LENGTHS[key]
    length = draw(st.integers(0, 6).filter(lambda m: m != n))
    return NAME, [f"{key}={toml_value([item] * length)}"]


@st.composite
def too_many_rbfs(draw):
    a = draw(st.integers(3, 10_000))
    b = draw(st.integers(20_000 // a + 1, 10_000))
    return NAME, [f"critic.rbf.counts=[{a}, {b}]"]


INVALID = st.one_of(
    out_of_range_float(),
    non_finite(),
    out_of_range_int(),
    wrong_type(),
    unknown_key(),
    k_above_n(),
    wrong_length(),
    too_many_rbfs(),
)


class RunReached(Exception):
    """runner.plan was called: the input got past validation."""


def _must_not_run(cfg, **kwargs):
    raise RunReached(f"validation let it through: {cfg}")


def test_the_invalid_strategies_match_the_schema():
    """Every key the strategies pick exists with the kind they assume and a range to leave (the
    ranges themselves are read from the schema); the list lengths are the defaults'."""
    for name, key in FLOAT_KEYS:
        s = SCHEMAS[name][key]
        assert s.kind == "float" and s.lo is not None and s.choices is None, (name, key)
    for key in INT_KEYS:
        s = SCHEMA[key]
        assert s.kind == "int" and s.lo is not None and s.hi is not None, key
    cfg = config.load(NAME)
    for key, (n, _) in LIST_LENGTHS.items():
        assert len(cfg[key]) == n, key


def assert_refused(name: str, sets: list[str]) -> None:
    """``vgbp run NAME --set ...`` exits 2 with one line, before the run, writing nothing."""
    with tempfile.TemporaryDirectory() as tmp, pytest.MonkeyPatch.context() as mp:
        mp.setattr(runner, "plan", _must_not_run)
        out = Path(tmp) / "out"
        out.mkdir()
        argv = ["run", name, "--no-progress", "--out", str(out)]
        argv += [a for s in sets for a in ("--set", s)]
        rc, stdout, stderr = run_main(argv)
        assert rc == 2, (argv, stderr)
        assert_one_error_line(stderr)
        assert stdout == ""
        assert list(out.iterdir()) == []
        assert sorted(p.name for p in Path(tmp).iterdir()) == ["out"]


@hypothesis.settings(max_examples=250, deadline=None)
@hypothesis.given(INVALID)
def test_invalid_overrides_exit_2_with_one_line_and_write_nothing(case):
    assert_refused(*case)


@pytest.mark.parametrize(
    ("name", "key", "value"),
    [
        (NAME, "model.ridge", 1e-12),
        ("pendulum-vgbp-llr", "critic.ridge", 1e-12),
        ("pendulum-mlac", "model.ridge", 1e-30),
        ("pendulum-mlac", "actor.ridge", 1e-12),
        (NAME, "model.ridge", 1e4),
        (NAME, "critic.a0", 1e-8),
        (NAME, "critic.a0", 1e-30),
        (NAME, "critic.a0", 1e7),
        ("pendulum-sarsa", "critic.alpha", 100.0),
        ("pendulum-mlac", "actor.alpha", 100.0),
        ("pendulum-vgbp-llr", "critic.alpha", 0.0),
    ],
)
def test_settings_beyond_float32s_ranges_are_refused(name, key, value):
    """The values the extreme-settings tests used to run (ridges of 1e-12, a0 of 1e-8) and a
    learning rate of 100: refused, status 2 and one line, before anything runs."""
    assert_refused(name, [f"{key}={value!r}"])


def test_set_devices_is_validated(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "plan", _must_not_run)
    rc, _, stderr = run_main(["run", NAME, "--set", "devices=-1", "--out", str(tmp_path / "o")])
    assert rc == 2
    assert_one_error_line(stderr)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("args", "devices"),
    [
        ([], 0),  # the command line's default: every core
        (["--set", "devices=1"], 1),
        (["--set", "devices=2"], 2),
        (["--devices", "1", "--set", "devices=2"], 1),  # the flag wins
    ],
    ids=["default", "set-1", "set-2", "flag-over-set"],
)
def test_set_devices_is_honoured(args, devices, tmp_path, monkeypatch):
    seen = []

    def capture(cfg, **kwargs):
        seen.append(cfg["devices"])
        raise RunReached

    monkeypatch.setattr(runner, "plan", capture)
    with pytest.raises(RunReached):
        run_main(["run", NAME, "--no-progress", *args, "--out", str(tmp_path / "o")])
    assert seen == [devices]


# ------------------------------------------------------------------------------------------------
# 4. Files


def test_existing_results_are_kept_without_force(first_run):
    before = snapshot(first_run)
    assert sorted(before) == ["learning_curve.png", "results.nc", "summary.json"]
    rc, stdout, stderr = run_main([*CLI_RUN, "--out", str(first_run)])
    assert rc == 2
    assert_one_error_line(stderr)
    assert "--force" in stderr
    assert stdout == ""
    assert snapshot(first_run) == before


def test_force_overwrites_existing_results(first_run, tmp_path):
    out = tmp_path / "forced"
    shutil.copytree(first_run, out)
    (out / "summary.json").write_text('{"stale": true}')
    (out / "results.nc").write_bytes(b"stale")
    rc, _, stderr = run_main([*CLI_RUN, "--out", str(out), "--force"])
    assert rc == 0, stderr
    summary = json.loads((out / "summary.json").read_text())
    assert (
        summary["returns_mean"]
        == json.loads((first_run / "summary.json").read_text())["returns_mean"]
    )
    np.testing.assert_array_equal(nc_returns(out)[0], nc_returns(first_run)[0])
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in first_run.iterdir())
    assert hidden_files(out) == []


def test_a_successful_run_leaves_no_temporary_files(first_run):
    assert hidden_files(first_run) == []
    assert sorted(p.name for p in first_run.iterdir()) == [
        "learning_curve.png",
        "results.nc",
        "summary.json",
    ]


@pytest.mark.parametrize("below", ["file/sub", "file/sub/deeper"])
def test_out_below_a_file_is_status_2_before_running(below, tmp_path, monkeypatch):
    """--out below an existing file: one line, status 2, before the run; the file is kept."""
    (tmp_path / "file").write_text("keep")
    monkeypatch.setattr(runner, "plan", _must_not_run)
    rc, stdout, stderr = run_main(["run", NAME, "--no-progress", "--out", str(tmp_path / below)])
    assert rc == 2
    assert_one_error_line(stderr)
    assert stdout == ""
    assert (tmp_path / "file").read_text() == "keep"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into any folder")
def test_out_in_an_unwritable_folder_is_status_2_before_running(tmp_path, monkeypatch):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    monkeypatch.setattr(runner, "plan", _must_not_run)
    try:
        rc, stdout, stderr = run_main(["run", NAME, "--no-progress", "--out", str(locked / "o")])
    finally:
        locked.chmod(0o700)
    assert rc == 2
    assert_one_error_line(stderr)
    assert stdout == ""
    assert list(locked.iterdir()) == []
