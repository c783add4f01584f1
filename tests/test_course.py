"""The course's scaffolding, read from the notebooks' py:percent files (no execution):

(a) each notebook's first cell states its prerequisites and its time at smoke and at lite, and
the lite minutes agree with the committed reference run's timings.json (a stale number fails);
(b) exercises are numbered `**Exercise N.k**` under an `## Exercises` heading, each numeric one
with a self-check cell right after it, and every exercise has a worked solution in
notebooks/solutions/NN_solutions.py (a jupytext pair in sync) whose cells repeat the notebook's
self-checks word for word;
(c) each notebook has one `**Check your understanding**` cell: 2-4 questions, each answered in a
folded `<details><summary>Answer</summary> ... </details>` block.

That the solutions run is tests/test_notebooks.py's (after the smoke series).
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import jupytext
import pytest

from romanflow_lite.tools import pipeline

NOTEBOOKS = sorted(pipeline.NOTEBOOKS_DIR.glob("[0-9][0-9]_*.py"))
SOLUTIONS_DIR = pipeline.NOTEBOOKS_DIR / "solutions"
REFERENCE_TIMINGS = sorted((pipeline.REPO_ROOT / "data" / "reference" / "lite").glob("*/timings.json"))

PREREQUISITES = re.compile(r"^\*\*Prerequisites:\*\* +\S", re.M)
TIME = re.compile(r"^\*\*Time:\*\* smoke .+, lite .+ on the 2-core CPU", re.M)
EXERCISE = re.compile(r"\*\*Exercise (\d+)\.(\d+)\*\*")
ANSWER_CELL = re.compile(r"^answer_(\d+)_(\d+) = None$", re.M)
DETAILS = re.compile(r"<details><summary>Answer</summary>(.*?)</details>", re.S)
CHECK_HEADER = "**Check your understanding**"


def read(path: Path):
    return jupytext.read(path, fmt="py:percent")


def markdown(nb) -> list[str]:
    return [c.source for c in nb.cells if c.cell_type == "markdown"]


def solution_pair(number: str) -> tuple[Path, Path]:
    py = SOLUTIONS_DIR / f"{number}_solutions.py"
    return py, py.with_suffix(".ipynb")


def exercises(nb) -> list[tuple[int, int]]:
    return [(int(n), int(k)) for text in markdown(nb) for n, k in EXERCISE.findall(text)]


def self_check(source: str, number: int, k: int) -> str:
    """The `if answer_N_k is not None:` block of a cell: that line and every deeper-indented one."""
    lines = source.splitlines()
    start = next((i for i, line in enumerate(lines)
                  if line.startswith(f"if answer_{number}_{k} is not None:")), None)
    if start is None:
        return ""
    block = [lines[start]]
    for line in lines[start + 1:]:
        if line.strip() and not line.startswith((" ", "\t")):
            break
        block.append(line)
    return "\n".join(block).rstrip()


def test_reference_timings_exist():
    assert REFERENCE_TIMINGS, "no data/reference/lite/*/timings.json"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_first_cell_states_prerequisites_and_time(path):
    """The time line's numbers are generated and checked by tests/test_times.py."""
    first = read(path).cells[0]
    assert first.cell_type == "markdown", f"{path.name}: the first cell should be the markdown title"
    assert PREREQUISITES.search(first.source), f"{path.name}: no '**Prerequisites:** ...' line in its first cell"
    assert TIME.search(first.source), f"{path.name}: no '**Time:** smoke ..., lite ...' line in its first cell"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_exercises_are_numbered_under_their_heading(path):
    nb, number = read(path), int(path.name[:2])
    found = exercises(nb)
    if not found:
        pytest.skip(f"{path.name} has no exercises")
    assert all(n == number for n, _ in found), f"{path.name}: exercises of another notebook: {found}"
    ks = [k for _, k in found]
    assert ks == list(range(1, len(ks) + 1)), f"{path.name}: exercises numbered {ks}, not 1, 2, ..."
    heading = [i for i, c in enumerate(nb.cells) if c.cell_type == "markdown"
               and re.search(r"^## Exercises\s*$", c.source, re.M)]
    assert len(heading) == 1, f"{path.name}: expected one '## Exercises' heading, found {len(heading)}"
    first_exercise = next(i for i, c in enumerate(nb.cells) if c.cell_type == "markdown" and EXERCISE.search(c.source))
    assert first_exercise >= heading[0], f"{path.name}: an exercise comes before '## Exercises'"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_self_checks_follow_their_exercise(path):
    nb, number = read(path), int(path.name[:2])
    if not exercises(nb):
        pytest.skip(f"{path.name} has no exercises")
    checked = []
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        for n, k in ((int(a), int(b)) for a, b in ANSWER_CELL.findall(cell.source)):
            assert n == number, f"{path.name}: answer_{n}_{k} in notebook {number}"
            before = nb.cells[i - 1]
            assert before.cell_type == "markdown" and f"**Exercise {n}.{k}**" in before.source, (
                f"{path.name}: the cell of answer_{n}_{k} should come right after Exercise {n}.{k}")
            block = self_check(cell.source, n, k)
            assert block and "assert " in block, (
                f"{path.name}: answer_{n}_{k} has no 'if answer_{n}_{k} is not None:' block with an "
                "assert")
            checked.append(k)
    assert checked, f"{path.name}: exercises, but no numeric one with a self-check cell"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_every_exercise_has_a_solution_in_sync(path):
    nb, number = read(path), path.name[:2]
    found = exercises(nb)
    py, ipynb = solution_pair(number)
    if not found:
        assert not py.exists(), f"{py.name} exists but {path.name} has no exercises"
        pytest.skip(f"{path.name} has no exercises")
    assert py.exists() and ipynb.exists(), f"{path.name} has exercises: write {py} (and `jupytext --sync` it)"
    from_py, from_ipynb = read(py), jupytext.read(ipynb)
    cells = lambda doc: [(c.cell_type, c.source.strip()) for c in doc.cells]  # noqa: E731
    assert cells(from_py) == cells(from_ipynb), f"{ipynb.name} and {py.name} differ: run `jupytext --sync {py}`"
    pipeline.check_parameters_cell(ipynb)
    params = next(c for c in from_py.cells if c.cell_type == "code").source
    for line in (r'^SCALE = "lite"', r"^SEED = 0", r'^RUN_DIR = "runs/lite"', r'^DATA_DIR = "data"'):
        assert re.search(line, params, re.M), f"{py.name}: its parameters cell lacks {line[1:]}"
    headings = [(int(n), int(k)) for text in markdown(from_py)
                for n, k in re.findall(r"^#+ Exercise (\d+)\.(\d+)\b", text, re.M)]
    assert headings == found, f"{py.name}: exercise headings {headings}, the notebook has {found}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_solutions_repeat_the_self_checks(path):
    nb = read(path)
    checks = {(int(n), int(k)): self_check(c.source, int(n), int(k)) for c in nb.cells if c.cell_type == "code"
              for n, k in ANSWER_CELL.findall(c.source)}
    if not checks:
        pytest.skip(f"{path.name} has no self-checks")
    solution = read(solution_pair(path.name[:2])[0])
    code = "\n".join(c.source for c in solution.cells if c.cell_type == "code")
    for (n, k), block in checks.items():
        assert block in code, f"solution {n}.{k} does not repeat the notebook's self-check word for word"
        before = code[: code.index(block)]
        assert re.search(rf"^\s*answer_{n}_{k} = (?!None\s*$)\S", before, re.M), (
            f"solution {n}.{k}: answer_{n}_{k} is not set before its self-check")


@pytest.mark.parametrize("path", sorted(SOLUTIONS_DIR.glob("*.ipynb")), ids=lambda p: p.stem)
def test_solutions_have_no_outputs_and_a_kernel(path):
    assert re.fullmatch(r"\d\d_solutions\.ipynb", path.name), f"{path.name}: name it NN_solutions.ipynb"
    assert any(p.name.startswith(path.name[:3]) for p in NOTEBOOKS), f"{path.name}: no notebook {path.name[:2]}"
    doc = json.loads(path.read_text())
    for i, cell in enumerate(doc["cells"]):
        assert not cell.get("outputs") and cell.get("execution_count") is None, f"{path.name} cell {i} has outputs"
    kernelspec = doc.get("metadata", {}).get("kernelspec", {})
    assert kernelspec.get("name") == "python3", f"{path.name}: no python3 kernelspec (papermill needs one)"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_check_your_understanding(path):
    cells = [text for text in markdown(read(path)) if CHECK_HEADER in text]
    assert len(cells) == 1, f"{path.name}: expected one '{CHECK_HEADER}' cell, found {len(cells)}"
    text = cells[0][cells[0].index(CHECK_HEADER) + len(CHECK_HEADER):]
    answers = list(DETAILS.finditer(text))
    assert 2 <= len(answers) <= 4, f"{path.name}: {len(answers)} folded answers, expected 2-4 questions"
    assert text.count("<details>") == len(answers), f"{path.name}: a <details> block is not closed"
    start = 0
    for m in answers:
        question, start = text[start:m.start()], m.end()
        assert "?" in question, f"{path.name}: no question before the answer {m.group(1).strip()[:40]!r}"
        assert len(m.group(1).strip()) > 20, f"{path.name}: an empty folded answer after {question.strip()[-40:]!r}"
    assert not text[start:].strip(), f"{path.name}: a question after the last folded answer"
