"""``vgbp sweep``: a grid equals its points run one by one, a traced-only grid is one program,
chunks resume after an interruption to the same files, and bad sweep files are status 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from clihelp import run_main

from vgbp_jax import config, runner
from vgbp_jax import sweep as sweeps

GRID = """
[sweep]
experiment = "pendulum-vgbp-lstd"
seeds = 3
[sweep.set]
trials = 3
"model.memory" = 200
"model.neighbours" = 10
"critic.rbf.counts" = [10, 10]
[sweep.axes]
"critic.lambda" = [0.0, 0.6]
"explore.sigma" = [0.5, 2.0]
"""


@pytest.fixture(scope="module")
def grid_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("sweep") / "grid.toml"
    path.write_text(GRID)
    return path


@pytest.fixture(scope="module")
def finished(grid_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep-out") / "grid"
    rc, stdout, err = run_main(["sweep", str(grid_file), "--out", str(out), "--no-progress"])
    assert rc == 0, err
    return out, stdout


def test_outputs_and_index(finished):
    out, stdout = finished
    index = json.loads((out / "index.json").read_text())
    assert index["programs"] == 1 and index["programs_compiled"] == 1
    assert len(index["points"]) == 4
    assert index["run_seconds"] > 0 and index["compile_seconds"] > 0
    assert index["seed_steps_per_second"] > 0
    for entry in index["points"]:
        summary = json.loads((out / entry["summary"]).read_text())
        assert summary["seeds"] == 3 and summary["trials"] == 3
        for key, value in entry["overrides"].items():
            assert summary["config"][key] == value
    assert (out / "sensitivity.png").stat().st_size > 5000
    assert "4 points x 3 seeds in 1 program" in stdout


def test_dataset_opens_with_one_dim_per_axis(finished):
    out, _ = finished
    ds = sweeps.open_sweep(out)
    assert ds["returns"].sizes == {"seed": 3, "trial": 3, "critic.lambda": 2, "explore.sigma": 2}
    with xr.open_dataset(out / "results.nc") as flat:
        assert flat["returns"].dims == ("point", "seed", "trial")


def test_grid_equals_points_run_one_by_one(finished, grid_file):
    """Every point of the grid against its own `vgbp run`-equivalent batch of 3 seeds.

    Bitwise: runs are computed in micro-batches of a fixed size (runner.build), so a run's
    numbers do not depend on what runs beside it."""
    out, _ = finished
    spec = sweeps.load(str(grid_file))
    with xr.open_dataset(out / "results.nc") as ds:
        grid = ds["returns"].values
    for p in spec.points:
        alone = runner.run(p.cfg).returns
        np.testing.assert_array_equal(grid[p.index], alone)


def test_traced_only_grid_traces_the_program_once(grid_file, tmp_path, monkeypatch):
    """Count traces of the agent's init: once per compiled program, whatever the points."""
    from vgbp_jax import agents

    calls = []
    real = agents.make

    def counting(static, env):
        agent = real(static, env)

        def init(key, hp):
            calls.append(1)
            return agent.init(key, hp)

        return agent._replace(init=init)

    monkeypatch.setattr(agents, "make", counting)
    spec = sweeps.load(str(grid_file), memory_gb=0.0004)  # several chunks of one program
    res = sweeps.run(spec, tmp_path)
    assert res.computed_chunks > 1
    assert res.programs == 1
    # traced once to compile and once more by jax.eval_shape (the memory estimate)
    assert len(calls) <= 2, len(calls)


def test_a_sweep_with_progress_reports_computes_the_same(grid_file, tmp_path):
    """With progress reports each chunk of runs goes in chunks of trials, and the compiled
    programs are reused from one chunk of runs to the next (padded to one shape)."""
    spec = sweeps.load(str(grid_file), memory_gb=0.0004)  # several chunks of runs
    plain = sweeps.run(spec, tmp_path / "plain")
    calls, compiles = [], []
    shown = sweeps.run(
        spec,
        tmp_path / "shown",
        on_trial=lambda d, t: calls.append((d, t)),
        on_compiled=lambda: compiles.append(len(calls)),
    )
    assert shown.computed_chunks > 1 and shown.programs == 1
    np.testing.assert_array_equal(plain.returns, shown.returns)
    assert calls == [(1, 3), (2, 3), (3, 3)] * shown.computed_chunks
    assert compiles == [0]  # once, before the first trial: the progress bar leaves it out


def test_resume_after_an_interruption_gives_the_same_files(grid_file, finished, tmp_path):
    out, _ = finished
    spec = sweeps.load(str(grid_file), memory_gb=0.0004)
    sweeps.prepare_out(tmp_path, spec, False)

    class Stop(Exception):
        pass

    def stop_after_first(done, total, computed):
        raise Stop

    with pytest.raises(Stop):
        sweeps.run(spec, tmp_path, on_chunk=stop_after_first)
    chunks = list((tmp_path / "chunks").iterdir())
    assert len(chunks) == 1
    assert not (tmp_path / "index.json").exists()
    res = sweeps.run(spec, tmp_path)
    assert res.reused_chunks == 1 and res.computed_chunks >= 1
    sweeps.write(spec, res, tmp_path)
    with xr.open_dataset(out / "results.nc") as a, xr.open_dataset(tmp_path / "results.nc") as b:
        np.testing.assert_array_equal(a["returns"].values[..., 0], b["returns"].values[..., 0])
        np.testing.assert_allclose(
            a["returns"].values[..., 1], b["returns"].values[..., 1], rtol=1e-3
        )
    # an interrupted sweep resumes without --force; a finished one needs it
    rc, _, err = run_main(["sweep", str(grid_file), "--out", str(tmp_path), "--no-progress"])
    assert rc == 2 and "pass --force" in err


BAD = {
    "no-sweep-table": "experiment = 'x'\n",
    "no-axes": "[sweep]\nexperiment = 'pendulum-vgbp-lstd'\n",
    "unknown-key": (
        "[sweep]\nexperiment = 'pendulum-vgbp-lstd'\ncolour = 1\n[sweep.axes]\ngamma = [0.9]\n"
    ),
    "bad-point": "[sweep]\nexperiment = 'pendulum-vgbp-lstd'\n[sweep.axes]\ngamma = [0.9, 1.5]\n",
    "bad-mode": (
        "[sweep]\nexperiment = 'pendulum-vgbp-lstd'\nmode = 'x'\n[sweep.axes]\ngamma = [0.9]\n"
    ),
    "zip-lengths": (
        "[sweep]\nexperiment = 'pendulum-vgbp-lstd'\nmode = 'zip'\n[sweep.axes]\n"
        "gamma = [0.9, 0.95]\n'critic.lambda' = [0.1]\n"
    ),
    "unknown-key-in-axes": (
        "[sweep]\nexperiment = 'pendulum-vgbp-lstd'\n[sweep.axes]\ngama = [0.9]\n"
    ),
}


@pytest.mark.parametrize("text", BAD.values(), ids=BAD.keys())
def test_bad_sweep_files_exit_2_with_one_line(text, tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = tmp_path / "out"
    rc, _, err = run_main(["sweep", str(path), "--out", str(out)])
    assert rc == 2
    assert len(err.splitlines()) == 1 and err.startswith("vgbp: error:"), err
    assert not out.exists()


def test_the_point_of_a_bad_value_is_named(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(BAD["bad-point"])
    with pytest.raises(config.ConfigError, match=r"sweep point 1 \(gamma=1.5\)"):
        sweeps.load(str(path))


@pytest.mark.slow
def test_two_devices_equal_one_in_a_subprocess(grid_file, tmp_path):
    """--devices 2 (two forced host devices) against --devices 1, under a timeout so that a hang
    fails fast instead of blocking the suite."""
    outs = {}
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    for d in (1, 2):
        outs[d] = tmp_path / f"d{d}"
        code = textwrap.dedent(
            f"""
            import sys
            from vgbp_jax import cli
            sys.exit(cli.main(["sweep", {str(grid_file)!r}, "--out", {str(outs[d])!r},
                               "--devices", "{d}", "--no-progress", "--no-cache"]))
            """
        )
        proc = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=240
        )
        assert proc.returncode == 0, proc.stderr
    with xr.open_dataset(outs[1] / "results.nc") as a, xr.open_dataset(outs[2] / "results.nc") as b:
        np.testing.assert_array_equal(a["returns"].values, b["returns"].values)


LISTED = """
[sweep]
experiment = "pendulum-vgbp-lstd"
seeds = 2
[sweep.set]
trials = 2
"model.memory" = 200
"model.neighbours" = 10
[[sweep.points]]
"critic.rbf.counts" = [8, 8]
"action.selection" = "grid"
[[sweep.points]]
experiment = "pendulum-sarsa"
"critic.rbf.counts" = [8, 8]
"""


SELECTION_WITH_MEMORY = '"action.selection" = "grid"\n"model.memory" = 200'


def run_sweep(path, text: str):
    """Write sweep file ``path`` with ``text``, run it into a folder beside it; that folder."""
    path.write_text(text)
    out = path.parent / "out"
    rc, _, err = run_main(["sweep", str(path), "--out", str(out), "--no-progress"])
    assert rc == 0, err
    return out


@pytest.mark.slow
def test_listed_points_with_their_own_base_write_a_table(tmp_path):
    """``[[sweep.points]]``: cells of a factorial, each with its own base experiment; every
    point of another static setting is its own program; table.md/.csv and comparison.png."""
    path = tmp_path / "listed.toml"
    path.write_text(LISTED)
    with pytest.raises(config.ConfigError, match="not a setting of algorithm sarsa"):
        sweeps.load(str(path))  # [sweep.set] applies to every point: Sarsa has no model
    text = LISTED.replace('"model.memory" = 200\n"model.neighbours" = 10\n', "")
    out = run_sweep(path, text.replace('"action.selection" = "grid"', SELECTION_WITH_MEMORY))
    index = json.loads((out / "index.json").read_text())
    assert index["mode"] == "list" and index["programs"] == 2
    table = (out / "table.md").read_text().splitlines()
    assert len(table) == 4 + 2 and "pendulum-sarsa" in table[-1]
    rows = (out / "table.csv").read_text().splitlines()
    assert rows[0].startswith("action.selection,") and len(rows) == 3
    assert (out / "comparison.png").stat().st_size > 5000


def test_a_sweep_keeps_the_greedy_test_of_the_points_that_ask_for_it(tmp_path):
    """A point with ``greedy_test`` gets its greedy returns, the same as its own run, in
    ``results.nc`` (NaN for a point without) and in its summary; the chunk files keep them, so a
    rerun that reuses the chunks writes the same dataset."""
    path = tmp_path / "greedy.toml"
    text = GRID.replace('"explore.sigma" = [0.5, 2.0]\n', "")
    out = run_sweep(
        path, text.replace('"critic.lambda" = [0.0, 0.6]', '"greedy_test" = [false, true]')
    )
    spec = sweeps.load(str(path))
    with xr.open_dataset(out / "results.nc") as ds:
        first = ds.load()
    g = first["greedy_test_returns"].values
    for p in spec.points:
        summary = json.loads((out / "points" / f"{p.index:04d}" / "summary.json").read_text())
        if p.cfg["greedy_test"]:
            np.testing.assert_array_equal(g[p.index], runner.run(p.cfg).greedy_returns)
            np.testing.assert_allclose(summary["greedy_test_mean"], g[p.index].mean(axis=0))
        else:
            assert np.isnan(g[p.index]).all() and "greedy_test_mean" not in summary
    chunks = sorted((out / "chunks").glob("*.npz"))

    def keys(chunk):
        with np.load(chunk) as f:
            return f.files

    assert any("greedy" in keys(c) for c in chunks)
    stamps = [c.stat().st_mtime_ns for c in chunks]
    (out / "results.nc").unlink()
    (out / "index.json").unlink()
    rc, _, err = run_main(["sweep", str(path), "--out", str(out), "--no-progress"])
    assert rc == 0, err
    assert [c.stat().st_mtime_ns for c in chunks] == stamps  # reused, not computed again
    with xr.open_dataset(out / "results.nc") as ds:
        xr.testing.assert_identical(ds.load(), first)


SWEEPS_DIR = Path(__file__).resolve().parent.parent / "sweeps"
SHIPPED_SWEEPS = sorted(p for p in SWEEPS_DIR.glob("*.toml") if "[sweep]" in p.read_text())


@pytest.mark.parametrize("path", SHIPPED_SWEEPS, ids=lambda p: p.stem)
def test_every_shipped_sweep_file_is_valid(path):
    """Each sweep in sweeps/ validates point by point (nothing is compiled) into several points."""
    spec = sweeps.load(str(path))
    assert len(spec.points) > 1


def test_the_shipped_sweeps_are_found():
    assert {"pendulum-lstd-grid", "section7-ablation"} <= {p.stem for p in SHIPPED_SWEEPS}
