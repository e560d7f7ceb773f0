"""The house: the import graph of sipnav has no circle and no arrow from a runtime layer upwards.

Every ``import`` counts, also those inside functions and under ``TYPE_CHECKING``:
a lazy import is still a dependency. The checker itself is tested on a small
package with a planted circle and a planted upward arrow.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import sipnav

#: Layer of every top-level part of sipnav; an import may only go to the same layer or below.
LAYERS = {
    # foundation: no sipnav imports outside this layer
    "sipnav": 0, "defaults": 0, "frames": 0, "end_effector": 0, "viz": 0,
    # runtime parts
    "sim": 1, "robot": 1, "perception": 1, "lusnet": 1, "servo": 1, "record": 1, "ros2": 1,
    # composition: the loop, perception in it, the spec and the one builder
    "nav": 2,
    # the rig: hardware drivers, image streams, the two-process deployment (built on the composition)
    "rig": 2,
    # evaluation, campaigns, reports, benchmarks
    "eval": 3, "bench": 3, "envs": 3,
    # the command line
    "cli": 4,
}


def module_names(root: Path, package: str) -> dict[str, Path]:
    """``{dotted module name: file}`` of every module of the package at ``root``."""
    out = {}
    for f in root.rglob("*.py"):
        parts = (package, *f.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = f
    return out


def import_graph(root: Path, package: str) -> dict[str, set[str]]:
    """``{module: modules of the package it imports}``, every import statement counted."""
    mods = module_names(root, package)
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for name, path in mods.items():
        here = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = here.split(".")[: len(here.split(".")) - (node.level - 1)]
                    base = ".".join(up + ([node.module] if node.module else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            for t in targets:
                while t and t not in mods:
                    t = t.rpartition(".")[0]
                if t and t != name:
                    graph[name].add(t)
    return graph


def part(module: str) -> str:
    """Top-level part of a dotted module name (``sipnav.eval.faults`` -> ``eval``)."""
    bits = module.split(".")
    return bits[1] if len(bits) > 1 else bits[0]


def upward_arrows(graph: dict[str, set[str]], layers: dict[str, int]) -> list[str]:
    bad = []
    for a, targets in graph.items():
        for b in targets:
            if layers[part(b)] > layers[part(a)]:
                bad.append(f"{a} (layer {layers[part(a)]}) imports {b} (layer {layers[part(b)]})")
    return sorted(bad)


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def part_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for a, targets in graph.items():
        out.setdefault(part(a), set()).update(part(b) for b in targets if part(b) != part(a))
    return out


ROOT = Path(sipnav.__file__).parent
GRAPH = import_graph(ROOT, "sipnav")


def test_every_part_has_a_layer():
    assert {part(m) for m in GRAPH} <= set(LAYERS), sorted({part(m) for m in GRAPH} - set(LAYERS))


def test_no_import_goes_up_a_layer():
    assert upward_arrows(GRAPH, LAYERS) == []


@pytest.mark.parametrize("level", ["module", "part"])
def test_no_circles(level):
    assert cycles(GRAPH if level == "module" else part_graph(GRAPH)) == []


def test_the_runtime_never_imports_evaluation_or_the_cli():
    runtime = [m for m in GRAPH if LAYERS[part(m)] <= LAYERS["nav"]]
    assert runtime and not [(m, t) for m in runtime for t in GRAPH[m] if part(t) in ("eval", "bench", "cli")]


def test_the_checker_finds_planted_defects(tmp_path):
    pkg = tmp_path / "pkg"
    for name, text in {
        "__init__.py": "",
        "low/__init__.py": "",
        "low/a.py": "def f():\n    from ..high import b  # upward, and lazy\n",
        "high/__init__.py": "",
        "high/b.py": "from ..low import a\nfrom . import c\n",
        "high/c.py": "from pkg.high import b  # a circle inside one part\n",
    }.items():
        (pkg / name).parent.mkdir(parents=True, exist_ok=True)
        (pkg / name).write_text(text)
    graph = import_graph(pkg, "pkg")
    assert graph["pkg.low.a"] == {"pkg.high.b"} and graph["pkg.high.b"] == {"pkg.low.a", "pkg.high.c"}
    assert upward_arrows(graph, {"pkg": 0, "low": 0, "high": 1}) == ["pkg.low.a (layer 0) imports pkg.high.b (layer 1)"]
    assert cycles(graph) == [["pkg.high.b", "pkg.high.c", "pkg.low.a"]]
    assert cycles(part_graph(graph)) == [["high", "low"]]
