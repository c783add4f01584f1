"""The paper's numbers the report sets ours beside: RoMAN-Flow's rows of Table 1 (MetaWorld-MT50)
and Table 4 (RoboMimic MH), each table's evaluation protocol, and what separates its setting from
this project's."""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ...series import Claim
from ...sim.benchmarks import benchmark as _benchmark

# RoMAN-Flow's rows of the paper's Table 1 (MetaWorld-MT50, success %; "Average" is the unweighted
# mean over the four difficulty groups; 10 episodes per task, 50 tasks; the setting: PAPER_SETTING).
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
# What the paper's policies of each table saw and how large they were (its appendix, "Implementation
# details" and the datasets' paragraphs); the paper does not state the hardware it trained on.
PAPER_SETTING = {
    "metaworld": ("LeRobot's MT50 expert demonstrations (2,500 trajectories), one RGB view, a 4-dim robot "
                  "state and the task's instruction through a SmolVLM encoder; 1.45B inference-time "
                  "parameters for IL and NF-IQL, 0.56B for One-Step"),
    "robosuite": ("RoboMimic's multi-human (MH) demonstrations (300 per task), two 84x84 RGB views "
                  "(third-person and wrist) through ResNet-18 encoders; 0.95B inference-time parameters "
                  "for IL and NF-IQL, 78.2M for One-Step"),
}


def paper_caveat(benchmark: str) -> str:
    """What separates the paper's numbers for `benchmark` from ours, for the notes of a table."""
    return (f"The paper's numbers come from another setting ({PAPER_SETTING[_benchmark(benchmark).name]}); "
            "ours are small state-based policies trained on this project's generated mixed-quality data. "
            "Compare directions and gaps, not levels.")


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
