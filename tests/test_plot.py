"""``vgbp plot`` and what ``vgbp run`` saves for it: the comparison figure (Fig. 2(h)), policy maps
(Fig. 2(b, d, f)) and greedy trajectories (Fig. 3)."""

from __future__ import annotations

import os
import shutil

import matplotlib.image
import numpy as np
import pytest
import xarray as xr
from clihelp import run_main

from vgbp_jax.reference import pendulum as ref_pendulum

pytestmark = pytest.mark.slow  # integration: run by .ci/run and `pytest -m slow`, not by default

RUNS = {
    "lstd": ["pendulum-vgbp-lstd", "--set", "model.memory=200", "--set", "model.neighbours=10"],
    "sarsa": ["pendulum-sarsa", "--set", "critic.rbf.counts=[8, 8]"],
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("plot")
    dirs = {}
    for key, args in RUNS.items():
        out = base / key
        rc, _, err = run_main(
            ["run", *args, "--seeds", "2", "--trials", "4", "--no-progress", "--out", str(out)]
        )
        assert rc == 0, err
        dirs[key] = out
    return base, dirs


def assert_non_trivial_png(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    img = matplotlib.image.imread(path)
    assert img.shape[0] > 200 and img.shape[1] > 200
    assert img[..., :3].std() > 0.05  # not a blank canvas


def test_plot_writes_comparison_maps_and_trajectories(runs):
    base, dirs = runs
    out = base / "comparison.png"
    rc, stdout, err = run_main(["plot", str(dirs["lstd"]), str(dirs["sarsa"]), "--out", str(out)])
    assert rc == 0, err
    assert str(out) in stdout
    assert_non_trivial_png(out)
    for d in dirs.values():
        assert_non_trivial_png(d / "policy_map.png")
        assert_non_trivial_png(d / "trajectory.png")


def test_saved_greedy_trajectory_follows_the_dynamics(runs):
    """The saved trajectory starts hanging down, obeys eq. (40) under the saved actions (NumPy
    reference simulator), and its return is the sum of eq. (41) along it."""
    _, dirs = runs
    params = ref_pendulum.PendulumParams()
    for d in dirs.values():
        with xr.open_dataset(d / "results.nc") as ds:
            states = ds["greedy_states"].isel(start=0).values
            actions = ds["greedy_actions"].isel(start=0).values
            returns = ds["greedy_return"].isel(start=0).values
            policy = ds["policy"].values
            assert ds["policy"].dims == ("seed", "map_theta", "map_theta_dot", "action")
        assert states.shape == (2, 101, 2) and actions.shape == (2, 100, 1)
        np.testing.assert_allclose(states[:, 0], [[-np.pi, 0.0]] * 2, atol=1e-6)
        assert np.all(np.abs(policy) <= 3.0 + 1e-9) and np.all(np.abs(actions) <= 3.0 + 1e-9)
        for seed in range(2):
            total = 0.0
            for k in range(100):
                s, a = states[seed, k], actions[seed, k, 0]
                total += ref_pendulum.pendulum_reward(s, a, params)
                s_next = ref_pendulum.pendulum_step(s, a, params)
                np.testing.assert_allclose(states[seed, k + 1], s_next, rtol=1e-3, atol=1e-3)
            assert returns[seed] == pytest.approx(total, rel=1e-4)


def test_sarsa_policy_map_uses_the_action_set(runs):
    _, dirs = runs
    with xr.open_dataset(dirs["sarsa"] / "results.nc") as ds:
        values = np.unique(np.round(ds["policy"].values, 6))
    assert set(values) <= {-3.0, 0.0, 3.0}


@pytest.mark.parametrize(
    "extra",
    [["--out", "figure.txt"], ["--out", "missing/dir/figure.png"], ["--seed", "99"]],
    ids=["bad-suffix", "missing-folder", "unknown-seed"],
)
def test_plot_bad_input_exits_2(runs, extra, tmp_path, monkeypatch):
    _, dirs = runs
    monkeypatch.chdir(tmp_path)
    rc, stdout, err = run_main(["plot", str(dirs["lstd"]), *extra])
    assert rc == 2
    assert len(err.splitlines()) == 1 and err.startswith("vgbp: error:")
    assert stdout == ""
    assert list(tmp_path.iterdir()) == []


def test_plot_of_a_folder_without_results_exits_2(tmp_path):
    rc, _, err = run_main(["plot", str(tmp_path)])
    assert rc == 2
    assert "holds no run results" in err


def test_a_figure_that_cannot_be_written_is_one_line_and_status_1(runs, tmp_path):
    """--out names an existing folder (with a figure's suffix): every check passes, and the
    write fails only at the end; one line naming the file meant (not its temporary name), no
    traceback, and nothing left beside it."""
    _, dirs = runs
    blocked = tmp_path / "figure.png"
    blocked.mkdir()
    rc, stdout, err = run_main(["plot", str(dirs["lstd"]), "--out", str(blocked)])
    assert rc == 1
    assert err.count("\n") == 1 and err.startswith("vgbp: error:"), err
    assert str(blocked) in err and ".tmp-" not in err
    assert stdout == ""
    assert [p.name for p in tmp_path.iterdir()] == ["figure.png"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into any folder")
def test_plot_into_a_read_only_run_folder_exits_2_before_drawing(runs, tmp_path):
    _, dirs = runs
    locked = tmp_path / "locked"
    shutil.copytree(dirs["lstd"], locked)
    locked.chmod(0o500)
    try:
        rc, _, err = run_main(["plot", str(locked), "--out", str(tmp_path / "c.png")])
    finally:
        locked.chmod(0o700)
    assert rc == 2 and "not writable" in err
    assert not (tmp_path / "c.png").exists()
