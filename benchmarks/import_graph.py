"""Import graph of the ``cuer_jax`` package and its cycles.

    python benchmarks/import_graph.py            # cycles among module-level imports
    python benchmarks/import_graph.py --all      # imports inside functions count too
    python benchmarks/import_graph.py --floors   # and each module's floor (see floors())

Prints each module's imports of other ``cuer_jax`` modules and every strongly connected
component with more than one module (an import circle); exit status 1 if there is one.
Imports under ``if TYPE_CHECKING:`` are left out: they never run.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent / "cuer_jax"


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path, modules: set[str], everywhere: bool) -> set[str]:
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):  # `if TYPE_CHECKING:` imports are for type checkers only
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            node.body = []
    nodes = ast.walk(tree) if everywhere else iter(tree.body)
    found = set()
    for node in nodes:
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for name in names:
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name:
                found.add(name)
    found.discard(module_name(path))
    return found


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components with more than one member."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                out.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def floors(graph: dict[str, set[str]]) -> dict[str, int]:
    """A module's floor: 1 for one that imports no other module, else one above the highest
    module it imports (a circle's members share a floor)."""
    out: dict[str, int] = {}

    def floor(v: str, seen: frozenset) -> int:
        if v not in out:
            below = [floor(w, seen | {v}) for w in graph[v] if w not in seen]
            out[v] = 1 + max(below, default=0)
        return out[v]

    for v in sorted(graph):
        floor(v, frozenset())
    return out


def main() -> int:
    everywhere = "--all" in sys.argv
    files = sorted(ROOT.rglob("*.py"))
    modules = {module_name(p) for p in files}
    # A package's own __init__ importing its submodules is not a circle through the package.
    graph = {}
    for p in files:
        name = module_name(p)
        deps = imports(p, modules, everywhere)
        graph[name] = {d for d in deps if not (p.name == "__init__.py" and
                                               d.startswith(name + "."))}
        graph[name] = {d for d in graph[name] if not name.startswith(d + ".")} \
            if p.name != "__init__.py" else graph[name]
    for name in sorted(graph):
        print(f"{name}: {', '.join(sorted(graph[name])) or '-'}")
    if "--floors" in sys.argv:
        level = floors(graph)
        print(f"\n{len(graph)} modules on {max(level.values())} floors (the top ones: "
              "what imports most)")
        for f in range(max(level.values()), 0, -1):
            print(f"  floor {f}: {', '.join(sorted(m for m, x in level.items() if x == f))}")
    found = cycles(graph)
    scope = "all imports" if everywhere else "module-level imports"
    print(f"\nimport circles ({scope}): {len(found)}")
    for group in found:
        print("  " + " <-> ".join(group))
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
