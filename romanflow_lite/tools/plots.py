"""Figures that several notebooks draw the same way, and the one way every figure is saved."""
from __future__ import annotations

import os
from typing import Mapping, Sequence

import numpy as np

from ..base import results as res
from ..sim.benchmarks import result_groups
from ..base.files import atomic_path

DPI = 120  # every saved figure: sharp enough to read, small enough for a course folder


def save_figure(fig, path: str | os.PathLike, dpi: int = DPI):
    """Save `fig` as PNG atomically (a crash leaves the old file or the new one, never half)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format="png")
    return path


def success_bars(ax, results: Mapping, benchmark: str, methods: Sequence[str] | None = None) -> None:
    """Grouped bars of success per difficulty group (or task) and their mean, one bar per
    method, with the Wilson / mean-of-means 95% intervals of `res.method_summary`."""
    methods = list(results[benchmark]) if methods is None else list(methods)
    groups = result_groups(results, benchmark)
    cols = list(groups) + ["Mean"]
    width = 0.8 / len(methods)
    for k, m in enumerate(methods):
        s = res.method_summary(results[benchmark][m], groups)
        means = np.array([s[c]["mean"] for c in cols])
        err = [means - np.array([s[c]["ci"][0] for c in cols]),
               np.array([s[c]["ci"][1] for c in cols]) - means]
        ax.bar(np.arange(len(cols)) + k * width, means, width, yerr=err, capsize=2, label=m)
    ax.set_xticks(np.arange(len(cols)) + 0.4 - width / 2, cols, rotation=20)
    ax.set(title=f"{benchmark}: success on held-out goals", xlabel="difficulty group / task",
           ylabel="success rate", ylim=(0, 1.05))
    ax.legend(fontsize=7)


def success_figure(results: Mapping, order: Sequence[str] | None = None, width: float = 7.0):
    """One `success_bars` panel per benchmark in `results`, methods in `order` (those present)."""
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(results), figsize=(width * len(results), 4.2), squeeze=False)
    for ax, benchmark in zip(axes[0], results):
        methods = None if order is None else [m for m in order if m in results[benchmark]]
        success_bars(ax, results, benchmark, methods)
    fig.tight_layout()
    return fig
