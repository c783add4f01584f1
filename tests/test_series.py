"""The series manifest (romanflow_lite/series.py) is the one home of the notebooks' file names and
row labels: the pipeline's outputs and inputs derive from it, and no checkpoint stem or method
label is written out anywhere else in the package or the notebooks."""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from romanflow_lite import series

ROOT = Path(__file__).resolve().parents[1]
STEMS = [v for k, v in vars(series).items() if k.isupper() and isinstance(v, str) and re.fullmatch(r"\d\d_\w+", v)
         and k not in ("IL_STEMS",)]
LABELS = [series.EXPERT, series.BC, series.IL, series.FILTERED, series.GAUSSIAN_IQL, series.NF_IQL,
          series.CONTROL_ROW, series.NO_HUBL, series.ONE_STEP_Z0, series.ONE_STEP_Z0_BEFORE, series.ONE_STEP_NO_STATE,
          series.ONE_STEP_NO_PRIOR, series.ONE_STEP_NO_DENOISE, "RoMAN-Flow NF-IQL + HUBL", "One-Step, T=", "Jacobi decoder k="]
SOURCES = sorted(p for p in (ROOT / "romanflow_lite").rglob("*.py") if p.name != "series.py") \
    + sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.py"))


def literals(path: Path) -> list[tuple[int, str]]:
    """(line, text) of every string literal in `path` but docstrings (f-strings: their text parts)."""
    tree = ast.parse(path.read_text(), str(path))
    docstrings = {id(node.body[0].value) for node in ast.walk(tree)
                  if isinstance(node, (ast.Module, ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef))
                  and node.body and isinstance(node.body[0], ast.Expr)
                  and isinstance(node.body[0].value, ast.Constant)}
    return [(node.lineno, node.value) for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings]


def offending(text: str) -> list[str]:
    stems = [s for s in STEMS if re.search(rf"(?<![\w]){re.escape(s)}(?![a-z])", text)]
    return stems + [label for label in LABELS if label in text]


def test_the_scan_sees_stems_and_labels():
    assert len(STEMS) == 12 and series.NFIQL in STEMS and series.TOY_FLOW in STEMS
    assert offending("checkpoints/03_nfiql_metaworld_s0.pt") == [series.NFIQL]
    assert offending(f"row {series.NF_IQL}, beta 2") == [series.NF_IQL]
    assert offending("03_nfiql.ipynb") == [series.NFIQL]  # a notebook name is a stem too: flag and read
    assert offending("figures/03_weights.png") == []


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_checkpoint_stem_or_method_label_outside_the_manifest(path):
    found = [f"{path.relative_to(ROOT)}:{line}: {text!r} names {hits}"
             for line, text in literals(path) for hits in [offending(text)] if hits]
    assert not found, "write these through romanflow_lite/series.py:\n" + "\n".join(found)


def test_every_notebook_of_the_folder_is_in_the_manifest_and_back():
    on_disk = sorted(p.stem for p in (ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
    assert on_disk == [nb.name for nb in series.SERIES]


def test_outputs_and_inputs_derive_from_the_manifest():
    nb = series.notebook("05")
    assert nb.results_file() == "distill_results.json" and nb.results_file("summary") == "distill_summary.json"
    assert "{run_dir}/checkpoints/05_student_*.pt" in nb.declared_outputs
    assert "{run_dir}/checkpoints/03_nfiql_*.pt" in nb.declared_inputs
    assert set(series.DATASETS) <= set(nb.declared_inputs)
    assert series.maker_of(series.FILTERED_BC).number == "03" and series.maker_of("02_il").number == "02"
    assert series.checkpoint_name(series.NFIQL, "robosuite/can", 1, "_b2") == "03_nfiql_robosuite_can_s1_b2.pt"
    with pytest.raises(ValueError, match="no notebook '09'"):
        series.notebook("09")
    # every stem a notebook reads is made by an earlier notebook
    for nb in series.SERIES:
        for stem in nb.reads:
            assert series.maker_of(stem).number < nb.number, (nb.name, stem)
