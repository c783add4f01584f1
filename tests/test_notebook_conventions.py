"""The series' conventions: jupytext pairs in sync, no committed outputs, a parameters cell first,
a kernelspec, plumbing imported from the package, and declared outputs for the runner."""
import json
import re
from pathlib import Path

import jupytext
import pytest

from romanflow_lite import series
from romanflow_lite.tools import pipeline

NOTEBOOKS = sorted(pipeline.NOTEBOOKS_DIR.glob("[0-9][0-9]_*.ipynb"))
IDS = [p.stem for p in NOTEBOOKS]


def code_cells(nb):
    return [c for c in nb.cells if c.cell_type == "code"]


def test_series_is_not_empty():
    assert NOTEBOOKS, "notebooks/ holds no NN_*.ipynb"


def test_every_py_has_an_ipynb():
    for py in pipeline.NOTEBOOKS_DIR.glob("[0-9][0-9]_*.py"):
        assert py.with_suffix(".ipynb").exists(), f"{py} has no paired .ipynb"


def test_jupytext_pairing_is_configured():
    config = (pipeline.REPO_ROOT / "jupytext.toml").read_text()
    assert re.search(r'formats\s*=\s*"ipynb,py:percent"', config)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=IDS)
def test_pair_in_sync(path):
    py = path.with_suffix(".py")
    assert py.exists(), f"{path} has no paired py:percent file {py.name}"
    assert py.read_text().lstrip().startswith("# ---"), f"{py}: no jupytext header"
    from_py = jupytext.read(py, fmt="py:percent")
    from_ipynb = jupytext.read(path)
    cells = lambda nb: [(c.cell_type, c.source.strip()) for c in nb.cells]  # noqa: E731
    assert cells(from_py) == cells(from_ipynb), (
        f"{path.name} and {py.name} differ: run `jupytext --sync {py}`")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=IDS)
def test_no_outputs_committed(path):
    doc = json.loads(path.read_text())
    for i, cell in enumerate(doc["cells"]):
        if cell["cell_type"] == "code":
            assert not cell.get("outputs"), f"{path.name} cell {i} has outputs"
            assert cell.get("execution_count") is None, f"{path.name} cell {i} has an execution count"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=IDS)
def test_parameters_cell_first(path):
    pipeline.check_parameters_cell(path)  # raises with the reason
    first = code_cells(jupytext.read(path))[0]
    assert re.search(r'^SCALE\s*=\s*"lite"', first.source, re.M), "default SCALE must be lite"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=IDS)
def test_kernelspec_named(path):
    # Without it papermill stops with "No language found" and JupyterLab asks for a kernel.
    kernelspec = jupytext.read(path).metadata.get("kernelspec", {})
    assert kernelspec.get("name") == "python3" and kernelspec.get("language") == "python"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=IDS)
def test_imports_plumbing_from_package(path):
    source = "\n".join(c.source for c in code_cells(jupytext.read(path)))
    assert re.search(r"^\s*(from romanflow_lite[\w.]* import|import romanflow_lite)", source, re.M)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=IDS)
def test_declares_outputs_and_title(path):
    assert path.stem in [nb.name for nb in series.SERIES], f"{path.name} has no entry in romanflow_lite/series.py"
    first = jupytext.read(path).cells[0]
    assert first.cell_type == "markdown" and first.source.lstrip().startswith("# "), (
        f"{path.name}: the first cell should be a markdown title")


@pytest.mark.parametrize("path", sorted(pipeline.NOTEBOOKS_DIR.glob("[0-9][0-9]_*.py")), ids=lambda p: p.stem)
def test_every_package_attribute_a_notebook_uses_exists(path):
    """`collect.dataset_tasks`, `lt.checkpoint_files`, ...: a name the package no longer has fails
    here in a second, not minutes into the notebook's smoke run."""
    import ast
    import importlib
    tree = ast.parse(path.read_text())
    modules = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("romanflow_lite"):
            for alias in node.names:
                try:
                    modules[alias.asname or alias.name] = importlib.import_module(f"{node.module}.{alias.name}")
                except ImportError:  # a function or class, not a module
                    pass
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("romanflow_lite"):
                    modules[alias.asname or alias.name] = importlib.import_module(alias.name)
    missing = [f"line {node.lineno}: {node.value.id}.{node.attr}" for node in ast.walk(tree)
               if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
               and node.value.id in modules and not hasattr(modules[node.value.id], node.attr)]
    assert modules and not missing, f"{path.name} uses names the package does not have: {missing}"
