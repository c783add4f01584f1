"""The picture of a success table: our rows as bars with their intervals, the paper's as markers."""
from __future__ import annotations

from typing import Mapping

import numpy as np

from ...sim.benchmarks import benchmark as _benchmark
from .paper import paper_rows
from .rows import column_names, columns_of, table_rows


def paper_figure(run: Mapping, benchmark: str, ax=None):
    """Our rows as bars with their 95% intervals per column, the paper's three RoMAN-Flow rows
    as black markers on the matching bars: the picture of `success_table`."""
    import matplotlib.pyplot as plt  # only a figure needs matplotlib, not the tables or the CLI

    rows = table_rows(run, benchmark)
    record = _benchmark(benchmark)
    cols = columns_of(rows, benchmark)
    if ax is None:
        _, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(cols) * max(1, len(rows)) / 3), 4.2))
    tasks = [t for r in rows for ts in r["groups"].values() for t in ts]
    paper = paper_rows(benchmark, tasks)
    width = 0.8 / max(1, len(rows))
    x = np.arange(len(cols))
    first_marked = next((i for i, q in enumerate(rows) if q["label"] in paper), None)  # one legend entry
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
                       label="the paper's value (its data and scale)" if k == first_marked else None)
    ax.set_xticks(x, column_names(record, cols))
    ax.set_ylim(0, 105)
    shape = "Table 1" if record.groups is not None else "Table 4"
    ax.set(title=f"{record.title}: success per column, ours against the paper's {shape}",
           xlabel="difficulty group" if record.groups is not None else "task", ylabel="success rate (%)")
    ax.legend(fontsize=7, ncol=2)
    return ax
