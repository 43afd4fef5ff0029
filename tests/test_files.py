"""``files.atomic_write``: a file appears whole under its name or not at all, and a failure names
the file meant, not its temporary name."""

from __future__ import annotations

import errno
import os

import pytest

from vgbp_jax import files


def test_a_write_lands_under_its_name_with_ordinary_permissions(tmp_path):
    target = tmp_path / "summary.json"
    files.atomic_write(target, lambda p: p.write_text("{}"))
    assert target.read_text() == "{}"
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask


def test_a_missing_folder_is_reported_by_the_target_name(tmp_path):
    target = tmp_path / "missing" / "results.nc"
    with pytest.raises(FileNotFoundError) as info:
        files.atomic_write(target, lambda p: p.write_text("x"))
    assert info.value.filename == str(target)


def test_a_failed_write_leaves_nothing_and_names_the_target(tmp_path):
    target = tmp_path / "results.nc"

    def disk_full(tmp):
        tmp.write_text("half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp))

    with pytest.raises(OSError) as info:
        files.atomic_write(target, disk_full)
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(target)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("error", [KeyboardInterrupt(), OSError("a library's own message")])
def test_other_failures_pass_through_unchanged_and_leave_nothing(tmp_path, error):
    def fail(tmp):
        tmp.write_text("half")
        raise error

    with pytest.raises(type(error)) as info:
        files.atomic_write(tmp_path / "learning_curve.png", fail)
    assert info.value is error
    assert list(tmp_path.iterdir()) == []
