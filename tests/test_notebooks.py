"""The analysis notebooks: each runs from start to end in quick mode on a fresh kernel and draws
figures, and the committed notebooks carry no outputs."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from vgbp_jax import analysis

pytestmark = pytest.mark.slow  # integration: run by .ci/run and `pytest -m slow`, not by default

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOKS_DIR.glob("*.ipynb"))
CELL_TIMEOUT = 240  # seconds; a quick-mode cell takes well under a minute


def _code_cells(nb):
    return [c for c in nb.cells if c.cell_type == "code"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs_in_quick_mode(path, tmp_path, monkeypatch):
    monkeypatch.setenv("VGBP_NOTEBOOK_QUICK", "1")
    monkeypatch.setenv("VGBP_RUNS_DIR", str(tmp_path / "runs"))  # the kernel inherits both
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        kernel_name="python3",
        timeout=CELL_TIMEOUT,
        resources={"metadata": {"path": str(path.parent)}},  # runs in notebooks/, as Jupyter does
    )
    client.execute()  # raises CellExecutionError, with the traceback, if a cell fails
    outputs = [o for c in _code_cells(nb) for o in c.outputs]
    errors = [o for o in outputs if o.output_type == "error"]
    assert not errors, errors
    figures = [o for o in outputs if "image/png" in o.get("data", {})]
    assert figures, f"{path.name} displayed no figure"
    # quick results are never mistaken for real ones: none land beside real runs
    written = (tmp_path / "runs").rglob("summary.json")
    assert all("notebook-quick" in p.parts for p in written)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_committed_notebook_is_clean(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    cells = _code_cells(nb)
    assert cells
    for cell in cells:
        assert cell.outputs == [], f"{path.name}: a code cell has outputs"
        assert cell.execution_count is None, f"{path.name}: a code cell has an execution count"
    assert "VGBP_NOTEBOOK_QUICK" in cells[0].source, "the first code cell sets the parameters"


def test_notebooks_exist():
    names = {p.name for p in NOTEBOOKS}
    assert {"01-reproduce-pendulum.ipynb", "03-manipulator.ipynb"} <= names


def _write_run(out: Path, cfg: dict) -> None:
    out.mkdir(parents=True)
    (out / "summary.json").write_text(json.dumps({"config": cfg}))
    (out / "results.nc").write_bytes(b"")


def test_run_command_and_saved_match(tmp_path):
    run = analysis.Run(
        "pendulum-vgbp-lstd",
        tmp_path / "a",
        seeds=2,
        trials=3,
        overrides={"model.memory": 300, "model.scaling": [1, 0.1, 1], "model.replace": "nearest"},
    )
    cmd = run.command()
    assert cmd[:5] == [sys.executable, "-m", "vgbp_jax.cli", "run", "pendulum-vgbp-lstd"]
    assert cmd[cmd.index("--seeds") + 1] == "2" and cmd[cmd.index("--trials") + 1] == "3"
    sets = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--set"]
    assert sets == ["model.memory=300", "model.scaling=[1, 0.1, 1]", 'model.replace="nearest"']
    from vgbp_jax import config  # the --set values parse back to the same settings

    assert dict(config.parse_override(s) for s in sets) == run.overrides
    assert run.shell_command().startswith("vgbp run pendulum-vgbp-lstd --seeds 2 --trials 3")

    assert not run.saved()  # nothing there
    cfg = run.config()
    _write_run(run.out, {**cfg, "devices": 7})  # the device count does not matter
    assert run.saved()
    other = analysis.Run("pendulum-vgbp-lstd", run.out, seeds=2, trials=4, overrides=run.overrides)
    assert not other.saved()  # other trials
    smaller = analysis.Run("pendulum-vgbp-lstd", run.out, seeds=2, trials=3)
    assert not smaller.saved()  # another model memory


def test_typical_seed_and_first_trial_above():
    import numpy as np
    import xarray as xr

    returns = np.array([[-3000.0, -1000, -900], [-3000, -2000, -1800], [-3000, -3000, -3000]])
    ds = xr.Dataset(
        {
            "returns": (("seed", "trial"), returns),
            "greedy_return": (("seed", "start"), [[-800.0], [-1500.0], [-4000.0]]),
        },
        coords={"seed": [5, 6, 7]},
    )
    assert analysis.typical_seed(ds) == 6
    first = analysis.first_trial_above(ds, -1500)
    assert first[0] == 2 and np.isnan(first[1:]).all()
    assert analysis.median_first_trial_above(ds, -1500) is None  # 2 of 3 seeds never get there
    assert analysis.median_first_trial_above(ds, -2500) == 2.0
    rows = [{"a": 1, "b": None, "c": -1234.5}, {"a": 22, "b": 0.5, "c": float("nan")}]
    text = analysis.format_table(rows)
    assert text.splitlines()[0].split() == ["a", "b", "c"] and "-1234" in text


def test_ensure_reports_a_failed_run(tmp_path):
    out = tmp_path / "not-a-folder"
    out.write_text("")  # the CLI refuses an --out that is a file: status 2
    run = analysis.Run("pendulum-vgbp-lstd", out, seeds=1, trials=1)
    with pytest.raises(RuntimeError, match="status 2") as info:
        analysis.ensure([run], verbose=False)
    assert "is not a directory" in str(info.value)
