"""Writing results safely: the checks of output folders and files, atomic writes, and the user
cache folder.

Kept apart from ``results`` (which imports xarray, pandas and SciPy: 0.3-0.5 s) so that the
command line can check ``--out`` before a run without paying those imports on the main thread;
they happen in a thread while the run computes (``cli.cmd_run``).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


def out_folder_problem(out: Path) -> str | None:
    """Why results cannot go into the folder ``out`` (created if missing), or None if they can:
    ``out`` must be a folder or not exist, and its nearest existing ancestor a writable folder."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        return f"--out {out} exists and is not a directory"
    parent = out
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        return f"--out {out}: {parent} is not a writable directory"
    return None


# What each command writes into its folder: a folder holds one kind of result, and --force
# removes all of its kind's files, so that none of an earlier result is left beside a new one.
RUN_OUTPUTS = (
    "summary.json",
    "results.nc",
    "learning_curve.png",
    "policy_map.png",
    "trajectory.png",
)
SWEEP_OUTPUTS = (
    "sweep.json",
    "index.json",
    "results.nc",
    "sensitivity.png",
    "comparison.png",
    "table.csv",
    "table.md",
    "chunks",
    "points",
)
OUTPUT_FOLDERS = ("chunks", "points")  # the outputs that are folders
RUN_MARKS = ("summary.json", "learning_curve.png")  # results.nc is in both: no mark
SWEEP_MARKS = ("sweep.json", "index.json", "chunks", "points")
LOCK_NAME = ".vgbp.lock"


def folder_kind(out: Path) -> str | None:
    """The command (run, sweep) whose files ``out`` holds, None if it holds neither's."""
    for kind, marks in (("sweep", SWEEP_MARKS), ("run", RUN_MARKS)):
        if any((Path(out) / name).exists() for name in marks):
            return kind
    return None


def wrong_kind_problem(out: Path, kind: str) -> str | None:
    """Why the command ``kind`` (run, sweep) must not write into ``out``: another kind's results
    are there (even with --force: the user may have mistyped a folder of other results)."""
    found = folder_kind(out)
    if found is None or found == kind:
        return None
    return (
        f"--out {out} holds a {found}'s results, not a {kind}'s; choose another folder "
        "(or delete it)"
    )


def is_empty(out: Path) -> bool:
    """No file in ``out`` but a lock or an interrupted write's temporary file."""
    return not any(p for p in Path(out).iterdir() if not _ours(p))


def _ours(p: Path) -> bool:
    return p.name == LOCK_NAME or is_temporary(p)


def is_temporary(p: Path) -> bool:
    """A temporary file of ``atomic_write``, which a killed command may leave."""
    return p.name.startswith(".") and ".tmp-" in p.name


def remove_outputs(out: Path, names: tuple[str, ...]) -> None:
    """Remove the files and folders ``names`` from ``out`` (a --force start over)."""
    for name in names:
        path = Path(out) / name
        if name in OUTPUT_FOLDERS and path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.is_symlink() or not path.is_dir():  # a folder where a file goes stays: the
            path.unlink(missing_ok=True)  # write there fails, in one line


def remove_temporaries(out: Path) -> None:
    """The temporary files killed writes left in ``out`` and its subfolders (call it holding
    ``locked(out)``: no other command then writes there)."""
    for path in Path(out).rglob(".*.tmp-*"):
        if path.is_file() and is_temporary(path):
            path.unlink(missing_ok=True)


class FolderBusy(Exception):
    """Another command is writing into the folder (reported in one line, exit status 2)."""


_HELD: dict[Path, bool] = {}  # the lock files this process holds: did it create their folder?


def abandon() -> None:
    """Release what ``locked`` holds, for a process about to leave at once (``os._exit``)."""
    for path, created in list(_HELD.items()):
        _release(path, created)


def _release(path: Path, created: bool) -> None:
    _HELD.pop(path, None)
    path.unlink(missing_ok=True)
    if created:
        with contextlib.suppress(OSError):
            path.parent.rmdir()  # only if empty


@contextlib.contextmanager
def locked(out: Path) -> Iterator[None]:
    """Hold the folder ``out`` (created if missing) for one command: a second command into it
    is refused (``FolderBusy``) while this one runs. An exclusive ``flock`` on ``out/.vgbp.lock``,
    which the system releases when the process ends however it ends; the file is removed on a
    normal exit (and ``out`` too, if this created it and it is still empty). Temporary files of
    killed writes are removed once the folder is held."""
    out = Path(out)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK_NAME
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise FolderBusy(
                f"--out {out} is being written by another vgbp command; wait for it to end or "
                "choose another folder"
            ) from None
        with contextlib.suppress(FileNotFoundError):
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                break  # else its holder removed the file between our open and lock: again
        os.close(fd)
    _HELD[path] = created
    try:
        remove_temporaries(out)
        yield
    finally:
        _release(path, created)
        os.close(fd)


FIGURE_SUFFIXES = (".png", ".pdf", ".svg")  # the figure formats the commands write


def file_problem(option: str, path: Path, suffixes: tuple[str, ...] = ()) -> str | None:
    """Why the file ``path``, given as ``option``, cannot be written, or None if it can: in an
    existing writable folder, and with one of ``suffixes`` where they are given."""
    path = Path(path)
    if suffixes and path.suffix.lower() not in suffixes:
        *first, last = suffixes
        return f"{option} {path}: expected a {', '.join(first)} or {last} file"
    if not path.parent.is_dir():
        return f"{option} {path}: folder {path.parent} does not exist"
    if not os.access(path.parent, os.W_OK):
        return f"{option} {path}: folder {path.parent} is not writable"
    return None


def user_cache() -> Path:
    """The package's folder in the user cache: $XDG_CACHE_HOME/vgbp-jax, else ~/.cache/vgbp-jax."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "vgbp-jax"


def atomic_write(path: Path, write) -> None:
    """Write through ``write(tmp_path)`` to a temporary file beside ``path``, then rename it into
    place, so an interrupted write never leaves a half-written file under the final name."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.tmp-", suffix=path.suffix, dir=path.parent)
    except OSError as exc:
        raise _named(exc, path) from exc
    os.close(fd)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; results are ordinary files
        write(Path(tmp))
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise _named(exc, path) from exc
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _named(exc: OSError, path: Path) -> OSError:
    """``exc`` about the file meant, ``path``, rather than its temporary name."""
    if exc.errno is None:  # a library's own OSError, with a message only
        return exc
    return type(exc)(exc.errno, exc.strerror, str(path))
