"""The layout shows the architecture: no import cycles, no private names across modules, the library on its
own."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("blimpjax", "train", "eval")


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).glob("*.py")):
            name = package if path.stem == "__init__" else f"{package}.{path.stem}"
            out[name] = path
    return out


def _imports(modules: dict[str, Path]) -> dict[str, set[tuple[str, str | None]]]:
    """Every import in each module (at the top or inside a function): (module imported, name or None)."""
    found: dict[str, set[tuple[str, str | None]]] = {}
    for name, path in modules.items():
        edges: set[tuple[str, str | None]] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                edges |= {(alias.name, None) for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                for alias in node.names:
                    full = f"{node.module}.{alias.name}"
                    edges.add((full, None) if full in modules else (node.module, alias.name))
        found[name] = {(m, n) for m, n in edges if m in modules}
    return found


def test_no_import_cycles():
    modules = _modules()
    graph = {m: {target for target, _ in edges if target != m} for m, edges in _imports(modules).items()}
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    cycles = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for target in sorted(graph[node]):
            if state.get(target) == 1:
                cycles.append(path[path.index(target) :] + [target] if target in path else path + [target])
            elif target not in state:
                visit(target, path + [target])
        state[node] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert cycles == [], " ; ".join(" -> ".join(c) for c in cycles)


def test_no_private_name_is_imported_from_another_module():
    imports = _imports(_modules())
    private = [
        (m, t, n) for m, edges in imports.items() for t, n in edges if n is not None and n.startswith("_")
    ]
    assert private == []
    hidden_modules = [
        (m, t) for m, edges in imports.items() for t, _ in edges if t.rsplit(".", 1)[-1].startswith("_")
    ]
    assert [(m, t) for m, t in hidden_modules if not t.endswith("__init__")] == []


def test_the_library_imports_nothing_from_the_trainers_or_the_evaluation():
    imports = _imports(_modules())
    assert [
        (m, t)
        for m, edges in imports.items()
        if m.startswith("blimpjax")
        for t, _ in edges
        if not t.startswith("blimpjax")
    ] == []


def test_every_module_reads_in_one_sitting():
    """A generous bound on any module, so that one that grows past it is split by idea."""
    long = {name: n for name, path in _modules().items() if (n := len(path.read_text().splitlines())) > 500}
    assert long == {}


def test_arrows_point_down_eval_to_train_to_the_library():
    imports = _imports(_modules())
    assert [
        (m, t)
        for m, edges in imports.items()
        if m.startswith("train")
        for t, _ in edges
        if t.startswith("eval")
    ] == []
