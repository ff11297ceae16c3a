"""The layout shows the architecture: each part of blimpjax imports only the parts below it, the
onboard code no JAX, no import cycles, no private names across modules, and every module short
enough to read in one sitting. A broken rule fails naming the file and the import that breaks it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("blimpjax", "train", "eval")
JAX_FAMILY = ("jax", "jaxlib", "flax", "brax", "optax", "orbax", "chex")

# What each part of blimpjax may import of blimpjax (besides itself). The physics is the ground; the
# observation's layout and the actuation record are numpy, in the onboard part, where a robot reads them.
PARTS = {
    "blimpjax.physics": set(),
    "blimpjax.onboard": set(),
    "blimpjax.envs": {"blimpjax.physics", "blimpjax.onboard"},
    "blimpjax.control": {"blimpjax.envs", "blimpjax.physics", "blimpjax.onboard"},
    "blimpjax.integrations": {"blimpjax.envs", "blimpjax.physics", "blimpjax.onboard", "blimpjax.control"},
}


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _raw_imports(path: Path) -> list[tuple[int, str, str | None]]:
    """Every absolute import of a file (at the top or inside a function): (line, module, name or None)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name, None) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found += [(node.lineno, node.module, alias.name) for alias in node.names]
    return found


def _imports(modules: dict[str, Path]) -> dict[str, set[tuple[str, str | None, int]]]:
    """Each module's imports of the project: (module imported, name taken from it or None, line)."""
    found: dict[str, set[tuple[str, str | None, int]]] = {}
    for name, path in modules.items():
        edges = set()
        for line, module, alias in _raw_imports(path):
            full = f"{module}.{alias}" if alias else module
            if full in modules:
                edges.add((full, None, line))
            elif module in modules:
                edges.add((module, alias, line))
        found[name] = edges
    return found


def _part(module: str) -> str | None:
    return next((p for p in PARTS if module == p or module.startswith(p + ".")), None)


def _label(path: Path) -> str:
    """The path from the repository's root (a module written elsewhere: from its package's folder)."""
    if path.is_relative_to(ROOT):
        return str(path.relative_to(ROOT))
    start = max(i for i, part in enumerate(path.parts) if part in PACKAGES)
    return str(Path(*path.parts[start:]))


def import_rule_breaks(modules: dict[str, Path]) -> list[str]:
    """Every import that breaks a layout rule, as 'FILE:LINE imports MODULE (the rule)'."""
    breaks = []

    def _where(module: str, line: int) -> str:
        return f"{_label(modules[module])}:{line}"

    for module, edges in _imports(modules).items():
        part = _part(module)
        for target, _, line in sorted(edges, key=lambda e: (e[2], e[0])):
            top = target.split(".")[0]
            if module.startswith("blimpjax") and top in ("train", "eval"):
                breaks.append(f"{_where(module, line)} imports {target} (blimpjax imports nothing of {top}/)")
            elif module.startswith("train") and top == "eval":
                breaks.append(f"{_where(module, line)} imports {target} (train/ imports nothing of eval/)")
            elif part is not None and target.startswith("blimpjax"):
                other = _part(target)
                if other != part and other not in PARTS[part]:
                    allowed = ", ".join(sorted(PARTS[part])) or "nothing else of blimpjax"
                    breaks.append(f"{_where(module, line)} imports {target} ({part} may import {allowed})")
    return breaks


def jax_imports_onboard(modules: dict[str, Path]) -> list[str]:
    """Every import of the JAX family in blimpjax/onboard/, as 'FILE:LINE imports MODULE'."""
    return [
        f"{_label(path)}:{line} imports {module}"
        for name, path in modules.items()
        if _part(name) == "blimpjax.onboard"
        for line, module, _ in _raw_imports(path)
        if module.split(".")[0] in JAX_FAMILY
    ]


def test_every_part_of_blimpjax_is_a_folder_and_every_library_module_is_in_one():
    modules = _modules()
    for part in PARTS:
        assert part in modules, f"{part.replace('.', '/')}/__init__.py is missing"
    loose = [m for m in modules if m.startswith("blimpjax.") and _part(m) is None]
    assert loose == [], f"library modules outside the parts {sorted(PARTS)}: {loose}"


def test_each_part_imports_only_the_parts_below_it():
    assert import_rule_breaks(_modules()) == []


def test_the_onboard_code_imports_no_jax():
    assert jax_imports_onboard(_modules()) == []


def test_a_broken_rule_names_its_file_and_import(tmp_path):
    """The rules catch what they forbid: a physics module that imports the env, an onboard module that
    imports JAX, the library reaching into train/, train/ into eval/."""
    fake = {
        "blimpjax.physics.bad": "from blimpjax.envs.config import EnvConfig\n",
        "blimpjax.onboard.bad": "import jax.numpy as jnp\nfrom blimpjax.physics import dynamics\n",
        "blimpjax.envs.bad": "from blimpjax.control.teacher import teacher_action\n",
        "blimpjax.control.bad": "from train.common import rundir\n",
        "train.common.bad": "from eval.score import tasks\n",
    }
    modules = dict(_modules())
    for name, text in fake.items():
        path = ROOT / (name.replace(".", "/") + ".py")
        copy = tmp_path / path.relative_to(ROOT)
        copy.parent.mkdir(parents=True, exist_ok=True)
        copy.write_text(text)
        modules[name] = copy
    breaks = import_rule_breaks(modules)
    assert any(b.startswith("blimpjax/physics/bad.py:1 imports blimpjax.envs.config") for b in breaks), breaks
    assert any(b.startswith("blimpjax/onboard/bad.py:2 imports blimpjax.physics.dynamics") for b in breaks)
    assert any(b.startswith("blimpjax/envs/bad.py:1 imports blimpjax.control.teacher") for b in breaks)
    assert any(b.startswith("blimpjax/control/bad.py:1 imports train.common.rundir") for b in breaks)
    assert any(b.startswith("train/common/bad.py:1 imports eval.score.tasks") for b in breaks)
    assert jax_imports_onboard(modules) == ["blimpjax/onboard/bad.py:1 imports jax.numpy"]


def test_no_import_cycles():
    modules = _modules()
    graph = {m: {target for target, _, _ in edges if target != m} for m, edges in _imports(modules).items()}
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
        (m, t, n) for m, edges in imports.items() for t, n, _ in edges if n is not None and n.startswith("_")
    ]
    assert private == []
    hidden_modules = [
        (m, t) for m, edges in imports.items() for t, _, _ in edges if t.rsplit(".", 1)[-1].startswith("_")
    ]
    assert hidden_modules == []


@pytest.mark.parametrize("package", PACKAGES)
def test_every_module_reads_in_one_sitting(package):
    """A generous bound on any module, so that one that grows past it is split by idea."""
    long = {
        name: n
        for name, path in _modules().items()
        if name.split(".")[0] == package and (n := len(path.read_text().splitlines())) > 500
    }
    assert long == {}
