"""What a run cost: each notebook's wall time and memory (the pipeline's timings.json), and the
time per action chunk of each policy (notebook 06's latency.json)."""
from __future__ import annotations

from typing import Mapping

from .markdown import md_table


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
    return md_table(["notebook", "status", "wall time (s)", "peak memory (GB)", "torch threads",
                     "skipped in the last run"], lines)


def timings_note(timings: Mapping | None) -> str:
    if not timings:
        return "no timings.json (the pipeline runner writes it: python -m romanflow_lite.tools.pipeline)"
    v = timings.get("versions", {})
    return (f"scale {timings.get('scale')}, torch {v.get('torch', '?')} at {timings.get('torch_threads', '?')} "
            f"thread(s), {timings.get('cpu_count', '?')} CPU(s); wall time of each notebook's last run (a skipped "
            f"notebook's is its last run's; a resumed run reuses checkpoints and evaluations, so it can be far "
            f"shorter than the work behind the results)")


# latency.json's policy keys -> the table's column names
LATENCY_POLICIES = {"teacher_naive": "NF-IQL, naive inverse", "teacher_cached": "NF-IQL, cached inverse",
                    "student": "One-Step", "bc": "Gaussian BC"}


def _latency_lines(datasets: Mapping) -> list[list[str]]:
    lines = []
    for name, d in datasets.items():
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
    return lines


def latency_table(latency: Mapping | None) -> str:
    """Markdown of notebook 06's latency.json: per dataset, thread count and batch, the median
    time per action chunk with its quartiles, and the student's speed-up over the cached
    teacher; the paper's figure (its own hardware and chunk length) below."""
    if not latency or not isinstance(latency.get("datasets"), Mapping):
        return ""
    lines = _latency_lines(latency["datasets"])
    if not lines:
        return ""
    table = md_table(["dataset", "threads", "batch"] + [f"{v} (ms per chunk)" for v in LATENCY_POLICIES.values()]
                     + ["One-Step over cached"], lines)
    paper = latency.get("paper")
    if isinstance(paper, Mapping) and {"teacher_ms", "student_ms"} <= set(paper):
        table += (f"\nThe paper: {paper['teacher_ms']} ms -> {paper['student_ms']} ms per chunk "
                  f"({paper.get('speedup', paper['teacher_ms'] / paper['student_ms'])}x) on "
                  f"{paper.get('benchmark', '?')}, H={paper.get('H', '?')}, hardware {paper.get('hardware', '?')}.\n")
    return table
