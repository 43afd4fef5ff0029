"""Writing results safely: the checks of output folders and files, atomic writes, and the user
cache folder.

Kept apart from ``results`` (which imports xarray, pandas and SciPy: 0.3-0.5 s) so that the
command line can check ``--out`` before a run without paying those imports on the main thread;
they happen in a thread while the run computes (``cli.cmd_run``).
"""

from __future__ import annotations

import os
import tempfile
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
