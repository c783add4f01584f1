"""The success tables shaped like the paper's (Table 1 for MetaWorld, Table 4 for robosuite),
with the paper's rows beside ours, and the notes a reader of them needs."""
from __future__ import annotations

from typing import Mapping, Sequence

from ... import series
from ...sim.benchmarks import benchmark as _benchmark
from .markdown import interval, md_table, pct
from .paper import PAPER_PROTOCOL, paper_caveat, paper_rows
from .rows import absent_rows, column_names, columns_of, same_policy_as_nfiql, table_rows


def _our_line(r: Mapping, cols: Sequence[str], per_task: bool) -> list[str]:
    s = r["summary"]
    cells = []
    for c in cols:
        if c not in s:
            cells.append("–")
        elif per_task:
            spread = pct(s[c]["seed_std"]) if s[c]["seeds"] > 1 else "–"
            cells.append(f"{pct(s[c]['mean'])} ± {spread} {interval(s[c]['ci'])}")
        else:
            cells.append(f"{pct(s[c]['mean'])} {interval(s[c]['ci'])}")
    per = s["Mean"]["episodes"] // max(1, r["evaluations"])  # per (task, seed) evaluated
    return [f"{r['label']} (ours)"] + cells + [f"{s['Mean']['episodes']} ({per}/task/seed)", r["runs"]]


def _paper_lines(rows: Sequence[Mapping], benchmark: str, cols: Sequence[str], per_task: bool) -> list[list[str]]:
    table = "Table 1" if not per_task else "Table 4"
    # the paper's Mean over the tasks our rows have, so a narrowed run meets the same tasks
    tasks = [t for r in rows for ts in r["groups"].values() for t in ts]
    lines = []
    for label, pcols in paper_rows(benchmark, tasks).items():
        cells = []
        for c in cols:
            if c not in pcols:
                cells.append("–")
            else:
                m, sd = pcols[c]
                cells.append(f"{m:.1f}" if sd is None else f"{m:.0f} ± {sd:.0f}")
        episodes, seeds = ("500 (10/task)", "not stated") if not per_task else ("400/task (100/seed)", "4 training")
        lines.append([f"paper {table}: RoMAN-Flow ({label})"] + cells + [episodes, seeds])
    return lines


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
    lines = [_our_line(r, cols, per_task) for r in rows]
    if with_paper:
        lines += _paper_lines(rows, benchmark, cols, per_task)
    header = ["method"] + column_names(record, cols) + ["episodes", "runs"]
    return md_table(header, lines)


def _coverage_notes(rows: Sequence[Mapping], record) -> list[str]:
    tasks = {t for r in rows for ts in r["groups"].values() for t in ts}
    notes = []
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
    return notes


def table_notes(run: Mapping, benchmark: str) -> list[str]:
    """What a reader of `success_table` must know: rows' sources, coverage, absent rows."""
    rows = table_rows(run, benchmark)
    if not rows:
        return [f"no results for {benchmark} in this run"]
    notes = [f"{r['label']}: '{r['method']}' from results/{r['file']}_results.json (notebook {r['notebook']})"
             for r in rows]
    configs = run["summaries"].get("nfiql", {}).get("nfiql_config", {})
    alphas = sorted({c.get("hubl_alpha") for n, c in configs.items() if n.split("/")[0] == benchmark} - {None})
    if alphas and any(r["label"] == "NF-IQL" for r in rows):
        notes.append(f"NF-IQL (notebook 03) trains with HUBL alpha {', '.join(f'{a:g}' for a in alphas)} "
                     "(the benchmark record's; 0: eq. 8's plain targets)")
    same = [row.label for row in series.ROWS if same_policy_as_nfiql(run, benchmark, row)]
    if same:
        notes.append(f"{' and '.join(same)}: the NF-IQL row's own training run here, so not repeated")
    notes.append("runs: 'N training' is N networks, each trained and sampled with its own seed; "
                 "'1 training x N sampling' one network sampled with N seeds; '1 run (deterministic)' "
                 "a policy acting with its mean, evaluated once (another seed replays the same episodes)")
    notes += _coverage_notes(rows, _benchmark(benchmark))
    absent = absent_rows(run, benchmark)
    if absent:
        notes.append("not in this run: " + "; ".join(absent))
    notes.append(f"paper: {PAPER_PROTOCOL[benchmark]}. {paper_caveat(benchmark)}")
    return notes
