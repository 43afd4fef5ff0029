"""The package's import structure: no cycle among ``vgbp_jax`` modules, and the kernels in
``vgbp_jax/approx`` import only JAX, NumPy, their array annotations (jaxtyping), the standard
library and the package's ``envs``, so that they can be read, tested and reused on their own.

Imports are read from the source (every ``import`` statement, at module level or inside a function:
an import deferred into a function to dodge a cycle is still a cycle)."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "vgbp_jax"
APPROX_MAY_IMPORT = {"jax", "jaxlib", "numpy", "jaxtyping", "__future__", *sys.stdlib_module_names}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def is_module(name: str) -> bool:
    path = PACKAGE.parent / name.replace(".", "/")
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def imports(path: Path) -> set[str]:
    """Every module ``path`` imports, by absolute name (``from P import m`` names P.m if m is a
    submodule, else P)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                source = ".".join([*base, *([node.module] if node.module else [])])
            else:
                source = node.module or ""
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                found.add(sub if source.startswith("vgbp_jax") and is_module(sub) else source)
    return found


def graph() -> dict[str, set[str]]:
    return {module_name(p): imports(p) for p in sorted(PACKAGE.rglob("*.py"))}


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module, or of one that imports itself
    (Tarjan's algorithm)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges[v] & edges.keys():
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while not component or component[-1] != v:
                component.append(stack.pop())
                on_stack.discard(component[-1])
            if len(component) > 1 or v in edges[v]:
                found.append(sorted(component))

    for v in edges:
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_cycle():
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e"}}
    assert sorted(cycles(edges)) == [["a", "b", "c"], ["e"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_among_the_package_modules():
    edges = graph()
    assert {"vgbp_jax.cli", "vgbp_jax.approx.llr", "vgbp_jax.agents.vgbp"} <= edges.keys()
    assert cycles(edges) == []


def allowed_in_approx(module: str) -> bool:
    own = module.startswith(("vgbp_jax.envs.", "vgbp_jax.approx.")) or module in {
        "vgbp_jax.envs",
        "vgbp_jax.approx",
    }
    return own or module.split(".")[0] in APPROX_MAY_IMPORT


def test_the_import_rule_of_the_kernels_can_fail():
    assert not allowed_in_approx("vgbp_jax.native") and not allowed_in_approx("requests")
    assert allowed_in_approx("jax.numpy") and allowed_in_approx("vgbp_jax.envs.base")


def test_the_kernels_import_only_jax_numpy_and_envs():
    for path in sorted((PACKAGE / "approx").rglob("*.py")):
        outside = sorted(m for m in imports(path) if not allowed_in_approx(m))
        assert not outside, f"{path.name} imports {outside}"
