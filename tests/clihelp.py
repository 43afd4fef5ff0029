"""Running the ``vgbp`` command line inside the test process."""

from __future__ import annotations

import contextlib
import io
import shutil
import sys
from pathlib import Path

from vgbp_jax import cli


def vgbp_script() -> str:
    """The installed ``vgbp`` console script, for tests in a fresh process."""
    exe = Path(sys.executable).parent / "vgbp"
    return str(exe) if exe.exists() else shutil.which("vgbp")


def run_main(argv: list[str]) -> tuple[int, str, str]:
    """``cli.main(argv)`` with its stdout and stderr captured: (status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    return rc, out.getvalue(), err.getvalue()


# a Python program's preamble that makes gymnax, flax and rejax unimportable
WITHOUT_EXTRA = """
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("gymnax", "flax", "rejax"):
            raise ImportError(f"No module named {name!r}")
sys.meta_path.insert(0, Block())
"""
