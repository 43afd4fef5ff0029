"""The README names what the project ships: every experiment and sweep file, every notebook, every
figure it shows, and the history file its performance section points to."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
SHIPPED = sorted(p.stem for p in (ROOT / "sweeps").glob("*.toml"))
NOTEBOOKS = sorted(p.stem for p in (ROOT / "notebooks").glob("*.ipynb"))


def test_there_is_something_to_check():
    assert len(SHIPPED) >= 10 and len(NOTEBOOKS) >= 3


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_toml_is_listed_in_the_command_line_section(name):
    section = README.split("## Command line", 1)[1].split("\n## ", 1)[0]
    assert f"`{name}`" in section, f"sweeps/{name}.toml is not listed under 'Command line'"


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_every_notebook_is_described(name):
    assert f"`{name}`" in README, f"notebooks/{name}.ipynb is not described in the README"


def test_every_linked_file_exists():
    links = re.findall(r"\]\(((?:docs|notebooks|sweeps|benchmarks)/[^)\s]+)\)", README)
    assert links, "the README links no project file"
    missing = [link for link in links if not (ROOT / link).exists()]
    assert not missing, f"the README links missing files: {missing}"
