"""The core package imports as a tree: no module of ``wmr/`` reaches itself through its imports.

Imports inside functions count too (a deferred import is still a dependency).
"""

from __future__ import annotations

import ast
from pathlib import Path

WMR = Path(__file__).resolve().parents[1] / "wmr"


def _graph() -> dict[str, set[str]]:
    mods: dict[str, Path] = {}
    for p in WMR.rglob("*.py"):
        parts = p.relative_to(WMR.parent).with_suffix("").parts
        mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p

    def known(name: str) -> str:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name

    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, p in mods.items():
        for node in ast.walk(ast.parse(p.read_text())):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            for name in names:
                target = known(name)
                if not target.startswith("wmr") or target == m:
                    continue
                graph[m].add(target)
                # importing wmr.a.b runs wmr/a/__init__.py first (unless m is wmr.a or inside it)
                pieces = target.split(".")
                for i in range(2, len(pieces)):
                    parent = ".".join(pieces[:i])
                    if m != parent and not m.startswith(parent + "."):
                        graph[m].add(parent)
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1: on the path, 2: done

    def visit(m: str, path: list[str]) -> list[str] | None:
        state[m] = 1
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return [*path[path.index(n) :], n] if n in path else [m, n]
            if n not in state and (found := visit(n, [*path, n])):
                return found
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m, [m])):
            return found
    return None


def test_no_import_cycle_in_wmr() -> None:
    cycle = _cycle(_graph())
    assert cycle is None, " -> ".join(cycle or [])


def test_the_checker_sees_a_cycle() -> None:
    assert _cycle({"wmr.a": {"wmr.b"}, "wmr.b": {"wmr.c"}, "wmr.c": {"wmr.a"}}) == ["wmr.a", "wmr.b", "wmr.c", "wmr.a"]
