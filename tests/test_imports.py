"""The import graph of cmaskill/, cmaskill_sim/ and cli/: no cycles (function-local imports included), no
module importing another's private (``_x``) names, and every function-local import says why it is
local."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cmaskill", "cmaskill_sim", "cli")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


MODULES = _modules()


def _own_module(name: str) -> str | None:
    """The project module an imported name lives in (``a.b.c`` -> the longest known prefix)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str) -> list[tuple[ast.Import | ast.ImportFrom, str, list[str]]]:
    """(node, imported project module, names taken from it) for every import in ``module``."""
    path = MODULES[module]
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = _own_module(alias.name)
                if target is not None:
                    out.append((node, target, []))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative import
                package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
                package = package[: len(package) - node.level + 1]
                base = ".".join([*package, base] if base else package)
            for alias in node.names:
                submodule = _own_module(f"{base}.{alias.name}")
                if submodule == f"{base}.{alias.name}":  # `from pkg import module`
                    out.append((node, submodule, []))
                else:
                    target = _own_module(base)
                    if target is not None:
                        out.append((node, target, [alias.name]))
    return out


def import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (anywhere in the file)."""
    return {m: {t for _, t, _ in _imports(m) if t != m} for m in MODULES}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as [a, b, ..., a], or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for dep in sorted(graph.get(node, ())):
            if state.get(dep) == 1:
                return path[path.index(dep) :] + [dep]
            if dep not in state:
                found = visit(dep)
                if found:
                    return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_the_import_graph_has_no_cycle() -> None:
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_the_cycle_check_finds_a_cycle() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_module_imports_another_modules_private_names() -> None:
    bad = [
        f"{module} imports {name} from {target}"
        for module in MODULES
        for _, target, names in _imports(module)
        for name in names
        if target != module and name.startswith("_") and not name.startswith("__")
    ]
    assert bad == []


def _local_imports_without_reason(module: str) -> list[int]:
    """Lines of function-local import groups (consecutive import statements) with no comment in them or
    on the line above."""
    source = MODULES[module].read_text()
    lines = source.splitlines()
    missing = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        groups: list[list[ast.stmt]] = []
        for inner in ast.walk(node):
            for body in (getattr(inner, "body", None), getattr(inner, "orelse", None)):
                if not isinstance(body, list):
                    continue
                for stmt in body:
                    if isinstance(stmt, (ast.Import, ast.ImportFrom)):
                        if groups and groups[-1][-1] is body[body.index(stmt) - 1]:
                            groups[-1].append(stmt)
                        else:
                            groups.append([stmt])
        for group in groups:
            first, last = group[0].lineno, group[-1].end_lineno or group[-1].lineno
            if not any("#" in line for line in lines[max(0, first - 2) : last]):
                missing.append(first)
    return sorted(set(missing))


@pytest.mark.parametrize("module", sorted(MODULES))
def test_function_local_imports_say_why(module: str) -> None:
    assert _local_imports_without_reason(module) == []
