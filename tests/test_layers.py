"""The package's floors, read from its own import statements (module level and inside functions):

    base/, series    files, the results schema, the series manifest: import nothing of the package
    method modules   the paper's method (flow, nfiql, ...)  base only
    sim/             simulators, datasets made from them    base, method
    run layer        run options, run folder, evaluator, policy loader
    tools/           pipeline, report, latency, widgets     anything below

and no import cycle anywhere, so each floor can be read without the ones above it.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "romanflow_lite"
RUN_LAYER = {"run_options", "run_folder", "evaluator", "policies"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports_of(path: Path) -> set[str]:
    """The package modules `path` imports (relative imports resolved)."""
    here = module_name(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("romanflow_lite")}
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            target = ".".join(base + ([node.module] if node.module else []))
            if not target.startswith("romanflow_lite"):
                continue
            for alias in node.names:  # `from . import il` names a module, `from .il import x` a name
                sub = f"{target}.{alias.name}"
                found.add(sub if _exists(sub) else target)
    return {_existing(m) for m in found} - {module_name(path)}


def _exists(module: str) -> bool:
    rel = Path(*module.split("."))
    return (PACKAGE.parent / rel.with_suffix(".py")).exists() or (PACKAGE.parent / rel / "__init__.py").exists()


def _existing(module: str) -> str:
    while not _exists(module):
        module = module.rsplit(".", 1)[0]
    return module


GRAPH = {module_name(p): imports_of(p) for p in sorted(PACKAGE.rglob("*.py"))}


def floor(module: str) -> int:
    parts = module.split(".")[1:]
    if not parts:
        return 0  # the package's __init__: sets MUJOCO_GL only
    if parts[0] in ("base", "series"):
        return 0
    if parts[0] == "sim":
        return 2
    if parts[0] == "tools":
        return 4
    return 3 if parts[0] in RUN_LAYER else 1


NAMES = {0: "base", 1: "a method module", 2: "sim", 3: "the run layer", 4: "tools"}


@pytest.mark.parametrize("module", sorted(GRAPH))
def test_a_module_imports_only_from_its_floor_or_below(module):
    up = sorted(m for m in GRAPH[module] if floor(m) > floor(module) and m != "romanflow_lite")
    assert not up, (f"{module} ({NAMES[floor(module)]}) imports from above its floor: "
                    + ", ".join(f"{m} ({NAMES[floor(m)]})" for m in up))


def test_there_is_no_import_cycle():
    seen: dict[str, int] = {}
    cycles = []

    def visit(module, stack):
        seen[module] = 1
        for dep in sorted(GRAPH.get(module, ())):
            if seen.get(dep) == 1:
                cycles.append(stack[stack.index(dep):] + [dep])
            elif dep not in seen:
                visit(dep, stack + [dep])
        seen[module] = 2

    for module in sorted(GRAPH):
        if module not in seen:
            visit(module, [module])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_the_graph_reads_real_imports():
    """The parser sees what it should, so the rules above cannot pass on an empty graph."""
    assert "romanflow_lite.base.files" in GRAPH["romanflow_lite.trainer"]
    assert "romanflow_lite.sim.benchmarks" in GRAPH["romanflow_lite.sim.collect"]
    assert floor("romanflow_lite.tools.pipeline") == 4 and floor("romanflow_lite.flow") == 1
