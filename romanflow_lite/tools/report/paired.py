"""The paired comparisons behind the paper's claims (`series.CLAIMS`): differences and ratios
of success, paired by seed within one results file, beside the paper's value of each."""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from ... import series
from ...base import results as res
from ...sim.benchmarks import benchmark as _benchmark
from .markdown import interval, md_table
from .paper import paper_claim
from .load import per_seed_training
from .rows import column_names, resolve_method


def claims(run: Mapping, benchmark: str) -> list[dict]:
    """Each claim this run can test: {label, kind, file, a, b, columns: {column: seed_difference
    or seed_ratio}, paper: {column: value}}. Both rows come from the claim's own file, so they
    were evaluated on the same seeds and held-out layouts (the pairing)."""
    out = []
    for c in series.CLAIMS:
        table = run["results"].get(c.file, {}).get(benchmark, {})
        a = resolve_method(run, benchmark, c.a)
        if a not in table or c.b not in table:
            continue
        tasks = sorted({t for m in (a, c.b) for counts in table[m].values() for t in counts})
        groups = _benchmark(benchmark).groups_of(tasks)
        fn = res.seed_difference if c.kind == "difference" else res.seed_ratio
        b_runs = table[c.b]
        if series.seed_kind(c.b, per_seed_training(run)) == series.DETERMINISTIC:  # one run, met by each seed of a
            b_runs = res.one_run_as_seeds(b_runs, table[a])
        columns = {col: fn(table[a], b_runs, groups, col) for col in list(groups) + ["Mean"]}
        out.append(dict(label=c.label, kind=c.kind, file=c.file, a=a, b=c.b, columns=columns,
                        per_seed_training=per_seed_training(run),
                        paper=paper_claim(c, benchmark, tasks)))
    return out


def _cell(f: Mapping, col: str) -> str:
    d = f["columns"].get(col)
    if d is None:
        return "–"
    if f["kind"] == "difference":
        return f"{100 * d['mean']:+.1f} {interval(d['ci'], signed=True)}"
    if not d["values"]:
        return "undefined (no success of the denominator)"
    lo, hi = d["ci"]
    ci = f"[{lo:.2f}, {hi:.2f}]" if np.isfinite(lo) else "no interval (one seed)"
    return f"{d['mean']:.2f} {ci}"


def _paper_cells(f: Mapping, cols: Sequence[str]) -> list[str]:
    return [("–" if col not in f["paper"] else f"{f['paper'][col]:+.1f}" if f["kind"] == "difference"
             else f"{f['paper'][col]:.2f}") for col in cols]


def claims_table(run: Mapping, benchmark: str) -> str:
    """Markdown: one line per claim (ours: mean [95% t-interval over seeds], the number of
    seeds) and the paper's value of it on the line below; differences in percentage points."""
    found = claims(run, benchmark)
    if not found:
        return ""
    record = _benchmark(benchmark)
    cols = [c for c in (list(record.groups) if record.groups is not None else list(record.tasks))
            if any(c in f["columns"] for f in found)] + ["Mean"]
    table = "1" if record.groups is not None else "4"
    lines = []
    for f in found:
        lines.append([f"{f['label']} (ours, results/{f['file']}_results.json)"]
                     + [_cell(f, col) for col in cols] + [paired_seeds_cell(f)])
        if f["paper"]:
            lines.append([f"{f['label']} (paper, Table {table})"] + _paper_cells(f, cols) + [""])
    return md_table(["claim"] + column_names(record, cols) + ["paired seeds"], lines)


def paired_seeds_cell(found: Mapping) -> str:
    """How many seeds a claim pairs, and what a seed is on each side (series.seed_kind), e.g.
    "3: training vs training" for NF-IQL against IL (one network per seed each), "3: training vs
    sampling" where IL was trained once (runs made before per-seed training)."""
    n = len(next(iter(found["columns"].values()))["seeds"])
    kinds = [series.seed_kind(found[side], found.get("per_seed_training", True)) for side in ("a", "b")]
    return f"{n}: {kinds[0]} vs {kinds[1]}"
