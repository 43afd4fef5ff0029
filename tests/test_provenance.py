"""Every result file records what made it (configuration, rows, precision, versions, source
hash), and the edges of the output folders: one command per folder (a lock), run and sweep
folders kept apart, --force leaving nothing of an earlier result, damaged files reported in one
line, bad sweep-file values and seed indices refused before anything is written."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from clihelp import run_main
from sweephelp import TINY, one_error_line

from vgbp_jax import files, provenance, results
from vgbp_jax import sweep as sweeps

RUN = ["run", "pendulum-vgbp-lstd", "--seeds", "2", "--seed", "5", "--trials", "3"]
RUN += ["--set", "model.memory=200", "--set", "critic.rbf.counts=[10, 10]", "--no-progress"]
VERSION_KEYS = {"python", "jax", "jaxlib", "numpy", "optax", "vgbp_jax"}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("prov") / "tiny.toml"
    path.write_text(TINY)
    return path


@pytest.fixture(scope="module")
def swept(tiny):
    out = tiny.parent / "swept"
    rc, _, err = run_main(["sweep", str(tiny), "--out", str(out), "--no-progress"])
    assert rc == 0, err
    return out


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    out = tmp_path_factory.mktemp("prov-run") / "run"
    rc, _, err = run_main([*RUN, "--out", str(out)])
    assert rc == 0, err
    return out


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def assert_identity(record: dict) -> None:
    assert record["precision"] == "float32"
    assert record["source_hash"] == provenance.source_hash()
    versions = record["versions"]
    versions = json.loads(versions) if isinstance(versions, str) else versions
    assert VERSION_KEYS <= set(versions)


def test_the_source_hash_changes_with_any_source_file(tmp_path, monkeypatch):
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "native").mkdir()
    (tmp_path / "native" / "b.cc").write_text("int x;\n")
    (tmp_path / "notes.txt").write_text("not source\n")
    monkeypatch.setattr(provenance, "PACKAGE", tmp_path)

    def fresh() -> str:
        provenance.source_hash.cache_clear()
        return provenance.source_hash()

    try:
        first = fresh()
        (tmp_path / "notes.txt").write_text("changed\n")
        assert fresh() == first
        (tmp_path / "native" / "b.cc").write_text("int y;\n")
        assert fresh() != first
    finally:
        monkeypatch.undo()
        provenance.source_hash.cache_clear()


def test_a_run_records_what_made_it(ran):
    summary = json.loads((ran / "summary.json").read_text())
    assert VERSION_KEYS <= set(summary["versions"])
    assert_identity(summary["provenance"])
    assert summary["provenance"]["seed_indices"] == [5, 6]
    assert summary["config"]["critic.rbf.counts"] == [10, 10]
    ds = results.open_results(ran)
    assert_identity(ds.attrs)
    assert json.loads(ds.attrs["config"])["seed"] == 5
    assert ds.seed.values.tolist() == [5, 6]


def test_a_sweep_records_what_made_it_in_every_file(swept):
    index = json.loads((swept / "index.json").read_text())
    assert_identity(index["provenance"])
    assert index["provenance"]["seed_indices"] == [0, 1]
    assert [e["config"]["critic.lambda"] for e in index["points"]] == [0.0, 0.5, 0.9]
    for e in index["points"]:
        summary = json.loads((swept / e["summary"]).read_text())
        assert summary["provenance"]["point"] == e["index"]
        assert_identity(summary["provenance"])
    ds = results.open_checked(swept / "results.nc")
    assert_identity(ds.attrs)
    assert len(json.loads(ds.attrs["configs"])) == 3
    for path in (swept / "chunks").glob("*.npz"):
        with np.load(path) as f:
            identity = json.loads(str(f["identity"]))
            assert_identity(identity)
            assert len(f["point"]) == len(f["seed"]) == len(f["returns"])
            assert set(identity["configs"]) == {str(i) for i in f["point"]}


@pytest.mark.slow
def test_a_float64_run_records_float64(tmp_path):
    code = textwrap.dedent(
        f"""
        import sys
        from vgbp_jax import cli
        sys.exit(cli.main({[*RUN, "--x64", "--out", str(tmp_path / "o")]!r}))
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["provenance"]["precision"] == "float64"
    assert results.open_results(tmp_path / "o").attrs["precision"] == "float64"


def test_a_one_axis_product_sweep_opens_with_its_axis(swept):
    ds = sweeps.open_sweep(swept)
    assert ds.returns.dims == ("seed", "trial", "critic.lambda")
    assert ds["critic.lambda"].values.tolist() == [0.0, 0.5, 0.9]


def test_the_shipped_one_axis_sweep_would_open(tmp_path):
    """pendulum-lstd-a0 has one axis: its dataset, as ``write`` makes it, opens by that axis."""
    spec = sweeps.load("pendulum-lstd-a0")
    assert len(spec.axes) == 1 and spec.mode == "product"
    n = len(spec.points)
    shape = (n, 2, 3)
    ds = sweeps.dataset(spec, np.zeros(shape), np.zeros(shape, bool), np.arange(2))
    results.write_dataset(tmp_path / "results.nc", ds)
    (tmp_path / "index.json").write_text(json.dumps({"mode": spec.mode}))
    opened = sweeps.open_sweep(tmp_path)
    assert opened.returns.shape == (2, 3, n)


@pytest.mark.parametrize("what", ["summary.json", "results.nc"])
@pytest.mark.parametrize("how", ["truncate", "flip"])
def test_plot_of_a_damaged_run_is_one_line(ran, tmp_path, what, how):
    """A cut-short file, or one byte changed (in results.nc's numbers: its checksum finds it)."""
    import shutil

    out = tmp_path / "run"
    shutil.copytree(ran, out)
    data = bytearray((out / what).read_bytes())
    if how == "truncate":
        del data[len(data) // 2 :]
    else:
        ds = results.open_checked(ran / "results.nc")
        # a byte inside the stored returns (big-endian float64): a changed number, no error
        at = data.find(ds.returns.values.astype(">f8").tobytes()) if what == "results.nc" else 2
        data[at + 3] ^= 0x01 if what == "results.nc" else 0xFF
    (out / what).write_bytes(bytes(data))
    rc, _, err = run_main(["plot", str(out), "--out", str(tmp_path / "c.png")])
    assert rc == 2 and "damaged" in one_error_line(err)


def test_a_second_command_into_a_folder_being_written_is_refused(ran, tmp_path):
    out = tmp_path / "busy"
    with files.locked(out):
        rc, _, err = run_main([*RUN, "--out", str(out)])
        assert rc == 2 and "being written by another vgbp command" in one_error_line(err)
    assert not out.exists()  # the lock made it, and it was left empty


def test_the_lock_of_a_killed_command_is_released(tmp_path):
    out = tmp_path / "o"
    code = f"import os; from vgbp_jax import files; held = files.locked({str(out)!r}); "
    code += "held.__enter__(); "
    code += "os.kill(os.getpid(), 9)"
    subprocess.run([sys.executable, "-c", code], timeout=60)
    assert (out / files.LOCK_NAME).exists()  # left behind, but no longer held
    with files.locked(out):
        pass


def test_run_and_sweep_folders_are_kept_apart(ran, swept, tiny):
    """Not even with --force: a typo in --out must not replace another kind of results."""
    before_run, before_sweep = snapshot(ran), snapshot(swept)
    for force in ([], ["--force"]):
        rc, _, err = run_main([*RUN, "--out", str(swept), *force])
        assert rc == 2 and "holds a sweep's results" in one_error_line(err)
        rc, _, err = run_main(["sweep", str(tiny), "--out", str(ran), "--no-progress", *force])
        assert rc == 2 and "holds a run's results" in one_error_line(err)
    assert snapshot(ran) == before_run and snapshot(swept) == before_sweep


def test_force_leaves_nothing_of_an_earlier_sweep(swept, tmp_path):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(swept, out)
    smaller = tmp_path / "smaller.toml"
    smaller.write_text(TINY.replace("[0.0, 0.5, 0.9]", "[0.2, 0.7]"))
    rc, _, err = run_main(["sweep", str(smaller), "--out", str(out), "--no-progress", "--force"])
    assert rc == 0, err
    assert sorted(p.name for p in (out / "points").iterdir()) == ["0000", "0001"]
    for path in (out / "chunks").glob("*.npz"):
        with np.load(path) as f:
            assert set(f["point"].tolist()) <= {0, 1}
            configs = json.loads(str(f["identity"]))["configs"]
            assert {c["critic.lambda"] for c in configs.values()} <= {0.2, 0.7}


def test_a_damaged_sweep_marker_is_one_line(swept, tmp_path, tiny):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(swept, out)
    (out / "index.json").unlink()
    (out / "sweep.json").write_bytes(b'{"sweep": "ti')
    rc, _, err = run_main(["sweep", str(tiny), "--out", str(out), "--no-progress"])
    assert rc == 2 and "--force" in one_error_line(err)


BAD_SWEEPS = {
    "memory-text": 'memory_gb = "x"',
    "memory-inf": "memory_gb = inf",
    "memory-nan": "memory_gb = nan",
    "memory-bool": "memory_gb = true",
    "experiment-number": None,
    "title-number": "title = 3",
    "set-not-table": 'set = "trials=3"',
    "seeds-past-2-31": f"seed = {2**31 - 1}",
}


@pytest.mark.parametrize("key", BAD_SWEEPS, ids=BAD_SWEEPS)
def test_ill_typed_sweep_values_exit_2_before_writing(key, tmp_path):
    text = TINY.replace("seeds = 2", f"seeds = 2\n{BAD_SWEEPS[key]}") if BAD_SWEEPS[key] else None
    if key == "experiment-number":
        text = TINY.replace('experiment = "pendulum-vgbp-lstd"', "experiment = 7")
    if key == "set-not-table":
        text = TINY.replace('[sweep.set]\ntrials = 4\n"model.memory" = 200\n', "").replace(
            "seeds = 2", f"seeds = 2\n{BAD_SWEEPS[key]}"
        )
        text = text.replace('"model.neighbours" = 10\n"critic.rbf.counts" = [10, 10]\n', "")
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = tmp_path / "out"
    rc, _, err = run_main(["sweep", str(path), "--out", str(out)])
    assert rc == 2, err
    one_error_line(err)
    assert not out.exists()


@pytest.mark.parametrize(
    "axes",
    ['"critic.lambda" = [0.5, 0.5]', '"critic.lambda" = [0.5, 0.50]\n"gamma" = [0.97]'],
)
def test_duplicate_sweep_points_exit_2(axes, tmp_path):
    path = tmp_path / "dup.toml"
    path.write_text(TINY.replace('"critic.lambda" = [0.0, 0.5, 0.9]', axes))
    rc, _, err = run_main(["sweep", str(path), "--out", str(tmp_path / "out")])
    assert rc == 2 and "sweep point 1 repeats point 0" in one_error_line(err)
    assert not (tmp_path / "out").exists()


def test_seed_indices_past_2_31_exit_2(tmp_path):
    out = tmp_path / "out"
    rc, _, err = run_main([*RUN, "--seed", str(2**31 - 1), "--out", str(out)])
    assert rc == 2 and "2147483647" in one_error_line(err)
    assert not out.exists()


@pytest.mark.parametrize("command", [RUN, ["sweep", "pendulum-lstd-a0"], ["plot", "x"]])
def test_an_empty_out_is_refused(command, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, _, err = run_main([*command, "--out", ""])
    assert rc == 2 and "empty" in one_error_line(err)
    assert list(tmp_path.iterdir()) == []


def test_precision_follows_jax():
    assert provenance.precision() == "float32"
    with jax.enable_x64(True):
        assert provenance.precision() == "float64"


def test_a_signal_whose_exception_is_swallowed_still_leaves_in_one_line(tmp_path):
    """A handler's exception raised inside a garbage-collector callback is printed as ignored
    and lost (seen with JAX's): the fallback leaves anyway, with the line and status, and
    releases the folder it held."""
    out = tmp_path / "o"
    code = textwrap.dedent(
        f"""
        import signal, time
        from vgbp_jax import cli, files
        held = files.locked({str(out)!r})
        held.__enter__()
        try:
            cli._on_signal(signal.SIGTERM, None)
        except BaseException:
            pass  # swallowed, as where Python prints "Exception ignored in"
        time.sleep(60)
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=50)
    assert proc.returncode == 143
    assert proc.stderr.strip() == "vgbp: terminated; no results written"
    assert not out.exists()
