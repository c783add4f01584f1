"""Equation citations use the paper's own numbers (tests/paper_equations.py holds them).

(a) every citation in the repository's text files ("eq. N", "eq. N-M", "eqs. N and M",
"Eq. (N)", a LaTeX tag \\text{(N)} or \\tag{N}) names an equation of the table;
(b) each implementing function in the table cites its own number in its docstring;
(c) the text around a citation names the cited equation: citations in the package's docstrings,
comments and strings, and the tags of the notebooks' displayed equations. The keywords are
specific to their equation, so a citation one off from the meant one usually finds none of its
keywords there; a range is held to one of its ends, as a sentence on a span is loose about it.
"""
from __future__ import annotations

import ast
import importlib
import inspect
import io
import re
import subprocess
import tokenize
from pathlib import Path

import pytest

from paper_equations import EQUATIONS, STAGES

ROOT = Path(__file__).resolve().parents[1]

# "eq. 8", "Eq. 8-9", "eqs. 8 and 10", "eq. 8, 10", "Eq. (8)", "equation 8"; not a shell "-eq 0"
# nor a method ".eq(". The list continues only with a number that ends there, so "eq. 8, 3 seeds"
# reads as eq. 8.
NUM = r"\(?(\d+)\)?(?:\s*[-\u2013]\s*\(?(\d+)\)?)?"
CITATION = re.compile(
    r"(?<![-\w.])(?:eqs?\.?|equations?)\s*" + NUM
    + r"((?:\s*(?:,|and|&)\s*\(?\d+\)?(?:\s*[-\u2013]\s*\d+)?(?![\w.]|\s+[a-zA-Z]))*)",
    re.IGNORECASE)
TAG = re.compile(r"\\(?:text\{\((\d+)\)\}|tag\{(\d+)\})")
# "eq. prefix_td_target", "eq:prefix_td_target": a citation by the paper's label
LABEL_CITATION = re.compile(r"(?<![-\w.])(?:eqs?\.\s*\(?(?:eq:)?|eq:)([a-z]+_[a-z_]+)", re.IGNORECASE)


def numbers(match: re.Match) -> list[int]:
    """The equation numbers one CITATION match names, ranges expanded."""
    spans = [(match.group(1), match.group(2))]
    spans += re.findall(r"(\d+)(?:\s*[-\u2013]\s*(\d+))?", match.group(3) or "")
    out = []
    for lo, hi in spans:
        out += list(range(int(lo), int(hi or lo) + 1)) if int(hi or lo) >= int(lo) else [int(lo), int(hi)]
    return out


def citations(text: str) -> list[tuple[int, str, list[int]]]:
    """(line, cited text, numbers) of every numbered citation and LaTeX tag in `text`."""
    found = []
    for m in CITATION.finditer(text):
        found.append((text.count("\n", 0, m.start()) + 1, m.group(0), numbers(m)))
    for m in TAG.finditer(text):
        found.append((text.count("\n", 0, m.start()) + 1, m.group(0), [int(m.group(1) or m.group(2))]))
    return found


def repository_files() -> list[Path]:
    """Tracked files and untracked ones git does not ignore, that read as UTF-8 text."""
    listed = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
                            cwd=ROOT, capture_output=True, text=True, check=True).stdout
    files = []
    for name in sorted(set(filter(None, listed.split("\0")))):
        path = ROOT / name
        if not path.is_file() or path.stat().st_size > 2_000_000:
            continue
        try:
            path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        files.append(path)
    return files


FILES = repository_files()
TEXT_FILES = [p for p in FILES if p.suffix in (".py", ".md", ".ipynb", ".txt", ".toml", ".json", ".sh", "")]


# -- (a) every citation names an equation of the table ----------------------------------------

def test_the_table_holds_the_papers_21_equations():
    assert sorted(EQUATIONS) == list(range(1, 22))
    for n, eq in EQUATIONS.items():
        assert eq.description and eq.keywords and eq.implementers, n
    labels = [eq.label for eq in EQUATIONS.values() if eq.label]
    assert len(labels) == len(set(labels)) == 18
    assert EQUATIONS[8].label == "eq:prefix_td_target" and EQUATIONS[21].label == "eq:hubl_relabel"


def test_the_scanner_reads_every_form():
    text = ("eq. 8 and Eq. 10-11; eqs. 14 and 16, eq. 9, 11; Eq. (12) and equation 3; "
            "(eq. 8, 10) eq. 6, 3 seeds; $$x \\qquad\\text{(13)}$$ \\tag{2} [[ $n -eq 0 ]] w.eq(1)")
    cited = [tuple(n) for _, _, n in citations(text)]
    assert cited == [(8,), (10, 11), (14, 16), (9, 11), (12,), (3,), (8, 10), (6,), (13,), (2,)]


def test_the_scan_finds_the_citations():
    # a scanner that read nothing would pass everything below
    count = sum(len(citations(p.read_text(encoding="utf-8"))) for p in TEXT_FILES)
    assert count > 100, count


@pytest.mark.parametrize("path", TEXT_FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_citation_names_an_equation_of_the_table(path):
    text = path.read_text(encoding="utf-8")
    bad = [f"{path.relative_to(ROOT)}:{line}: {cited!r}" for line, cited, nums in citations(text)
           if any(n not in EQUATIONS for n in nums)]
    labels = {eq.label.split(":", 1)[1] for eq in EQUATIONS.values() if eq.label}
    bad += [f"{path.relative_to(ROOT)}:{text.count(chr(10), 0, m.start()) + 1}: {m.group(0)!r}"
            for m in LABEL_CITATION.finditer(text) if m.group(1) not in labels]
    assert not bad, "citations of no equation of the paper:\n" + "\n".join(bad)


# -- (b) the implementers cite their own numbers -----------------------------------------------

def resolve(dotted: str):
    parts = dotted.split(".")
    for i in range(len(parts) - 1, 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(dotted)


IMPLEMENTERS = sorted({f for eq in EQUATIONS.values() for f in eq.implementers})


@pytest.mark.parametrize("dotted", IMPLEMENTERS)
def test_an_implementer_cites_its_equations(dotted):
    doc = inspect.getdoc(resolve(dotted)) or ""
    own = {n for n, eq in EQUATIONS.items() if dotted in eq.implementers}
    cited = {n for _, _, nums in citations(doc) for n in nums}
    assert own <= cited, f"{dotted}'s docstring cites {sorted(cited)}, not its eq. {sorted(own - cited)}"
    assert cited <= set(EQUATIONS), f"{dotted} cites {sorted(cited - set(EQUATIONS))}"


# -- (c) the surrounding text names the cited equation -----------------------------------------

def squash(text: str) -> str:
    return re.sub(r"\s+", " ", text).lower()


def mentions(text: str, keyword: str) -> bool:
    """Whether squashed `text` holds `keyword` as a word of its own (a plural too; "_" parts
    an identifier's words): "weight" is in "the weights" and in "weight_summary" but not in
    "weighted NLL", which names another equation."""
    k = squash(keyword)
    head = r"(?<![a-z0-9])" if k[0].isalnum() else ""
    tail = r"(?:s|es)?(?![a-z0-9])" if k[-1].isalnum() else ""
    return re.search(head + re.escape(k) + tail, text) is not None


def names_equation(window: str, nums: list[int]) -> bool:
    """Does `window` name the cited equation? A list must name each of its equations; a range
    one of its two ends (a sentence on a span speaks of its parts loosely), a range over a whole
    stage its stage or one end."""
    text = squash(window)

    def named(n: int) -> bool:
        return n in EQUATIONS and any(mentions(text, k) for k in EQUATIONS[n].keywords)

    lo, hi = nums[0], nums[-1]
    if len(nums) > 1 and nums == list(range(lo, hi + 1)):
        return (named(lo) or named(hi)
                or any(mentions(text, k) for k in STAGES.get((lo, hi), ())))
    return all(named(n) for n in nums)


# an indented line laid out in columns (two spaces or more inside it): a row of a table
ROW = re.compile(r"^\s+\S.*?\S {2,}\S")
SENTENCE_END = re.compile(r"(?<=[.!?])\s+(?=[A-Z`(\"])")


def indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def row_span(lines: list[str], i: int) -> tuple[int, int] | None:
    """(first, last) line of the table row line i belongs to (a row and the lines below it that
    are indented deeper), or None."""
    k = i
    while not ROW.match(lines[k]):
        k -= 1
        if k < 0 or not lines[k].strip() or (not ROW.match(lines[k]) and indent(lines[k]) != indent(lines[i])):
            return None
    if k < i and indent(lines[i]) <= indent(lines[k]):
        return None
    end = k
    while (end + 1 < len(lines) and lines[end + 1].strip() and not ROW.match(lines[end + 1])
           and indent(lines[end + 1]) > indent(lines[k])):
        end += 1
    return k, end


def passage(lines: list[str], i: int) -> str:
    """What a citation on line i of a docstring or comment block speaks of: its table row, else
    the sentences of its paragraph that line i takes part in."""
    row = row_span(lines, i)
    if row:
        return "\n".join(lines[row[0]:row[1] + 1])
    lo = hi = i
    while lo > 0 and lines[lo - 1].strip() and not ROW.match(lines[lo - 1]):
        lo -= 1
    while hi + 1 < len(lines) and lines[hi + 1].strip() and not ROW.match(lines[hi + 1]):
        hi += 1
    text = " ".join(line.strip() for line in lines[lo:hi + 1])
    first = len(" ".join(line.strip() for line in lines[lo:i])) + (i > lo)
    last = first + len(lines[i].strip())
    out, start = [], 0
    for end in [m.start() for m in SENTENCE_END.finditer(text)] + [len(text)]:
        if start <= last and end >= first:
            out.append(text[start:end])
        start = end
    return " ".join(out)


def docstring_windows(tree: ast.Module, source: list[str]):
    """(docstring, its first line, window(i)) for module, class and function docstrings: the
    window of a citation on the docstring's line i is its passage, the owner's name and, for
    a function, the function's code."""
    for node in ast.walk(tree):
        if not isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        doc = ast.get_docstring(node, clean=False)
        if not doc:
            continue
        body = ""
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            body = "\n".join(source[node.body[0].end_lineno:node.end_lineno])
        name = getattr(node, "name", "")
        yield doc, node.body[0].lineno, lambda i, doc=doc, name=name, body=body: (
            name + "\n" + passage(doc.splitlines(), i) + "\n" + body)


def comment_windows(text: str, source: list[str]):
    """(comment, line, window): a comment's window is its passage in its block of comment lines
    and the code line it sits on or, on a line of its own, the next code line."""
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type != tokenize.COMMENT:
            continue
        i = tok.start[0] - 1
        lo = hi = i
        own_line = not source[i][:tok.start[1]].strip()
        while own_line and lo > 0 and source[lo - 1].lstrip().startswith("#"):
            lo -= 1
        while own_line and hi + 1 < len(source) and source[hi + 1].lstrip().startswith("#"):
            hi += 1
        block = [source[k].lstrip()[1:] if own_line else tok.string[1:] for k in range(lo, hi + 1)]
        code = source[hi + 1] if own_line and hi + 1 < len(source) else source[i][:tok.start[1]]
        yield tok.string, tok.start[0], passage(block, i - lo) + "\n" + code


def string_windows(tree: ast.Module, source: list[str]):
    """(string, line, window) of the other string literals: the window is the statement."""
    docs = {id(n.body[0].value) for n in ast.walk(tree)
            if isinstance(n, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
            and n.body and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
    for stmt in ast.walk(tree):
        if not isinstance(stmt, ast.stmt) or isinstance(stmt, (ast.FunctionDef, ast.ClassDef,
                                                               ast.AsyncFunctionDef)):
            continue
        for node in ast.walk(stmt):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
                yield node.value, node.lineno, "\n".join(source[stmt.lineno - 1:stmt.end_lineno])


def where(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else path.name


def code_misses(path: Path) -> list[str]:
    """Citations in a module's docstrings, comments and strings whose window names none of the
    cited equation's keywords."""
    text = path.read_text(encoding="utf-8")
    source = text.splitlines()
    tree = ast.parse(text)
    misses = []
    for doc, start, window in docstring_windows(tree, source):
        for i, line in enumerate(doc.splitlines()):
            for _, cited, nums in citations(line):
                if not names_equation(window(i), nums):
                    misses.append(f"{where(path)}:{start + i}: {cited!r} in {line.strip()!r}")
    for items in (comment_windows(text, source), string_windows(tree, source)):
        seen = set()
        for string, line, window in items:
            for _, cited, nums in citations(string):
                if (line, cited) not in seen and not names_equation(window, nums):
                    misses.append(f"{where(path)}:{line}: {cited!r} in {string.strip()!r}")
                seen.add((line, cited))
    return misses


def tag_misses(path: Path) -> list[str]:
    """LaTeX tags of a notebook's displayed equations whose equation names none of the tagged
    equation's keywords. An equation is the LaTeX from its $$ (or the tag before it, where one
    display holds two) to its tag."""
    text = path.read_text(encoding="utf-8")
    misses = []
    for display in re.finditer(r"\$\$(.*?)\$\$", text, re.S):
        start = 0
        body = display.group(1)
        for tag in TAG.finditer(body):
            n = int(tag.group(1) or tag.group(2))
            latex = re.sub(r"^\s*#\s?", "", body[start:tag.start()], flags=re.M)
            if n not in EQUATIONS or not names_equation(latex, [n]):
                line = text.count("\n", 0, display.start(1) + tag.start()) + 1
                misses.append(f"{where(path)}:{line}: {tag.group(0)} on {squash(latex)[:90]!r}")
            start = tag.end()
    return misses


MODULES = sorted((ROOT / "romanflow_lite").rglob("*.py"))
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.py"))


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_a_package_citation_sits_next_to_its_equation(path):
    misses = code_misses(path)
    assert not misses, "the text around these citations names another equation:\n" + "\n".join(misses)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_a_displayed_equation_is_tagged_with_its_number(path):
    misses = tag_misses(path)
    assert not misses, "these tags number another equation:\n" + "\n".join(misses)


def test_the_keyword_check_catches_a_citation_one_off(tmp_path):
    module = tmp_path / "objectives.py"
    module.write_text('"""Objectives.\n\n    prefix_targets   y_j = r + gamma V   (eq. 7)\n'
                      '    critic_loss      (Q - y)^2             (eq. 9)\n"""\n\n\n'
                      'def expectile_loss(u, tau):\n    """Eq. 10: |tau - 1[u < 0]| u^2."""\n'
                      '    return u  # the weight min(exp(beta A), clip) of eq. 13\n')
    notebook = tmp_path / "03_x.py"
    notebook.write_text("# $$\\mathcal L_V = \\mathbb E[\\rho_\\tau(u)] \\qquad\\text{(11)}\\qquad\n"
                        "#   A_t = \\bar Q - V,\\ w_t = e^{\\beta A_t} \\qquad\\text{(13)}$$\n")
    code, tags = code_misses(module), tag_misses(notebook)
    assert [m.split(":")[1] for m in code] == ["3", "9", "10"], code
    assert [m.split(":")[1] for m in tags] == ["2"], tags
