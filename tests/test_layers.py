"""The layering (``pyproject.toml``'s import-linter contract) holds, and no module cycle exists."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_the_layers_contract_is_kept():
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    r = subprocess.run([exe], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "0 broken" in r.stdout, r.stdout[-3000:]


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    colour: dict[str, int] = {}
    found: list[list[str]] = []

    def visit(u: str, stack: list[str]) -> None:
        colour[u] = 1
        stack.append(u)
        for v in sorted(edges[u]):
            if colour.get(v) == 1:
                found.append(stack[stack.index(v) :] + [v])
            elif v not in colour:
                visit(v, stack)
        stack.pop()
        colour[u] = 2

    for m in sorted(edges):
        if m not in colour:
            visit(m, [])
    return found


def test_no_import_cycles_between_modules():
    graph = grimp.build_graph("marl_harvest")
    # A module importing its own package (for a sibling: ``from marl_harvest.logging import
    # topics``) is not a cycle between modules.
    edges = {
        m: {t for t in graph.find_modules_directly_imported_by(m) if not m.startswith(t + ".")}
        for m in graph.modules
    }
    assert _cycles(edges) == []
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]


@pytest.mark.parametrize("pattern", ["SPEC section", "../shared", "SPEC.md"])
def test_the_package_cites_only_its_own_rules(pattern):
    hits = [
        f"{p.relative_to(ROOT)}:{i}"
        for p in (ROOT / "marl_harvest").rglob("*.py")
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if pattern in line
    ]
    assert hits == []


def test_every_module_has_a_layer():
    import tomllib

    contract = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    (layers,) = [c["layers"] for c in contract["contracts"] if c["type"] == "layers"]
    named = {name.strip() for layer in layers for name in layer.split("|")}
    top = {
        f"marl_harvest.{p.stem}"
        for p in (ROOT / "marl_harvest").iterdir()
        if (p.suffix == ".py" and p.stem != "__init__") or (p / "__init__.py").is_file()
    }
    assert top - named == set()


#: The longest function the package may hold (issue: a house that is easy to change).
MAX_FUNCTION_LINES = 120


def test_no_function_is_longer_than_the_limit():
    import ast

    long = [
        f"{p.relative_to(ROOT)}:{n.lineno} {n.name} ({n.end_lineno - n.lineno + 1} lines)"
        for p in sorted((ROOT / "marl_harvest").rglob("*.py"))
        for n in ast.walk(ast.parse(p.read_text()))
        if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)
        and n.end_lineno - n.lineno + 1 > MAX_FUNCTION_LINES
    ]
    assert long == []
