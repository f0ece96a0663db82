"""The package's folders import each other in one direction only (no import cycles)."""

import ast
from pathlib import Path

import polymimic

PACKAGE = Path(polymimic.__file__).parent


def _unit(module: str) -> str:
    """A folder of the package (``env``, ``learn``, ...) or a top-level module (``cli``)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "polymimic"


def import_graph() -> dict[str, set[str]]:
    """unit -> the units it imports, counting every import (module-level and local)."""
    graph: dict[str, set[str]] = {}
    for path in PACKAGE.rglob("*.py"):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        module = ".".join(p for p in rel.parts if p != "__init__")
        src = _unit(module)
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            for name in names:
                if name.startswith("polymimic."):
                    dst = _unit(name)
                    target = PACKAGE / dst
                    if dst != src and (target.is_dir() or target.with_suffix(".py").is_file()):
                        graph.setdefault(src, set()).add(dst)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    stack: list[str] = []

    def visit(u: str) -> list[str] | None:
        state[u] = 1
        stack.append(u)
        for v in sorted(graph.get(u, ())):
            if state.get(v) == 1:
                return stack[stack.index(v) :] + [v]
            if v not in state and (found := visit(v)):
                return found
        stack.pop()
        state[u] = 2
        return None

    for u in sorted(graph):
        if u not in state and (found := visit(u)):
            return found
    return None


def test_find_cycle_finds_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}}) is None


def test_no_import_cycle_among_the_package_folders():
    graph = import_graph()
    assert "learn" in graph and "env" in graph["learn"]  # the graph sees real imports
    assert find_cycle(graph) is None, f"import cycle: {' -> '.join(find_cycle(graph))}"


# lowest first: a unit imports only from its own layer or the layers before it
LAYERS = [
    {"errors", "utils", "configs", "rotations", "humanoid", "dataset"},
    {"motion"},
    {"sim"},
    {"env"},
    {"policy"},
    {"eval"},
    {"learn"},
    {"viz", "export", "track"},
    {"cli", "cli_train", "cli_viz", "cli_track"},
]


def test_folders_import_only_downwards():
    rank = {unit: i for i, layer in enumerate(LAYERS) for unit in layer}
    graph = import_graph()
    assert set(graph) <= set(rank), f"units without a layer: {set(graph) - set(rank)}"
    upward = [(a, b) for a, deps in graph.items() for b in deps if rank[b] > rank[a]]
    assert not upward, f"imports against the layering: {upward}"
