"""The runner: seeds as a vmap axis, reproducibility, chunks, device shares and progress segments,
and a short learning run."""

from __future__ import annotations

import time
import types

import jax
import numpy as np
import pytest
from runhelp import assert_same_run

from vgbp_jax import config, runner

TINY = {
    "trials": 3,
    "seeds": 3,
    "model.memory": 200,
    "model.neighbours": 10,
    "critic.rbf.counts": [6, 6],
}


def run(**overrides):
    return runner.run(config.load("pendulum-vgbp-lstd", {**TINY, **overrides}))


@pytest.fixture(scope="module")
def batch():
    return run()


def test_returns_shape_finite_and_first_trial_poor(batch):
    assert batch.returns.shape == (3, 3)
    np.testing.assert_array_equal(batch.seeds, [0, 1, 2])
    assert np.all(np.isfinite(batch.returns))
    # the first trial knows nothing: far from a swing-up (optimum about -749, no action -4935)
    assert np.all(batch.returns[:, 0] < -3000)
    # the seeds explore differently
    assert len(np.unique(batch.returns[:, 0])) == 3
    assert batch.compile_seconds > 0 and batch.run_seconds > 0
    assert batch.seed_steps_per_second > 0


def test_same_config_twice_gives_identical_returns(batch):
    again = run()
    np.testing.assert_array_equal(again.returns, batch.returns)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_seed_alone_equals_seed_in_batch(batch, seed):
    """float32. The first trial is the same to rounding (same keys, same actions: the critic is
    still 0). Later trials differ by rounding only, but visibly: XLA's batched linear algebra
    rounds differently for a batch of 1 and of 3 (about 1e-6 in theta after trial 1), and the
    closed loop amplifies it by about x100 per trial (measured: ~1e-5 to 2e-4 at trial 2, ~3e-3
    at trial 3). So trial 2 is compared loosely (another seed's return differs by ~10%), and the
    float64 test below checks a longer run tightly."""
    alone = run(seeds=1, seed=seed)
    np.testing.assert_array_equal(alone.seeds, [seed])
    assert alone.returns[0, 0] == pytest.approx(batch.returns[seed, 0], rel=1e-6)
    assert alone.returns[0, 1] == pytest.approx(batch.returns[seed, 1], rel=1e-2)
    assert np.all(np.isfinite(alone.returns))


@pytest.mark.slow
def test_seed_alone_equals_seed_in_batch_x64():
    with jax.enable_x64(True):
        overrides = dict(trials=4)
        batch = run(**overrides)
        assert batch.returns.dtype == np.float64
        for seed in (0, 2):
            alone = run(seeds=1, seed=seed, **overrides)
            np.testing.assert_allclose(alone.returns[0], batch.returns[seed], rtol=1e-6)
        # a batch that starts at seed 1 holds the same runs for seeds 1 and 2
        shifted = run(seeds=2, seed=1, **overrides)
        np.testing.assert_allclose(shifted.returns, batch.returns[1:], rtol=1e-6)


def test_progress_is_reported_after_every_trial_of_a_short_run():
    calls, compiled = [], []
    cfg = config.load("pendulum-vgbp-lstd", {**TINY, "trials": 3, "seeds": 2})
    res = runner.run(
        cfg,
        on_trial=lambda done, total: calls.append((int(done), int(total))),
        on_compiled=lambda: compiled.append(1),
    )
    assert calls == [(1, 3), (2, 3), (3, 3)]  # segment_trials(3) == 1
    assert compiled == [1]
    assert res.returns.shape == (2, 3)


def test_progress_counts_the_trials_of_every_micro_batch_together():
    """The segments of trials run every micro-batch: each report is trials done for all runs."""
    calls = []
    cfg = config.load("pendulum-vgbp-lstd", {**TINY, "trials": 2, "seeds": 4, "micro_batch": 2})
    runner.run(cfg, on_trial=lambda done, total: calls.append((int(done), int(total))))
    assert calls == [(1, 2), (2, 2)]


@pytest.mark.parametrize(
    ("name", "overrides"),
    [
        # two micro-batches on each of two devices
        ("pendulum-vgbp-lstd", {**TINY, "seeds": 8, "micro_batch": 2, "devices": 2}),
        # a start corner per trial, and terminal states
        ("manipulator-vgbp-lstd", {"seeds": 2, "env.steps": 20, "model.memory": 300}),
    ],
)
@pytest.mark.slow
def test_a_run_with_progress_reports_computes_the_same_numbers(name, overrides, monkeypatch):
    """A run with progress reports runs its trials in segments, one dispatch each (more segments
    than are dispatched ahead): bitwise the same returns, terminations and final agents as the
    run in one program."""
    monkeypatch.setattr(runner, "PROGRESS_REPORTS", 3)  # segments of 2 trials of 6
    monkeypatch.setattr(runner, "SEGMENTS_AHEAD", 1)
    cfg = config.load(name, {**overrides, "trials": 6})
    calls = []
    plain = runner.run(cfg)
    chunked = runner.run(cfg, on_trial=lambda done, total: calls.append((done, total)))
    assert calls == [(2, 6), (4, 6), (6, 6)]
    assert_same_run(plain, chunked)


@pytest.mark.slow
def test_a_run_with_progress_reports_computes_the_same_numbers_x64(x64, monkeypatch):
    monkeypatch.setattr(runner, "PROGRESS_REPORTS", 2)  # segments of 2 trials of 4
    cfg = config.load("pendulum-vgbp-lstd", {**TINY, "trials": 4, "seeds": 2})
    plain = runner.run(cfg)
    chunked = runner.run(cfg, on_trial=lambda done, total: None)
    assert chunked.returns.dtype == np.float64
    np.testing.assert_array_equal(plain.returns, chunked.returns)


@pytest.mark.parametrize(
    ("trials", "segment"), [(1, 1), (3, 1), (8, 1), (40, 2), (60, 3), (100, 5), (199, 1), (200, 10)]
)
def test_progress_segments_divide_the_trials_into_about_twenty(trials, segment):
    assert runner.segment_trials(trials) == segment


def test_a_layout_pads_every_chunk_to_whole_micro_batches_on_every_device(monkeypatch):
    """Two devices, micro-batches of 10: a chunk of 26 runs is called as 40, 20 a device;
    without micro-batches a chunk is called as it is. ``vgbp run``'s chunks are as few as the
    budget allows, of equal sizes in whole units."""
    layout = runner.Layout(devices=2, micro_batch=10, runs=26)
    assert (layout.unit, layout.padded, layout.share) == (20, 40, 20)
    assert (layout.chunks(52), layout.chunks(53)) == (2, 3)
    assert runner.Layout(2, 0, 26).padded == 26
    prog = types.SimpleNamespace(device_count=2, micro_batch=10)
    monkeypatch.setattr(runner, "budget_runs", lambda *args: 50)  # 2 units of 20 fit
    assert runner.Layout.of_run(prog, {"seeds": 45}, 1.0) == runner.Layout(2, 10, 40)
    monkeypatch.setattr(runner, "budget_runs", lambda *args: 30)  # 1 unit fits
    assert runner.Layout.of_run(prog, {"seeds": 45}, 1.0).runs == 20
    assert runner.Layout.of_run(prog, {"seeds": 7}, 1.0).runs == 8  # one unit: no estimate
    assert runner.Layout.of_sweep(prog, {}, 45, 1.0, micro_batches=1).runs == 20


@pytest.mark.slow
def test_a_seed_gives_the_same_numbers_alone_in_a_batch_and_on_two_devices():
    """The same seed gives the same numbers alone, in a batch of 20 or on several
    devices. Bitwise, thanks to the fixed micro-batch (runner.build)."""
    base = {**TINY, "trials": 10}
    alone = runner.run(config.load("pendulum-vgbp-lstd", {**base, "seeds": 1, "seed": 3}))
    batch = runner.run(config.load("pendulum-vgbp-lstd", {**base, "seeds": 20, "devices": 2}))
    np.testing.assert_array_equal(alone.returns[0], batch.returns[3])  # all 10 trials
    one = runner.run(config.load("pendulum-vgbp-lstd", {**base, "seeds": 20, "devices": 1}))
    np.testing.assert_array_equal(one.returns, batch.returns)
    # and so do the greedy evaluations of the final agents (policy maps, greedy trials), which run
    # in the same micro-batches on the same devices
    ev = {
        k: runner.evaluate(r.program, r.final_state, r.hp)
        for k, r in {"alone": alone, "batch": batch, "one": one}.items()
    }
    for field in ("policy", "states", "actions", "rewards"):
        np.testing.assert_array_equal(
            getattr(ev["alone"], field)[0], getattr(ev["batch"], field)[3]
        )
        np.testing.assert_array_equal(getattr(ev["one"], field), getattr(ev["batch"], field))
    assert ev["batch"].policy.shape[0] == 20


def test_vgbp_lstd_learns_a_swing_up():
    """The paper's settings (Tables I and II, 20 x 20 RBFs, N = 2500, K = 30), 3 seeds x 30 trials:
    VGBP-LSTD should learn most of the swing-up within 30 trials (the paper: < 20 trials)."""
    res = runner.run(config.load("pendulum-vgbp-lstd", {"seeds": 3, "trials": 30}))
    r = res.returns
    assert r.shape == (3, 30)
    assert np.all(np.isfinite(r))
    mean = r.mean(axis=0)
    assert mean[0] < -3000
    assert mean[-5:].mean() > mean[0] + 1000
    assert mean[-5:].mean() > -2500
    # never better than the optimum of the task (about -749, docs/paper-gaps.md): that would be
    # a bug in the simulator or in the bookkeeping of the returns
    assert r.max() < -740


def test_two_devices_run_the_same_seeds_as_one(batch):
    """The run axis split over two host devices (3 seeds: padded to two micro-batches, the pad
    dropped): the same numbers, bitwise."""
    assert runner.available_devices() >= 2
    two = run(devices=2)
    assert two.returns.shape == batch.returns.shape
    np.testing.assert_array_equal(two.seeds, batch.seeds)
    np.testing.assert_array_equal(two.returns, batch.returns)
    assert jax.tree.leaves(two.final_state)[0].shape[0] == 3


def test_more_devices_than_available_is_a_config_error():
    with pytest.raises(config.ConfigError, match="devices"):
        run(devices=64)


def test_the_lu_solver_refuses_several_devices():
    with pytest.raises(config.ConfigError, match="several devices"):
        config.load("pendulum-vgbp-lstd", {"devices": 2, "critic.solver": "solve"})


def test_the_device_shares_are_dispatched_at_once():
    """Each share's dispatch runs in a thread of its own: a program with a host callback (a
    jax.debug.print) returns
    from its dispatch only when it has run, so one after the other the devices ran in turn."""
    spans = []

    def blocking(x):  # stands in for such a dispatch
        start = time.perf_counter()
        time.sleep(0.3)
        spans.append((start, time.perf_counter()))
        return jax.numpy.asarray(x)

    shares = [(np.ones(2, np.float32),), (np.zeros(2, np.float32),)]
    outs = runner._execute([blocking, blocking], shares)
    np.testing.assert_array_equal(outs[1], [0.0, 0.0])
    (_, first_end), (second_start, _) = sorted(spans)
    assert second_start < first_end  # the second began before the first ended


GREEDY_CASES = [
    ("pendulum-vgbp-lstd", {**TINY, "trials": 4}),
    ("manipulator-vgbp-lstd", {"seeds": 2, "trials": 3, "env.steps": 20, "model.memory": 300}),
]


@pytest.mark.parametrize(("name", "overrides"), GREEDY_CASES, ids=[c[0] for c in GREEDY_CASES])
@pytest.mark.slow
def test_greedy_test_learns_the_same_and_returns_the_greedy_trial_of_each_trial(
    name, overrides, monkeypatch
):
    """``greedy_test``: the learning is bitwise that of the run without it; after the last trial
    the greedy trial's return is the evaluation's from that trial's start state (the
    manipulator starts each trial in another corner); the chunked run with progress reports
    gives the same greedy returns (checked on the pendulum); without the setting there are
    none."""
    cfg = config.load(name, {**overrides, "greedy_test": True})
    plain = runner.run(config.load(name, overrides))
    tested = runner.run(cfg)
    assert plain.greedy_returns is None
    np.testing.assert_array_equal(plain.returns, tested.returns)
    for a, b in zip(
        jax.tree.leaves(plain.final_state), jax.tree.leaves(tested.final_state), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    trials = cfg["trials"]
    assert tested.greedy_returns.shape == (cfg["seeds"], trials)
    ev = runner.evaluate(tested.program, tested.final_state, tested.hp)
    last_start = (trials - 1) % ev.rewards.shape[1]
    np.testing.assert_allclose(
        tested.greedy_returns[:, -1], ev.rewards[:, last_start].sum(-1), rtol=1e-5
    )
    if name.startswith("pendulum"):
        monkeypatch.setattr(runner, "PROGRESS_REPORTS", 2)  # segments of half the trials
        chunked = runner.run(cfg, on_trial=lambda done, total: None)
        np.testing.assert_array_equal(chunked.greedy_returns, tested.greedy_returns)


@pytest.mark.slow
def test_a_plan_runs_the_seeds_in_chunks_that_fit_its_budget(monkeypatch):
    """``plan``: every seed in one chunk when they fit; with a budget for one run, one chunk a
    seed, bitwise the same returns as one batch, and the progress counts the trials of all
    chunks."""
    cfg = config.load("pendulum-vgbp-lstd", {**TINY, "micro_batch": 1})
    assert runner.plan(cfg).chunks == 1
    reports = []
    runs = runner.plan(cfg, on_trial=lambda d, t: reports.append((d, t)), memory_gb=1e-9)
    assert (runs.chunks, runs.layout.runs) == (3, 1)
    parts = list(runs.results())
    whole = runner.join_runs(parts)
    np.testing.assert_array_equal(whole.seeds, [0, 1, 2])
    np.testing.assert_array_equal(whole.returns, runner.run(cfg).returns)
    assert whole.run_seconds == pytest.approx(sum(p.run_seconds for p in parts))
    assert reports[-1] == (9, 9) and all(t == 9 for _, t in reports)
    assert [d for d, _ in reports] == sorted(d for d, _ in reports)
    compilations = []
    real_compile_each = runner._compile_each

    def counted(*args, **kwargs):
        compilations.append(1)
        return real_compile_each(*args, **kwargs)

    monkeypatch.setattr(runner, "_compile_each", counted)
    evaluation = runner.join_evaluations([runs.evaluate(p) for p in parts])
    assert len(compilations) == 1  # the chunks share one evaluation program
    monkeypatch.undo()
    single = runner.run(cfg)
    alone = runner.evaluate(single.program, single.final_state, single.hp)
    for name in ("policy", "states", "actions", "rewards"):
        np.testing.assert_array_equal(getattr(evaluation, name), getattr(alone, name), name)
    # the joined states are every seed's, so the joined result evaluates like the single one
    again = runner.evaluate(whole.program, whole.final_state, whole.hp)
    np.testing.assert_array_equal(again.policy, alone.policy)
