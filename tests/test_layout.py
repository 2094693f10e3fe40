"""The house's layout rules (CONTRIBUTING.md), checked on the source:

- four layers, each importing only itself and those below: ``wmr`` (the core, no I/O) <
  ``services`` < ``dashboard`` < ``cli`` (the command line, which may import everything);
- no import cycle between modules;
- the core imports no transport (zenoh, pyserial, viser);
- no class over 250 lines.

Imports inside functions count too: a deferred import is still a dependency. Imports under
``if TYPE_CHECKING:`` (for annotations only) do not run and do not count.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("wmr", "services", "dashboard", "cli")  #: lowest first
TRANSPORTS = ("zenoh", "serial", "viser")
MAX_CLASS_LINES = 250


def _modules() -> dict[str, Path]:
    mods: dict[str, Path] = {}
    for layer in LAYERS:
        for p in (ROOT / layer).rglob("*.py"):
            parts = p.relative_to(ROOT).with_suffix("").parts
            mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return mods


def _type_only(node: ast.AST) -> bool:
    """An ``if TYPE_CHECKING:`` block: its imports never run."""
    if not isinstance(node, ast.If):
        return False
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _walk(node: ast.AST) -> list[ast.AST]:
    out = [node]
    for child in ast.iter_child_nodes(node):
        if not _type_only(child):
            out += _walk(child)
    return out


def _imports(p: Path) -> list[str]:
    names: list[str] = []
    for node in _walk(ast.parse(p.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names += [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
    return names


def _graph() -> dict[str, set[str]]:
    mods = _modules()

    def known(name: str) -> str:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name

    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, p in mods.items():
        for name in _imports(p):
            target = known(name)
            if not target or target == m:
                continue
            graph[m].add(target)
            # importing a.b.c runs a/__init__.py and a/b/__init__.py first (unless m is inside them)
            pieces = target.split(".")
            for i in range(1, len(pieces)):
                parent = ".".join(pieces[:i])
                if parent in mods and not m.startswith(parent + ".") and parent != m:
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


def _upward(graph: dict[str, set[str]]) -> list[str]:
    def layer(m: str) -> int:
        return LAYERS.index(m.split(".")[0])

    return sorted(f"{m} -> {n}" for m, deps in graph.items() for n in deps if layer(n) > layer(m))


def test_no_import_runs_up_a_layer() -> None:
    up = _upward(_graph())
    assert not up, "imports from a lower layer to a higher one:\n" + "\n".join(up)


def test_no_import_cycle() -> None:
    cycle = _cycle(_graph())
    assert cycle is None, " -> ".join(cycle or [])


def test_the_core_imports_no_transport() -> None:
    bad = [
        f"{m} imports {name}"
        for m, p in _modules().items()
        if m.startswith("wmr")
        for name in _imports(p)
        if name.split(".")[0] in TRANSPORTS
    ]
    assert not bad, bad


def test_no_class_is_over_250_lines() -> None:
    big = []
    for m, p in _modules().items():
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ClassDef) and node.end_lineno is not None:
                n = node.end_lineno - node.lineno + 1
                if n > MAX_CLASS_LINES:
                    big.append(f"{m}.{node.name}: {n} lines")
    assert not big, big


def test_the_checkers_see_what_they_look_for() -> None:
    assert _cycle({"wmr.a": {"wmr.b"}, "wmr.b": {"wmr.c"}, "wmr.c": {"wmr.a"}}) == ["wmr.a", "wmr.b", "wmr.c", "wmr.a"]
    assert _upward({"wmr.a": {"services.b"}, "services.b": {"wmr.a"}}) == ["wmr.a -> services.b"]
