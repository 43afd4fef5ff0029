"""``vgbp bench``: a tiny bench (one experiment, 2 seeds x 2 trials, batch sizes 1 and 2) writes
sane JSON and a plot; bad output paths exit with status 2 and one line before measuring anything."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
from pathlib import Path

import pytest
from clihelp import run_main
from toolhelp import benchmark_module

from vgbp_jax import cli

bench = benchmark_module("bench")

pytestmark = pytest.mark.slow  # integration: run by .ci/run and `pytest -m slow`, not by default

NAME = "pendulum-vgbp-lstd"
TINY_PLAN = bench.Plan(
    seeds=2,
    trials=2,
    scaling_runs=(1, 2),
    scaling_trials=2,
    reference_trials=1,
    cache_seeds=2,
    cache_trials=2,
    scaling_devices=1,
    overrides={"model.memory": 200, "model.neighbours": 10},
)


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    return parser.parse_args(argv)


def run_bench(argv: list[str], plan: bench.Plan | None = TINY_PLAN) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = bench.main(parse(argv), plan)
    return rc, out.getvalue(), err.getvalue()


def assert_one_error_line(err: str) -> None:
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("vgbp: error: "), err


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """One tiny bench, on one device, without the persistent cache in this process (the warm-cache
    check uses a temporary cache of its own in its subprocesses)."""
    out = tmp_path_factory.mktemp("bench")
    argv = ["--experiments", NAME, "--devices", "1", "--no-cache", "--json", str(out / "b.json")]
    rc, stdout, stderr = run_bench(argv)
    assert rc == 0, stderr
    return out, json.loads((out / "b.json").read_text()), stdout, stderr


def _positive(x) -> bool:
    return isinstance(x, int | float) and x > 0


def test_json_has_the_keys_and_sane_numbers(tiny):
    _, report, _, _ = tiny
    for key in ("machine", "experiments", "reference", "speedup_vs_reference", "scaling", "cache"):
        assert key in report
    m = report["machine"]
    assert m["cpu_count"] >= 1 and m["device_count"] >= 1 and m["jax"] and m["devices"]
    assert m["compilation_cache"] is None  # --no-cache
    from vgbp_jax import native

    assert m["knn_selection"] == ("native" if native.available() else "lax.top_k")

    [e] = report["experiments"]
    assert (e["name"], e["seeds"], e["trials"], e["devices"]) == (NAME, 2, 2, 1)
    for key in ("compile_seconds", "run_seconds", "seed_steps_per_second"):
        assert _positive(e[key]), (key, e[key])
    assert e["seed_steps_per_second"] == pytest.approx(2 * 2 * 100 / e["run_seconds"])

    ref = report["reference"]
    assert _positive(ref["seed_steps_per_second"]) and ref["blas_threads"] == 1
    assert report["speedup_vs_reference"] == pytest.approx(
        e["seed_steps_per_second"] / ref["seed_steps_per_second"]
    )

    assert [r["runs"] for r in report["scaling"]] == [1, 2]
    for r in report["scaling"]:
        assert r["devices"] == 1 and r["trials"] == 2
        assert _positive(r["seed_steps_per_second"]) and _positive(r["speedup_vs_reference"])
    # the 2-run point is the experiment table's run (same program), not a second compile
    assert report["scaling"][1]["compile_seconds"] == e["compile_seconds"]

    c = report["cache"]
    assert _positive(c["cold_compile_seconds"]) and _positive(c["warm_compile_seconds"])
    assert c["warm_compile_seconds"] < c["cold_compile_seconds"]
    assert c["cache_files"] >= 1


def test_plot_is_written_next_to_the_json(tiny):
    out, report, _, _ = tiny
    plot = out / "b-scaling.png"
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert report["files"]["plot"] == str(plot)
    assert sorted(p.name for p in out.iterdir()) == ["b-scaling.png", "b.json"]  # no temp files


def test_prints_readable_tables(tiny):
    _, _, stdout, stderr = tiny
    assert "seed-steps/s" in stdout and NAME in stdout
    assert "NumPy reference" in stdout and "persistent cache" in stdout
    assert "bench: " in stderr  # progress lines


BAD = {
    "json-dir-missing": ["--json", "/no/such/dir/b.json"],
    "json-is-dir": ["--json", "."],
    "plot-dir-missing": ["--plot", "/no/such/dir/p.png"],
    "plot-format": ["--plot", "scaling.txt"],
    "plot-format-from-json": ["--json", "b.json", "--plot", "scaling.jpg"],
    "unknown-experiment": ["--experiments", "no-such-experiment"],
}


@pytest.mark.parametrize("argv", BAD.values(), ids=BAD.keys())
def test_bad_input_is_status_2_one_line_and_measures_nothing(argv):
    rc, stdout, stderr = run_bench(["--no-progress", *argv], plan=None)
    assert rc == 2
    assert_one_error_line(stderr)
    assert stdout == ""


def test_bad_json_path_names_the_directory():
    rc, _, stderr = run_bench(["--json", "/no/such/dir/b.json"], plan=None)
    assert rc == 2 and "/no/such/dir" in stderr


def test_vgbp_bench_runs_the_checkouts_script_and_says_when_there_is_none(monkeypatch, tmp_path):
    rc, stdout, stderr = run_main(["bench", "--devices", "-1"])  # parsed by benchmarks/bench.py
    assert rc == 2 and "--devices" in stderr and stdout == ""
    assert_one_error_line(stderr)
    monkeypatch.setattr(cli, "BENCH", tmp_path / "benchmarks" / "bench.py")
    rc, stdout, stderr = run_main(["bench", "--quick"])
    assert rc == 2 and "source checkout" in stderr and stdout == ""
    assert_one_error_line(stderr)


def test_standalone_bad_option_is_status_2(capsys):
    assert bench.standalone(["--devices", "-1"]) == 2
    assert_one_error_line(capsys.readouterr().err)


def test_shipped_experiments_are_single_experiments_only(tmp_path):
    names = bench.shipped_experiments()
    for name in ("pendulum-vgbp-lstd", "pendulum-vgbp-llr", "pendulum-mlac", "pendulum-sarsa"):
        assert name in names
    sweep = tmp_path / "a-sweep.toml"
    sweep.write_text('algorithm = "vgbp-lstd"\n[sweep]\ngamma = [0.9, 0.97]\n')
    assert not bench.is_single_experiment(sweep)
    no_algorithm = tmp_path / "no-algorithm.toml"
    no_algorithm.write_text("gamma = 0.9\n")
    assert not bench.is_single_experiment(no_algorithm)
    broken = tmp_path / "broken.toml"
    broken.write_text("algorithm = \n")
    assert not bench.is_single_experiment(broken)
    assert bench.is_single_experiment(Path(__file__).parents[2] / "sweeps" / f"{NAME}.toml")


def test_quick_plan_is_smaller_than_the_full_one():
    assert bench.QUICK.scaling_runs == (1, 20, 100)
    assert bench.FULL.scaling_runs == (1, 2, 5, 20, 100, 500)
    assert bench.QUICK.trials is not None and bench.FULL.trials is None
    assert bench.QUICK.seeds == bench.FULL.seeds == 20


def test_quick_takes_the_tables_run_as_the_first_invocation(tmp_path, monkeypatch):
    """``--quick`` with the cache on: the experiment table's VGBP-LSTD run compiled into the
    cache, so one fresh process of its shape is the warm second invocation (it loads the stored
    run program); the scaling runs on the table's devices and reuses its run."""
    monkeypatch.setenv("VGBP_CACHE_DIR", str(tmp_path / "cache"))  # cold: a cache of its own
    plan = dataclasses.replace(TINY_PLAN, scaling_devices=None)
    argv = ["--quick", "--experiments", NAME, "--devices", "1", "--json", str(tmp_path / "b.json")]
    rc, stdout, stderr = run_bench(argv, plan)
    assert rc == 0, stderr
    report = json.loads((tmp_path / "b.json").read_text())
    [e] = report["experiments"]
    c = report["cache"]
    assert not c["cold_compile_cache_hit"]  # the table's run compiled into the empty cache
    assert c["cold_process_seconds"] is None and _positive(c["warm_process_seconds"])
    assert c["warm_compile_seconds"] < 0.5 * c["cold_compile_seconds"]
    assert report["scaling"][1]["compile_seconds"] == e["compile_seconds"]
    assert "1 fresh process" in stderr and "then a fresh process" in stdout
