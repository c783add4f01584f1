"""The results report: the stage results files -> tables shaped like the paper's, the paired
differences behind its claims, per-notebook costs, and a run compared with the reference run.

    run = load_run("runs/lite")                 # results/*_results.json, *_summary.json, timings.json
    print(success_table(run, "metaworld"))      # the paper's Table 1 shape, the paper's rows beside
    print(success_table(run, "robosuite"))      # Table 4 shape: mean and spread over seeds
    print(claims_table(run, "metaworld"))       # NF-IQL - IL, One-Step / NF-IQL, paired by seed
    print(comparison_table(compare_reference(run, load_reference("lite"))))

Everything here is a function of the files the stages wrote (nothing is re-evaluated), so notebook
07 and the README's Results section (`python -m romanflow_lite.tools.report readme`) print the
same numbers from the same files. The statistics are those of `tools/results.py`: cells pool the
seeds' episodes with Wilson 95% intervals (the mean over groups: a normal interval), differences
are paired by seed (same held-out layouts, same sampling seed) with a Student-t interval.

The reference. `data/reference/<scale>/<benchmarks>/` holds the small JSON files of one complete
run (the results and summaries, notebook 06's latency.json, timings.json) and provenance.json
(versions, machine, commit). A scale's reference is one run, or several whose benchmarks do not
overlap (a MetaWorld run and a robosuite run, each its own folder: on 2 cores the two do not fit
one session). `python -m romanflow_lite.tools.report reference --run-dir runs/lite` copies a
finished run there, replacing the parts that share a benchmark with it, and regenerates the README
section; a test checks that the committed README says what `readme_section()` makes of the
committed files.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..config import SCALES, check_scale
from ..sim.benchmarks import BENCHMARKS, benchmark as _benchmark
from . import results as res
from .files import PROJECT_ROOT, read_json, sha256_file, write_json, write_text

# ----------------------------------------------------------------------------- what the stages write

# results/<key>_results.json (and <key>_summary.json) -> the notebook that writes it
STAGE_FILES = {"il": "02_imitation_learning", "nfiql": "03_nfiql", "hubl": "04_hubl",
               "distill": "05_distillation"}
HUBL_MAIN = "<NF-IQL + HUBL at notebook 04's main alpha>"  # resolved per benchmark from hubl_summary
# notebook 05's student sampled like its teacher (z ~ N(0, T^2 I)); its row is named after T
ONE_STEP_AT_T = "<One-Step at the teacher's sampling temperature>"


@dataclass(frozen=True)
class Row:
    """A report row: its label and where its counts live, best source first (the first file
    that has the method gives the row; later ones are fallbacks)."""

    label: str
    sources: tuple[tuple[str, str], ...]  # (stage file key, method name in that file)


# Where a stage is evaluated on every stage seed, its file is preferred: notebook 03 evaluates
# IL on all seeds (02 on the first only), notebook 04 evaluates filtered BC on all seeds.
ROWS = (
    Row("BC", (("il", "BC (Gaussian MLP)"), ("nfiql", "BC (Gaussian MLP)"))),
    Row("filtered BC", (("hubl", "filtered BC (Gaussian MLP)"), ("nfiql", "filtered BC (Gaussian MLP)"))),
    Row("Gaussian IQL", (("nfiql", "IQL (Gaussian MLP)"),)),
    Row("IL", (("nfiql", "RoMAN-Flow IL"), ("il", "RoMAN-Flow IL"))),
    Row("NF-IQL", (("nfiql", "RoMAN-Flow NF-IQL"),)),
    Row("NF-IQL + HUBL", (("hubl", HUBL_MAIN),)),
    Row("One-Step", (("distill", "RoMAN-Flow One-Step"),)),
)


@dataclass(frozen=True)
class Claim:
    """A paired comparison behind one of the paper's claims: a - b (difference) or a / b
    (ratio) of success, both rows from one results file (evaluated on the same seeds and
    layouts), and the paper rows it corresponds to (None: the paper has no such number)."""

    label: str
    file: str
    a: str
    b: str
    kind: str                      # "difference" or "ratio"
    paper: tuple[str, str] | None  # (row a, row b) of the paper's tables


CLAIMS = (
    Claim("NF-IQL - IL", "nfiql", "RoMAN-Flow NF-IQL", "RoMAN-Flow IL", "difference", ("NF-IQL", "IL")),
    Claim("NF-IQL + HUBL - IL", "hubl", HUBL_MAIN, "RoMAN-Flow IL", "difference", None),
    Claim("One-Step - NF-IQL", "distill", "RoMAN-Flow One-Step", "RoMAN-Flow NF-IQL", "difference",
          ("One-Step", "NF-IQL")),
    Claim("One-Step / NF-IQL", "distill", "RoMAN-Flow One-Step", "RoMAN-Flow NF-IQL", "ratio",
          ("One-Step", "NF-IQL")),
    # beyond the paper: how far HUBL leaves NF-IQL from filtered BC (notebook 04's question), and
    # the student sampled at its teacher's temperature instead of its default z = 0
    Claim("NF-IQL + HUBL - filtered BC", "hubl", HUBL_MAIN, "filtered BC (Gaussian MLP)", "difference", None),
    Claim("One-Step (z ~ N(0, T^2 I)) / NF-IQL", "distill", ONE_STEP_AT_T, "RoMAN-Flow NF-IQL", "ratio", None),
)

# ----------------------------------------------------------------------------- the paper's numbers

# RoMAN-Flow's rows of the paper's Table 1 (MetaWorld-MT50, success %; "Average" is the unweighted
# mean over the four difficulty groups; 10 episodes per task, 50 tasks; RGB images and a 4-dim
# state, 1.45B-parameter policies, 0.56B for One-Step, trained on LeRobot's MT50 expert data).
PAPER_TABLE1 = {
    "IL": {"Easy": 80.4, "Medium": 63.6, "Hard": 75.0, "Very Hard": 72.0, "Mean": 72.8},
    "NF-IQL": {"Easy": 80.0, "Medium": 74.5, "Hard": 90.0, "Very Hard": 80.0, "Mean": 81.1},
    "One-Step": {"Easy": 81.4, "Medium": 72.7, "Hard": 80.0, "Very Hard": 80.0, "Mean": 78.5},
}
# RoMAN-Flow's rows of the paper's Table 4 (RoboMimic MH, success %: mean and standard deviation
# over 4 training seeds, 100 rollouts per seed; two 84x84 RGB views, human multi-operator data).
PAPER_TABLE4 = {
    "IL": {"Lift": (100, 0), "Can": (97, 2), "Square": (80, 3)},
    "NF-IQL": {"Lift": (100, 0), "Can": (96, 3), "Square": (85, 3)},
    "One-Step": {"Lift": (100, 0), "Can": (95, 2), "Square": (80, 3)},
}
PAPER_PROTOCOL = {
    "metaworld": "Table 1: 10 episodes per task (500 per row), seeds not stated",
    "robosuite": "Table 4: 4 training seeds x 100 episodes per task",
}
PAPER_CAVEAT = ("The paper's numbers come from other data (LeRobot's MT50 demonstrations, RoboMimic's "
                "human multi-operator data), at another scale (0.56-1.45B parameters, GPU training) and "
                "from other observations (RGB images); ours are small state-based policies trained on "
                "this project's generated mixed-quality data. Compare directions and gaps, not levels.")


def paper_rows(benchmark: str, tasks: Sequence[str] | None = None) -> dict[str, dict[str, tuple[float, float | None]]]:
    """{row: {column: (mean %, std % or None)}} of the paper's table for `benchmark`. MetaWorld:
    Table 1 as printed (its Average as our Mean). robosuite: Table 4 under the canonical task
    names, and a Mean over `tasks` (default: all three), the unweighted mean like ours (the
    paper prints none), so that a run with fewer tasks is set against the same tasks."""
    record = _benchmark(benchmark)
    if record.groups is not None:
        return {r: {c: (v, None) for c, v in cols.items()} for r, cols in PAPER_TABLE1.items()}
    keep = set(record.tasks if tasks is None else (record.canonical(t) for t in tasks))
    out = {}
    for r, cols in PAPER_TABLE4.items():
        row = {record.canonical(t): (float(m), float(sd)) for t, (m, sd) in cols.items()}
        row["Mean"] = (float(np.mean([m for t, (m, _) in row.items() if t in keep])), None)
        out[r] = row
    return out


def paper_claim(claim: Claim, benchmark: str, tasks: Sequence[str] | None = None) -> dict[str, float]:
    """The paper's value of `claim` per column (percentage points, or a ratio)."""
    if claim.paper is None:
        return {}
    rows = paper_rows(benchmark, tasks)
    a, b = rows[claim.paper[0]], rows[claim.paper[1]]
    if claim.kind == "difference":
        return {c: a[c][0] - b[c][0] for c in a}
    return {c: a[c][0] / b[c][0] if b[c][0] > 0 else math.nan for c in a}


# ----------------------------------------------------------------------------- loading a run

def load_run(folder: str | os.PathLike) -> dict:
    """What a run folder (runs/<scale>/, or a reference folder: the same layout) holds for the
    report: {"folder", "results": {key: results}, "summaries": {key: summary}, "latency",
    "timings", "provenance", "missing": {file: notebook that writes it}}. Absent files are
    listed in "missing", never an error; a damaged one is (its path is named)."""
    folder = Path(folder)
    run = {"folder": str(folder), "results": {}, "summaries": {}, "latency": None, "timings": None,
           "provenance": None, "missing": {}}
    for key, notebook in STAGE_FILES.items():
        for kind, loader in (("results", res.load_results), ("summary", read_json)):
            path = folder / "results" / f"{key}_{kind}.json"
            if path.exists():
                run["results" if kind == "results" else "summaries"][key] = loader(path)
            else:
                run["missing"][f"results/{path.name}"] = notebook
    for name, path, notebook in (("latency", folder / "results" / "latency.json", "06"),
                                 ("timings", folder / "timings.json", "the pipeline runner"),
                                 ("provenance", folder / "provenance.json", None)):
        if path.exists():
            run[name] = read_json(path)
        elif notebook is not None:
            run["missing"][str(path.relative_to(folder))] = notebook
    return run


def missing_stages(run: Mapping) -> list[str]:
    """One line per missing stage file: which notebook to run (the report shows the rest)."""
    return [f"{file}: not found; run notebook {nb} first (same RUN_DIR and SCALE)"
            if nb.startswith("0") else f"{file}: not found (written by {nb})"
            for file, nb in run["missing"].items()]


def run_scale(run: Mapping) -> str | None:
    """The scale the run's files say they were made at (timings, else any summary)."""
    for source in [run.get("timings")] + list(run["summaries"].values()):
        if isinstance(source, Mapping) and source.get("scale"):
            return str(source["scale"])
    return None


def benchmarks_of(run: Mapping) -> list[str]:
    """The benchmarks any stage file of the run has results for, in the records' order."""
    present = {b for r in run["results"].values() for b in r}
    return [b for b in BENCHMARKS if b in present]


# ----------------------------------------------------------------------------- rows and cells

def hubl_main_method(run: Mapping, benchmark: str) -> str | None:
    """Notebook 04's row at its main alpha for `benchmark` (from hubl_summary's main_alpha)."""
    summary = run["summaries"].get("hubl")
    if not summary or "main_alpha" not in summary:
        return None
    alphas = {float(a) for name, a in summary["main_alpha"].items() if name.split("/")[0] == benchmark}
    if not alphas:
        return None
    if len(alphas) > 1:
        raise ValueError(f"hubl_summary.json: main_alpha differs between {benchmark}'s datasets "
                         f"{summary['main_alpha']}; the report has one NF-IQL + HUBL row per benchmark")
    (alpha,) = alphas
    return "RoMAN-Flow NF-IQL (no HUBL)" if alpha == 0 else f"RoMAN-Flow NF-IQL + HUBL, alpha {alpha:g}"


def _method(run: Mapping, benchmark: str, method: str) -> str | None:
    if method == ONE_STEP_AT_T:
        rows = run["results"].get("distill", {}).get(benchmark, {})
        return next((m for m in sorted(rows) if m.startswith("One-Step, T=")), None)
    return hubl_main_method(run, benchmark) if method == HUBL_MAIN else method


def find_row(run: Mapping, benchmark: str, row: Row) -> tuple[str, str] | None:
    """(file key, method) of the first source of `row` that has results for `benchmark`."""
    for key, method in row.sources:
        method = _method(run, benchmark, method)
        if method is not None and method in run["results"].get(key, {}).get(benchmark, {}):
            return key, method
    return None


def column_se(per_seed: Mapping, groups: Mapping[str, Sequence[str]], column: str, seed_std: float) -> float:
    """Standard error of one column's success rate, for comparing two independent runs: the
    larger of the binomial part (per-task Agresti-Coull variances of the seed-pooled counts,
    as in results.group_summary) and the seed-to-seed part (std over seeds / sqrt(seeds)), which
    includes training noise and, with several seeds, the binomial noise too."""
    pooled = res.pool_seeds(per_seed)

    def group_var(ts):
        return sum(res.agresti_coull_var(pooled[t]["successes"], pooled[t]["episodes"]) for t in ts) / len(ts) ** 2

    if column == "Mean":
        binomial = sum(group_var(ts) for ts in groups.values()) / len(groups) ** 2
    else:
        binomial = group_var(groups[column])
    seeds = len(res.complete_seeds(per_seed, groups, column))
    seed_part = seed_std / math.sqrt(seeds) if seeds > 1 and np.isfinite(seed_std) else 0.0
    return max(math.sqrt(binomial), seed_part)


def table_rows(run: Mapping, benchmark: str) -> list[dict]:
    """The report's rows for `benchmark` that this run has: label, file, method, notebook,
    groups, per-column summary (results.method_summary) and standard errors."""
    rows = []
    for row in ROWS:
        found = find_row(run, benchmark, row)
        if found is None:
            continue
        key, method = found
        per_seed = run["results"][key][benchmark][method]
        tasks = sorted({t for counts in per_seed.values() for t in counts})
        groups = _benchmark(benchmark).groups_of(tasks)
        summary = res.method_summary(per_seed, groups)
        rows.append(dict(label=row.label, file=key, method=method, notebook=STAGE_FILES[key], groups=groups,
                         summary=summary, evaluations=sum(len(c) for c in per_seed.values()),
                         se={c: column_se(per_seed, groups, c, summary[c]["seed_std"])
                                              for c in summary}))
    return rows


def absent_rows(run: Mapping, benchmark: str) -> list[str]:
    """Report rows this run lacks for `benchmark`, each with the notebook that makes it."""
    out = []
    for row in ROWS:
        if find_row(run, benchmark, row) is None:
            notebooks = sorted({STAGE_FILES[k] for k, _ in row.sources})
            out.append(f"{row.label} (notebook {' or '.join(notebooks)})")
    return out


def columns_of(rows: Sequence[Mapping], benchmark: str) -> list[str]:
    """Group columns in the benchmark's order (those any row has), then Mean."""
    record = _benchmark(benchmark)
    order = list(record.groups) if record.groups is not None else list(record.tasks)
    have = {g for r in rows for g in r["groups"]}
    return [g for g in order if g in have] + ["Mean"]


# ----------------------------------------------------------------------------- formatting

def pct(x: float, digits: int = 1) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{100 * x:.{digits}f}"


def _interval(ci, scale: float = 100.0, signed: bool = False) -> str:
    lo, hi = ci
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "no interval (one seed)"
    f = "{:+.1f}" if signed else "{:.1f}"
    return f"[{f.format(scale * lo)}, {f.format(scale * hi)}]"


def _md_table(header: Sequence[str], lines: Sequence[Sequence[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in line) + " |" for line in lines]
    return "\n".join(out) + "\n"


def success_table(run: Mapping, benchmark: str, with_paper: bool = True) -> str:
    """Markdown table of `benchmark`: MetaWorld shaped like the paper's Table 1 (difficulty groups
    and their unweighted mean, each "rate [Wilson 95%]" in %, episodes and seeds); robosuite
    like Table 4 ("mean ± std over seeds" per task, then the pooled rate's Wilson interval).
    The paper's rows follow ours, labelled as the paper's. Empty string: no rows in this run."""
    rows = table_rows(run, benchmark)
    if not rows:
        return ""
    record = _benchmark(benchmark)
    cols = columns_of(rows, benchmark)
    per_task = record.groups is None
    names = [record.short(c).capitalize() if per_task and c != "Mean" else c for c in cols]
    lines = []
    for r in rows:
        s = r["summary"]
        cells = []
        for c in cols:
            if c not in s:
                cells.append("–")
            elif per_task:
                spread = pct(s[c]["seed_std"]) if s[c]["seeds"] > 1 else "–"
                cells.append(f"{pct(s[c]['mean'])} ± {spread} {_interval(s[c]['ci'])}")
            else:
                cells.append(f"{pct(s[c]['mean'])} {_interval(s[c]['ci'])}")
        per = s["Mean"]["episodes"] // max(1, r["evaluations"])  # per (task, seed) evaluated
        lines.append([f"{r['label']} (ours)"] + cells + [f"{s['Mean']['episodes']} ({per}/task/seed)",
                                                        res.seeds_cell(s, [c for c in cols if c in s])])
    if with_paper:
        table = "Table 1" if not per_task else "Table 4"
        tasks = [t for r in rows for ts in r["groups"].values() for t in ts]
        for label, pcols in paper_rows(benchmark, tasks).items():
            cells = []
            for c in cols:
                if c not in pcols:
                    cells.append("–")
                else:
                    m, sd = pcols[c]
                    cells.append(f"{m:.1f}" if sd is None else f"{m:.0f} ± {sd:.0f}")
            episodes, seeds = ("500 (10/task)", "not stated") if not per_task else ("400/task (100/seed)", "4")
            lines.append([f"paper {table}: RoMAN-Flow ({label})"] + cells + [episodes, seeds])
    header = ["method"] + names + ["episodes", "seeds"]
    return _md_table(header, lines)


def table_notes(run: Mapping, benchmark: str) -> list[str]:
    """What a reader of `success_table` must know: rows' sources, coverage, absent rows."""
    rows = table_rows(run, benchmark)
    if not rows:
        return [f"no results for {benchmark} in this run"]
    record = _benchmark(benchmark)
    notes = [f"{r['label']}: '{r['method']}' from results/{r['file']}_results.json (notebook {r['notebook']})"
             for r in rows]
    configs = run["summaries"].get("nfiql", {}).get("nfiql_config", {})
    alphas = sorted({c.get("hubl_alpha") for n, c in configs.items() if n.split("/")[0] == benchmark} - {None})
    if alphas and any(r["label"] == "NF-IQL" for r in rows):
        notes.append(f"NF-IQL (notebook 03) trains with HUBL alpha {', '.join(f'{a:g}' for a in alphas)} "
                     "(the benchmark record's; 0: eq. 7's plain targets)")
    tasks = {t for r in rows for ts in r["groups"].values() for t in ts}
    if record.groups is not None:
        have = [g for g in record.groups if any(g in r["groups"] for r in rows)]
        if len(tasks) < len(record.tasks):
            notes.append(f"this run covers {len(tasks)} of {len(record.tasks)} tasks ({len(have)} of "
                         f"{len(record.groups)} groups): its Mean is over those groups only, not comparable "
                         "to the paper's Average over all four")
    elif len(tasks) < len(record.tasks):
        notes.append(f"this run has {len(tasks)} of {len(record.tasks)} tasks "
                     f"({', '.join(sorted(tasks))})")
    if len({tuple(sorted(r["groups"])) for r in rows}) > 1:
        notes.append("rows cover different task sets (a stage run on fewer tasks): compare rows column by column")
    absent = absent_rows(run, benchmark)
    if absent:
        notes.append("not in this run: " + "; ".join(absent))
    notes.append(f"paper: {PAPER_PROTOCOL[benchmark]}. {PAPER_CAVEAT}")
    return notes


# ----------------------------------------------------------------------------- paired claims

def claims(run: Mapping, benchmark: str) -> list[dict]:
    """Each claim this run can test: {label, kind, file, a, b, columns: {column: seed_difference
    or seed_ratio}, paper: {column: value}}. Both rows come from the claim's own file, so they
    were evaluated on the same seeds and held-out layouts (the pairing)."""
    out = []
    for c in CLAIMS:
        table = run["results"].get(c.file, {}).get(benchmark, {})
        a = _method(run, benchmark, c.a)
        if a not in table or c.b not in table:
            continue
        tasks = sorted({t for m in (a, c.b) for counts in table[m].values() for t in counts})
        groups = _benchmark(benchmark).groups_of(tasks)
        fn = res.seed_difference if c.kind == "difference" else res.seed_ratio
        columns = {col: fn(table[a], table[c.b], groups, col) for col in list(groups) + ["Mean"]}
        out.append(dict(label=c.label, kind=c.kind, file=c.file, a=a, b=c.b, columns=columns,
                        paper=paper_claim(c, benchmark, tasks)))
    return out


def claims_table(run: Mapping, benchmark: str) -> str:
    """Markdown: one line per claim (ours: mean [95% t-interval over seeds], the number of
    seeds) and the paper's value of it on the line below; differences in percentage points."""
    found = claims(run, benchmark)
    if not found:
        return ""
    record = _benchmark(benchmark)
    cols = [c for c in (list(record.groups) if record.groups is not None else list(record.tasks))
            if any(c in f["columns"] for f in found)] + ["Mean"]
    names = [record.short(c).capitalize() if record.groups is None and c != "Mean" else c for c in cols]
    lines = []
    for f in found:
        cells = []
        for col in cols:
            d = f["columns"].get(col)
            if d is None:
                cells.append("–")
            elif f["kind"] == "difference":
                cells.append(f"{100 * d['mean']:+.1f} {_interval(d['ci'], signed=True)}")
            elif not d["values"]:
                cells.append("undefined (no success of the denominator)")
            else:
                lo, hi = d["ci"]
                ci = f"[{lo:.2f}, {hi:.2f}]" if np.isfinite(lo) else "no interval (one seed)"
                cells.append(f"{d['mean']:.2f} {ci}")
        seeds = len(next(iter(f["columns"].values()))["seeds"])
        lines.append([f"{f['label']} (ours, results/{f['file']}_results.json)"] + cells + [str(seeds)])
        if f["paper"]:
            p = [("–" if col not in f["paper"] else f"{f['paper'][col]:+.1f}" if f["kind"] == "difference"
                  else f"{f['paper'][col]:.2f}") for col in cols]
            lines.append([f"{f['label']} (paper, Table {'1' if record.groups is not None else '4'})"] + p + [""])
    return _md_table(["claim"] + names + ["seeds"], lines)


def paper_figure(run: Mapping, benchmark: str, ax=None):
    """Our rows as bars with their 95% intervals per column, the paper's three RoMAN-Flow rows
    as black markers on the matching bars: the picture of `success_table`."""
    import matplotlib.pyplot as plt

    rows = table_rows(run, benchmark)
    record = _benchmark(benchmark)
    cols = columns_of(rows, benchmark)
    if ax is None:
        _, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(cols) * max(1, len(rows)) / 3), 4.2))
    tasks = [t for r in rows for ts in r["groups"].values() for t in ts]
    paper = paper_rows(benchmark, tasks)
    width = 0.8 / max(1, len(rows))
    x = np.arange(len(cols))
    for k, r in enumerate(rows):
        s = r["summary"]
        mean = np.array([100 * s[c]["mean"] if c in s else np.nan for c in cols])
        lo = np.array([100 * s[c]["ci"][0] if c in s else np.nan for c in cols])
        hi = np.array([100 * s[c]["ci"][1] if c in s else np.nan for c in cols])
        pos = x - 0.4 + width * (k + 0.5)
        ax.bar(pos, mean, width, yerr=[mean - lo, hi - mean], capsize=2, label=f"{r['label']} (ours)")
        if r["label"] in paper:
            p = [paper[r["label"]].get(c, (np.nan, None))[0] for c in cols]
            ax.scatter(pos, p, marker="D", color="k", s=18, zorder=3,
                       label="the paper's value (its data and scale)" if k == next(
                           i for i, q in enumerate(rows) if q["label"] in paper) else None)
    names = [record.short(c).capitalize() if record.groups is None and c != "Mean" else c for c in cols]
    ax.set_xticks(x, names)
    ax.set_ylim(0, 105)
    shape = "Table 1" if record.groups is not None else "Table 4"
    ax.set(title=f"{record.title}: success per column, ours against the paper's {shape}",
           xlabel="difficulty group" if record.groups is not None else "task", ylabel="success rate (%)")
    ax.legend(fontsize=7, ncol=2)
    return ax


# ----------------------------------------------------------------------------- costs

def timings_table(timings: Mapping | None) -> str:
    """Markdown: per notebook, its status, wall time, peak memory and torch threads as
    timings.json records them (the pipeline runner writes it), and whether the last run skipped
    it. Threads: a `--jobs` run's share ("1, beside others"), else the notebook's own setting."""
    if not timings or not timings.get("notebooks"):
        return ""
    lines = []
    for name, e in sorted(timings["notebooks"].items()):
        wall = e.get("wall_s")
        mem = e.get("peak_rss_mb")
        threads = "its TORCH_THREADS" if e.get("torch_threads") is None else f"{e['torch_threads']}, beside others"
        lines.append([name, e.get("status", "?"), "–" if wall is None else f"{wall:.0f} ({wall / 60:.1f} min)",
                      "–" if mem is None else f"{mem / 1024:.2f}", threads,
                      "yes" if e.get("skipped_last_run") else "no"])
    return _md_table(["notebook", "status", "wall time (s)", "peak memory (GB)", "torch threads",
                      "skipped in the last run"], lines)


def timings_note(timings: Mapping | None) -> str:
    if not timings:
        return "no timings.json (the pipeline runner writes it: python -m romanflow_lite.tools.pipeline)"
    v = timings.get("versions", {})
    return (f"scale {timings.get('scale')}, torch {v.get('torch', '?')} at {timings.get('torch_threads', '?')} "
            f"thread(s), {timings.get('cpu_count', '?')} CPU(s); wall time of each notebook's last run (a skipped "
            f"notebook's is its last run's; a resumed run reuses checkpoints and evaluations, so it can be far "
            f"shorter than the work behind the results)")


LATENCY_POLICIES = {"teacher_naive": "NF-IQL, naive inverse", "teacher_cached": "NF-IQL, cached inverse",
                    "student": "One-Step", "bc": "Gaussian BC"}


def latency_table(latency: Mapping | None) -> str:
    """Markdown of notebook 06's latency.json: per dataset, thread count and batch, the median
    time per action chunk with its quartiles, and the student's speed-up over the cached
    teacher; the paper's figure (its own hardware and chunk length) below."""
    if not latency or not isinstance(latency.get("datasets"), Mapping):
        return ""
    lines = []
    for name, d in latency["datasets"].items():
        cells: dict = {}
        for r in d.get("rows", []):
            cells.setdefault((r["threads"], r["batch"]), {})[r["policy"]] = r
        for (threads, batch), per in sorted(cells.items()):
            row = [name, str(threads), str(batch)]
            for p in LATENCY_POLICIES:
                r = per.get(p)
                row.append("–" if r is None else f"{r['median_ms']:.1f} [{r['q1_ms']:.1f}, {r['q3_ms']:.1f}]")
            if "student" in per and "teacher_cached" in per:
                row.append(f"{per['teacher_cached']['median_ms'] / per['student']['median_ms']:.2f}x")
            else:
                row.append("–")
            lines.append(row)
    if not lines:
        return ""
    table = _md_table(["dataset", "threads", "batch"] + [f"{v} (ms per chunk)" for v in LATENCY_POLICIES.values()]
                      + ["One-Step over cached"], lines)
    paper = latency.get("paper")
    if isinstance(paper, Mapping) and {"teacher_ms", "student_ms"} <= set(paper):
        table += (f"\nThe paper: {paper['teacher_ms']} ms -> {paper['student_ms']} ms per chunk "
                  f"({paper.get('speedup', paper['teacher_ms'] / paper['student_ms'])}x) on "
                  f"{paper.get('benchmark', '?')}, H={paper.get('H', '?')}, hardware {paper.get('hardware', '?')}.\n")
    return table


# ----------------------------------------------------------------------------- run against reference

def compare_runs(run: Mapping, reference: Mapping) -> dict:
    """Every table cell both runs have, ours against the reference: the difference and its 95%
    half-width 1.96 sqrt(se_ours^2 + se_ref^2) (two independent runs; se from `column_se`),
    flagged "outside" when the difference exceeds it. With many cells about 1 in 20 is flagged
    by chance alone. Only benchmarks both runs have are compared; runs of different scales are
    not compared at all (a note says so)."""
    out = {"rows": [], "notes": [], "scale": run_scale(run), "reference_scale": run_scale(reference)}
    if out["scale"] != out["reference_scale"]:
        out["notes"].append(f"not compared: this run is at scale {out['scale']}, the reference at "
                            f"{out['reference_scale']}")
        return out
    both = set(benchmarks_of(run)) & set(benchmarks_of(reference))
    for benchmark in BENCHMARKS:
        if benchmark not in both:
            continue
        ours = {r["label"]: r for r in table_rows(run, benchmark)}
        ref = {r["label"]: r for r in table_rows(reference, benchmark)}
        for label in [r.label for r in ROWS]:
            if label not in ours or label not in ref:
                if (label in ours) != (label in ref):
                    out["notes"].append(f"{benchmark} {label}: only in {'this run' if label in ours else 'the reference'}")
                continue
            a, b = ours[label], ref[label]
            for col in [c for c in b["summary"] if c in a["summary"]]:
                d = a["summary"][col]["mean"] - b["summary"][col]["mean"]
                half = res.Z95 * math.hypot(a["se"][col], b["se"][col])
                out["rows"].append(dict(benchmark=benchmark, row=label, column=col,
                                        ours=a["summary"][col]["mean"], reference=b["summary"][col]["mean"],
                                        difference=d, half_width=half, outside=abs(d) > half,
                                        same_tasks=a["groups"].get(col) == b["groups"].get(col)
                                        if col != "Mean" else a["groups"] == b["groups"]))
    return out


def compare_reference(run: Mapping, parts: Sequence[Mapping]) -> dict:
    """`compare_runs` against each part of a scale's reference (`load_reference`), in one
    comparison; a benchmark that only the run, or only the reference, has gets one note."""
    out = {"rows": [], "notes": [], "scale": run_scale(run),
           "reference_scale": run_scale(parts[0]) if parts else None}
    for part in parts:
        one = compare_runs(run, part)
        out["rows"] += one["rows"]
        out["notes"] += one["notes"]
    held = [b for part in parts for b in benchmarks_of(part)]
    ours = benchmarks_of(run)
    out["notes"] += [f"{b}: not in the reference" for b in ours if b not in held]
    out["notes"] += [f"{b}: in the reference, not in this run" for b in held if b not in ours]
    return out


def comparison_table(comparison: Mapping, only_flagged: bool = False) -> str:
    """Markdown of `compare_runs`: success in %, difference in points with its 95% half-width."""
    rows = [r for r in comparison["rows"] if r["outside"] or not only_flagged]
    if not rows:
        return ""
    lines = [[r["benchmark"], r["row"], r["column"], pct(r["ours"]), pct(r["reference"]),
              f"{100 * r['difference']:+.1f} ± {100 * r['half_width']:.1f}",
              ("**outside**" if r["outside"] else "within") + ("" if r["same_tasks"] else " (other tasks)")]
             for r in rows]
    return _md_table(["benchmark", "row", "column", "this run (%)", "reference (%)",
                      "difference (points, 95%)", "flag"], lines)


# ----------------------------------------------------------------------------- the reference run

REFERENCE_ROOT = PROJECT_ROOT / "data" / "reference"
README = PROJECT_ROOT / "README.md"
BEGIN = "<!-- results:begin (generated by `python -m romanflow_lite.tools.report readme`; do not edit) -->"
END = "<!-- results:end -->"
REFERENCE_GLOBS = ("results/*_results.json", "results/*_summary.json", "results/latency.json", "timings.json")


def reference_dir(scale: str, root: str | os.PathLike = REFERENCE_ROOT) -> Path:
    """The folder of a scale's reference: one subfolder per part (`reference_parts`)."""
    return Path(root) / check_scale(scale)


def part_name(benchmarks: Sequence[str]) -> str:
    """A reference part's folder name: the benchmarks its run has results for."""
    return "-".join(benchmarks)


def reference_parts(scale: str, root: str | os.PathLike = REFERENCE_ROOT) -> list[Path]:
    """The runs a scale's reference is made of: its subfolders holding provenance.json, by name."""
    folder = reference_dir(scale, root)
    return sorted(p.parent for p in folder.glob("*/provenance.json")) if folder.is_dir() else []


def load_reference(scale: str, root: str | os.PathLike = REFERENCE_ROOT) -> list[dict]:
    """`load_run` of each part of a scale's reference ([] if none is committed)."""
    return [load_run(p) for p in reference_parts(scale, root)]


def machine() -> dict:
    """The machine a reference run is copied on (the run's own versions come from timings.json)."""
    info = {"platform": platform.platform(), "machine": platform.machine(), "python": platform.python_version(),
            "cpu_count": os.cpu_count()}
    try:
        model = re.search(r"^model name\s*:\s*(.+)$", Path("/proc/cpuinfo").read_text(), re.M)
        if model:
            info["cpu"] = model.group(1).strip()
    except OSError:
        pass
    try:
        info["memory_gb"] = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2 ** 30, 1)
    except (ValueError, OSError, AttributeError):
        pass
    return info


def git_state(repo: Path = PROJECT_ROOT) -> dict:
    """The commit the project is at, and whether tracked files differ from it (None: no git)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=repo,
                               capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "modified": None}
    return {"commit": head.stdout.strip(), "modified": bool(dirty.stdout.strip())}


def check_complete(run_dir: Path, timings: Mapping, notebooks: Sequence[str]) -> None:
    """A reference is one complete run: every notebook of the series finished ok in it."""
    entries = timings.get("notebooks", {})
    bad = [f"{n} ({entries[n].get('status', '?')})" if n in entries else f"{n} (never ran)"
           for n in notebooks if entries.get(n, {}).get("status") != "ok"]
    if bad:
        raise ValueError(f"{run_dir}/timings.json: not a complete run; not ok: {', '.join(bad)}. "
                         "Finish it (./run.sh pipeline resumes) before making it the reference")


def save_reference(run_dir: str | os.PathLike, root: str | os.PathLike = REFERENCE_ROOT,
                   notebooks: Sequence[str] | None = None) -> Path:
    """Copy the small JSON files of a finished run into root/<scale>/<its benchmarks>/, removing
    the parts of the scale's reference that share a benchmark with it, with provenance.json:
    the versions timings.json recorded, this machine, the commit, and the sha256 of every
    copied file. `notebooks`: the series that must all be ok (default: every notebook in
    notebooks/). Returns the part's folder."""
    from .pipeline import discover

    run_dir = Path(run_dir)
    timings_path = run_dir / "timings.json"
    if not timings_path.exists():
        raise FileNotFoundError(f"{timings_path}: not found; is {run_dir} a pipeline run folder?")
    timings = read_json(timings_path)
    scale = check_scale(str(timings.get("scale")))
    if scale == "smoke" and Path(root).resolve() == REFERENCE_ROOT.resolve():
        raise ValueError(f"{run_dir}: a smoke run only tests code paths; its numbers are no reference")
    check_complete(run_dir, timings, [nb.name for nb in discover()] if notebooks is None else notebooks)
    loaded = load_run(run_dir)
    for key, summary in loaded["summaries"].items():
        if summary.get("scale") not in (None, scale):
            raise ValueError(f"{run_dir}/results/{key}_summary.json: scale {summary.get('scale')}, but "
                             f"timings.json says {scale}")
    benchmarks = benchmarks_of(loaded)
    if not benchmarks:
        raise ValueError(f"{run_dir}/results: no stage results for any benchmark; nothing to make a reference of")
    files = sorted({p for pattern in REFERENCE_GLOBS for p in run_dir.glob(pattern)})
    git = git_state()  # before the copy: replacing a tracked reference is no local change of the code
    target = reference_dir(scale, root) / part_name(benchmarks)
    for old in reference_parts(scale, root) + [target]:
        # a benchmark's reference is one run: a part sharing a benchmark with this run goes,
        # with everything in it
        if old.exists() and (old == target or set(benchmarks) & set(benchmarks_of(load_run(old)))):
            shutil.rmtree(old)
    copied = {}
    for src in files:
        rel = src.relative_to(run_dir)
        dest = target / rel
        write_text(dest, src.read_text())
        copied[str(rel)] = sha256_file(dest)
    write_json(target / "provenance.json", {
        "scale": scale, "benchmarks": benchmarks, "copied": time.strftime("%Y-%m-%d"), "run_dir": run_dir.name,
        "versions": timings.get("versions", {}), "torch_threads": timings.get("torch_threads"),
        "run_cpu_count": timings.get("cpu_count"), "machine": machine(), "git": git,
        "run_options": run_options(run_dir), "files": copied})
    return target


def run_options(run_dir: Path) -> dict:
    """The pipeline's --option values each notebook last ran with (from its stamp), so that a
    narrowed run (one benchmark, fewer seeds) says so wherever its numbers are shown."""
    found = {}
    for stamp in sorted((Path(run_dir) / "notebooks").glob("*.done.json")):
        options = read_json(stamp).get("options") or {}
        if options:
            found[stamp.name[: -len(".done.json")]] = options
    return found


def options_line(p: Mapping) -> str:
    """'A narrowed run ...' for a reference made by a narrowed run; '' for a run of the presets.
    Notebooks resumed with other options (more seeds for the stages that take them) are named
    beside their options."""
    by_options: dict[str, list[str]] = {}
    for notebook, options in sorted((p.get("run_options") or {}).items()):
        by_options.setdefault(json.dumps(options, sort_keys=True), []).append(notebook[:2])
    if not by_options:
        return ""

    def text(options: str) -> str:
        return ", ".join(f"{k}={json.dumps(v)}" for k, v in sorted(json.loads(options).items()))

    if len(by_options) == 1:
        (options,) = by_options
        said = text(options)
    else:
        said = "; ".join(f"notebooks {', '.join(nbs)}: {text(o)}"
                         for o, nbs in sorted(by_options.items(), key=lambda kv: kv[1]))
    return (f" **A narrowed run** (pipeline `--option` {said}): only those benchmarks and stage seeds, "
            "not the scale's full preset. A notebook's options are those of its last invocation; its "
            "results file also keeps the rows its earlier invocations in the same run folder wrote.")


def reference_scales(root: str | os.PathLike = REFERENCE_ROOT) -> list[str]:
    """Scales with a committed reference (at least one part), in SCALES order."""
    return [s for s in SCALES if reference_parts(s, root)]


def empty_section() -> str:
    return ("No reference run committed yet: run the lite pipeline (`./run.sh pipeline`, several hours on "
            "a 2-core CPU), then `python -m romanflow_lite.tools.report reference --run-dir runs/lite` "
            "(copies its results, summaries and timings to `data/reference/lite/<benchmarks>/` and regenerates "
            "this section), and commit `data/reference/lite/` with `README.md`. Until then every number in this "
            "project comes from your own run: notebook 07 (`runs/<scale>/tables/07_report.md`).\n")


def provenance_line(p: Mapping) -> str:
    m, v, g = p.get("machine", {}), p.get("versions", {}), p.get("git", {})
    commit = (g.get("commit") or "unknown")[:12] + (" (with local changes)" if g.get("modified") else "")
    return (f"Copied {p.get('copied')} from `{p.get('run_dir')}` at commit {commit}; "
            f"{m.get('cpu', m.get('machine', '?'))}, {m.get('cpu_count', '?')} CPUs, {m.get('memory_gb', '?')} GB; "
            f"torch {v.get('torch', '?')} at {p.get('torch_threads', '?')} thread(s), python {v.get('python', '?')}, "
            f"mujoco {v.get('mujoco', '?')}, metaworld {v.get('metaworld', '?')}, robosuite {v.get('robosuite', '?')}.")


def run_report(run: Mapping, heading: str = "###") -> str:
    """The markdown report of one run: tables with the paper's rows, notes, claims, costs."""
    parts = []
    for benchmark in benchmarks_of(run):
        record = _benchmark(benchmark)
        table = success_table(run, benchmark)
        shape = "Table 1" if record.groups is not None else "Table 4"
        parts.append(f"{heading} {record.title}, shaped like the paper's {shape} (success %)\n\n{table}")
        parts.append("".join(f"- {n}\n" for n in table_notes(run, benchmark)))
        ct = claims_table(run, benchmark)
        if ct:
            parts.append(f"Paired by seed (same held-out layouts and sampling seeds), mean over seeds with a "
                         f"Student-t 95% interval; differences in percentage points:\n\n{ct}")
    lt = latency_table(run.get("latency"))
    if lt:
        parts.append(f"{heading} Time per action chunk (notebook 06; median [quartiles] of repeated calls)\n\n{lt}")
    missing = missing_stages(run)
    if missing:
        parts.append("Missing:\n\n" + "".join(f"- {m}\n" for m in missing))
    tt = timings_table(run.get("timings"))
    if tt:
        parts.append(f"{heading} Cost per notebook ({timings_note(run.get('timings'))})\n\n{tt}")
    return "\n".join(parts)


def readme_section(root: str | os.PathLike = REFERENCE_ROOT) -> str:
    """The README's Results section (between its markers), made from the committed reference."""
    scales = reference_scales(root)
    if not scales:
        return empty_section()
    parts = []
    for scale in scales:
        folders = reference_parts(scale, root)
        if len(folders) > 1:
            parts.append(f"The `{scale}` reference is {len(folders)} runs, one per benchmark "
                         f"({', '.join(f'`{f.name}`' for f in folders)}): each ran on its own.\n")
        for folder in folders:
            run = load_run(folder)
            titles = ", ".join(_benchmark(b).title for b in benchmarks_of(run))
            parts.append(f"### The `{scale}` reference run: {titles}\n\n{provenance_line(run['provenance'])}"
                         f"{options_line(run['provenance'])} "
                         f"Files: `data/reference/{scale}/{folder.name}/`.\n\n" + run_report(run, heading="####"))
    return "\n".join(parts)


def replace_section(text: str, section: str) -> str:
    """`text` with what lies between the markers replaced by `section`."""
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        raise ValueError(f"README: expected one '{BEGIN}' line before one '{END}' line")
    head, rest = text.split(BEGIN)
    _, tail = rest.split(END)
    return f"{head}{BEGIN}\n{section.rstrip()}\n{END}{tail}"


def update_readme(readme: str | os.PathLike = README, root: str | os.PathLike = REFERENCE_ROOT,
                  check: bool = False) -> bool:
    """Regenerate the README's Results section; True if it changed (check: only report it)."""
    readme = Path(readme)
    text = readme.read_text()
    new = replace_section(text, readme_section(root))
    if new != text and not check:
        write_text(readme, new)
    return new != text


# ----------------------------------------------------------------------------- command line

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m romanflow_lite.tools.report",
                                 description="Results report, reference run and README section.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("reference", help="copy a finished run's results into data/reference/<scale>/<benchmarks>/, "
                                         "then regenerate the README's Results section")
    r.add_argument("--run-dir", required=True)
    r.add_argument("--root", default=str(REFERENCE_ROOT))
    r.add_argument("--readme", default=str(README))
    m = sub.add_parser("readme", help="regenerate the README's Results section from data/reference/")
    m.add_argument("--check", action="store_true", help="exit 1 if the README is not up to date")
    m.add_argument("--root", default=str(REFERENCE_ROOT))
    m.add_argument("--readme", default=str(README))
    t = sub.add_parser("tables", help="print a run's report")
    t.add_argument("--run-dir", required=True)
    c = sub.add_parser("compare", help="a run's cells against the reference of its scale")
    c.add_argument("--run-dir", required=True)
    c.add_argument("--root", default=str(REFERENCE_ROOT))
    args = ap.parse_args(argv)
    try:
        if args.cmd == "reference":
            folder = save_reference(args.run_dir, args.root)
            update_readme(args.readme, args.root)
            print(f"reference: {folder}; {args.readme} regenerated. Commit both.")
        elif args.cmd == "readme":
            changed = update_readme(args.readme, args.root, check=args.check)
            if args.check and changed:
                print(f"{args.readme}: the Results section is stale; run python -m romanflow_lite.tools.report readme")
                return 1
            print(f"{args.readme}: {'regenerated' if changed else 'up to date'}")
        elif args.cmd == "tables":
            print(run_report(load_run(args.run_dir)))
        else:
            run = load_run(args.run_dir)
            scale = run_scale(run)
            if scale is None or scale not in reference_scales(args.root):
                print(f"no reference run for scale {scale} under {args.root}")
                return 1
            comparison = compare_reference(run, load_reference(scale, args.root))
            print(comparison_table(comparison) or "no cells in common")
            print("".join(f"- {n}\n" for n in comparison["notes"]), end="")
            flagged = sum(r["outside"] for r in comparison["rows"])
            print(f"{flagged} of {len(comparison['rows'])} cells outside their 95% interval")
    except (OSError, ValueError, KeyError) as e:
        print(f"report: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
