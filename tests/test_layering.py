"""Dependencies point one way: core <- services <- console script, and no cycle anywhere.

The import graph is read from the sources (every ``import`` statement, at module level or
inside a function: a lazy import is still a dependency), so a cycle hidden behind a
function-level import is found too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("atlas_cueing", "atlas_cueing_services")


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports_of(path: Path) -> set[str]:
    """The project modules a source file imports (resolved, relative ones included)."""
    mod = module_name(path)
    pkg = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[: len(base) - node.level + 1]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            names = [prefix] + [f"{prefix}.{a.name}" for a in node.names]
        else:
            continue
        out.update(n for n in names if n.split(".")[0] in PACKAGES)
    return out


def graph() -> dict[str, set[str]]:
    files = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")]
    mods = {module_name(p): p for p in files}
    g: dict[str, set[str]] = {}
    for m, p in mods.items():
        deps = set()
        for name in imports_of(p):
            while name and name not in mods:  # `from pkg import name` may name an attribute
                name = name.rpartition(".")[0]
            if name and name != m:
                deps.add(name)
        g[m] = deps
    return g


def test_the_core_imports_nothing_of_the_services():
    bad = {m: sorted(d for d in deps if d.startswith("atlas_cueing_services"))
           for m, deps in graph().items() if m.split(".")[0] == "atlas_cueing"}
    assert not {m: d for m, d in bad.items() if d}


def strongly_connected(g: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's algorithm: the components with more than one module (the cycles)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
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

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_anywhere():
    g = graph()
    # a package's __init__ re-exporting its modules is not a cycle of concepts
    for m in list(g):
        g[m] = {d for d in g[m] if not m.startswith(d + ".")}
    assert strongly_connected(g) == []


@pytest.mark.parametrize("cycle", [{"a": {"b"}, "b": {"c"}, "c": {"a"}}])
def test_the_cycle_finder_finds_a_cycle(cycle):
    assert strongly_connected(cycle) == [["a", "b", "c"]]
