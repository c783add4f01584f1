"""A run against the reference run of its scale, cell by cell: the difference of success and
whether it lies outside the 95% interval two independent runs would give."""
from __future__ import annotations

import math
from typing import Mapping, Sequence

from ... import series
from ...base import results as res
from ...sim.benchmarks import BENCHMARKS
from .load import benchmarks_of, run_scale
from .markdown import md_table, pct
from .rows import table_rows


def _cells(benchmark: str, label: str, a: Mapping, b: Mapping) -> list[dict]:
    out = []
    for col in [c for c in b["summary"] if c in a["summary"]]:
        d = a["summary"][col]["mean"] - b["summary"][col]["mean"]
        half = res.Z95 * math.hypot(a["se"][col], b["se"][col])
        out.append(dict(benchmark=benchmark, row=label, column=col,
                        ours=a["summary"][col]["mean"], reference=b["summary"][col]["mean"],
                        difference=d, half_width=half, outside=abs(d) > half,
                        same_tasks=a["groups"].get(col) == b["groups"].get(col)
                        if col != "Mean" else a["groups"] == b["groups"]))
    return out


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
        for label in [r.label for r in series.ROWS]:
            if label not in ours or label not in ref:
                if (label in ours) != (label in ref):
                    out["notes"].append(f"{benchmark} {label}: only in {'this run' if label in ours else 'the reference'}")
                continue
            out["rows"] += _cells(benchmark, label, ours[label], ref[label])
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
    return md_table(["benchmark", "row", "column", "this run (%)", "reference (%)",
                     "difference (points, 95%)", "flag"], lines)
