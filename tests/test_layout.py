"""The house by its rooms: no import circle, nothing of the product imports benchmarks/, the root of rtd_edge/
holds only what every room shares, and the torch-free rooms import no torch. Read from the source (every
import counts, those inside functions too: an import on first use still makes a circle)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# the folders and the package names they are installed as (pyproject's package-dir)
FOLDERS = {"rtd_edge": "rtd_edge", "runtime": "rtd_edge.runtime", "export": "rtd_edge.export",
           "benchmarks": "rtd_edge.benchmarks"}
SHARED_AT_THE_ROOT = {"__init__.py", "__main__.py", "errors.py"}
# What the robot installs imports no torch: the model file, files in and out, the runtime (its torch backend,
# which opens checkpoints, aside).
TORCH_FREE = ("rtd_edge.model", "rtd_edge.files", "rtd_edge.runtime")
TORCH_ALLOWED = {"rtd_edge.runtime.backends.torch"}


def modules() -> dict[str, Path]:
    found = {}
    for folder, package in FOLDERS.items():
        for path in (ROOT / folder).rglob("*.py"):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join([package, *parts])] = path
    return found


def imports(path: Path, known: dict[str, Path]) -> tuple[set[str], set[str]]:
    """(the project's modules ``path`` imports, the other top-level packages it imports)."""
    def module_of(name: str) -> str | None:
        while name and name not in known:
            name = name.rpartition(".")[0]
        return name or None

    tree = ast.parse(path.read_text())
    probes = {id(node) for guard in ast.walk(tree) if isinstance(guard, ast.Try) and _catches_import_error(guard)
              for statement in guard.body for node in ast.walk(statement)}
    ours, others = set(), set()
    for node in ast.walk(tree):
        if id(node) in probes:   # "is it installed?" (require_torch): no dependency
            continue
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            # "from rtd_edge.model import contract" imports the module rtd_edge.model.contract
            names = [f"{node.module}.{alias.name}" if f"{node.module}.{alias.name}" in known else node.module
                     for alias in node.names]
        else:
            continue
        for name in names:
            if name.startswith("rtd_edge"):
                ours.add(module_of(name))
            else:
                others.add(name.split(".")[0])
    ours.discard(None)
    return ours, others


def _catches_import_error(guard: ast.Try) -> bool:
    names = {n.id for handler in guard.handlers if handler.type is not None for n in ast.walk(handler.type)
             if isinstance(n, ast.Name)}
    return bool(names & {"ImportError", "ModuleNotFoundError"})


def graph() -> dict[str, set[str]]:
    known = modules()
    return {name: imports(path, known)[0] - {name} for name, path in known.items()}


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index, low, stack, on_stack, found, counter = {}, {}, [], set(), [], [0]

    def visit(start: str) -> None:
        work = [(start, iter(sorted(edges[start])))]
        index[start] = low[start] = counter[0]
        counter[0] += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter[0]
                    counter[0] += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(edges.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))

    for name in sorted(edges):
        if name not in index:
            visit(name)
    return found


def test_no_import_circle():
    assert circles(graph()) == []


def test_the_circle_finder_finds_one():
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_nothing_of_the_product_imports_benchmarks():
    wrong = {(name, to) for name, targets in graph().items() if not name.startswith("rtd_edge.benchmarks")
             for to in targets if to.startswith("rtd_edge.benchmarks")}
    assert wrong == set()


def test_the_root_of_the_package_holds_only_what_every_room_shares():
    assert {p.name for p in (ROOT / "rtd_edge").glob("*.py")} == SHARED_AT_THE_ROOT


def test_the_torch_free_rooms_import_no_torch():
    """Nor anything that does, through any chain of the project's imports."""
    known = modules()
    edges = graph()
    direct = {name for name, path in known.items() if "torch" in imports(path, known)[1]}
    for start in (name for name in known if name.startswith(TORCH_FREE) and name not in TORCH_ALLOWED):
        seen, todo = {start}, [[start]]
        while todo:
            chain = todo.pop()
            assert chain[-1] not in direct, " -> ".join(chain) + " -> torch"
            for nxt in edges[chain[-1]] - seen - TORCH_ALLOWED:
                seen.add(nxt)
                todo.append([*chain, nxt])
