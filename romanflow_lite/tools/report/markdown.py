"""Cells and tables in the markdown the report prints."""
from __future__ import annotations

from typing import Sequence

import numpy as np


def pct(x: float, digits: int = 1) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{100 * x:.{digits}f}"


def interval(ci, scale: float = 100.0, signed: bool = False) -> str:
    lo, hi = ci
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "no interval (one seed)"
    f = "{:+.1f}" if signed else "{:.1f}"
    return f"[{f.format(scale * lo)}, {f.format(scale * hi)}]"


def md_table(header: Sequence[str], lines: Sequence[Sequence[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in line) + " |" for line in lines]
    return "\n".join(out) + "\n"
