"""The report's rows of one run: each of `series.ROWS` found in its best source file, the
placeholder rows (notebook 04's main alpha, notebook 05's student at its teacher's temperature)
resolved to the method they stand for (and the student's z = 0 row under its older label), and per-column summaries with standard errors."""
from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

from ... import series
from ...base import results as res
from ...sim.benchmarks import benchmark as _benchmark
from .load import STAGE_FILES, per_seed_training

# notebook 05 names its temperature row after T, so the row is found by the label's fixed part
_ONE_STEP_AT_PREFIX = series.one_step_at(0)[: -len("0")]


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
    return series.hubl_row(alpha)


def resolve_method(run: Mapping, benchmark: str, method: str) -> str | None:
    """The method label a row or claim names in this run: itself, or what a placeholder stands
    for (None: the run has nothing for it)."""
    if method == series.ONE_STEP:
        rows = run["results"].get("distill", {}).get(benchmark, {})
        t = run["summaries"].get("distill", {}).get("temperature")
        if t is not None and series.one_step_at(t) in rows:  # the temperature notebook 05 sampled at
            return series.one_step_at(t)
        return next((m for m in sorted(rows) if m.startswith(_ONE_STEP_AT_PREFIX)), None)
    if method == series.ONE_STEP_Z0:
        rows = run["results"].get("distill", {}).get(benchmark, {})
        return method if method in rows or series.ONE_STEP_Z0_BEFORE not in rows else series.ONE_STEP_Z0_BEFORE
    return hubl_main_method(run, benchmark) if method == series.HUBL_MAIN else method


def find_row(run: Mapping, benchmark: str, row: series.Row) -> tuple[str, str] | None:
    """(file key, method) of the first source of `row` that has results for `benchmark`."""
    for key, method in row.sources:
        method = resolve_method(run, benchmark, method)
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


def nfiql_alpha(run: Mapping, benchmark: str) -> float | None:
    """The HUBL strength of notebook 03's NF-IQL run on `benchmark`, as its summary records it."""
    configs = run["summaries"].get("nfiql", {}).get("nfiql_config", {})
    alphas = {float(c.get("hubl_alpha", 0.0)) for name, c in configs.items() if name.split("/")[0] == benchmark}
    return alphas.pop() if len(alphas) == 1 else None


def same_policy_as_nfiql(run: Mapping, benchmark: str, row: series.Row) -> bool:
    """Notebook 04's no-HUBL row where 03's NF-IQL has alpha 0, or its main-alpha row where that
    is 03's alpha: the same training run as the NF-IQL row, shown once."""
    alpha = nfiql_alpha(run, benchmark)
    if alpha is None or row.hubl is None:
        return False
    return alpha == 0 if row.hubl == "none" else hubl_main_method(run, benchmark) == series.hubl_row(alpha)


def runs_of(label: str, per_seed: Mapping, per_seed_training: bool = True) -> Mapping:
    """The seeds a row counts: all of them, or the first one of a deterministic policy (every
    seed replays the same episodes, so pooling them would count one run several times)."""
    if series.seed_kind(label, per_seed_training) == series.DETERMINISTIC and len(per_seed) > 1:
        first = min(per_seed, key=int)
        return {first: per_seed[first]}
    return per_seed


def table_rows(run: Mapping, benchmark: str) -> list[dict]:
    """The report's rows for `benchmark` that this run has: label, file, method, notebook,
    groups, per-column summary (results.method_summary), standard errors and what its seeds
    count (`runs`: series.runs_cell)."""
    rows = []
    for row in series.ROWS:
        found = find_row(run, benchmark, row)
        if found is None or same_policy_as_nfiql(run, benchmark, row):
            continue
        key, method = found
        per_seed = runs_of(method, run["results"][key][benchmark][method], per_seed_training(run))
        tasks = sorted({t for counts in per_seed.values() for t in counts})
        groups = _benchmark(benchmark).groups_of(tasks)
        summary = res.method_summary(per_seed, groups)
        runs = series.runs_cell(method, res.seeds_cell(summary, list(groups) + ["Mean"]), per_seed_training(run))
        rows.append(dict(label=row.label, file=key, method=method, notebook=STAGE_FILES[key], groups=groups,
                         summary=summary, evaluations=sum(len(c) for c in per_seed.values()), runs=runs,
                         se={c: column_se(per_seed, groups, c, summary[c]["seed_std"]) for c in summary}))
    return rows


def absent_rows(run: Mapping, benchmark: str) -> list[str]:
    """Report rows this run lacks for `benchmark`, each with the notebook that makes it."""
    out = []
    for row in series.ROWS:
        if find_row(run, benchmark, row) is None and not same_policy_as_nfiql(run, benchmark, row):
            notebooks = sorted({STAGE_FILES[k] for k, _ in row.sources})
            out.append(f"{row.label} (notebook {' or '.join(notebooks)})")
    return out


def columns_of(rows: Sequence[Mapping], benchmark: str) -> list[str]:
    """Group columns in the benchmark's order (those any row has), then Mean."""
    record = _benchmark(benchmark)
    order = list(record.groups) if record.groups is not None else list(record.tasks)
    have = {g for r in rows for g in r["groups"]}
    return [g for g in order if g in have] + ["Mean"]


def column_names(record, cols: Sequence[str]) -> list[str]:
    """Column headings: robosuite's tasks by their short names, MetaWorld's groups as they are."""
    return [record.short(c).capitalize() if record.groups is None and c != "Mean" else c for c in cols]
