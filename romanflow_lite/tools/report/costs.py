"""What a run cost: each notebook's wall time and memory (the pipeline's timings.json), and the
time per action chunk of each policy (notebook 06's latency.json)."""
from __future__ import annotations

from typing import Mapping, Sequence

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


# ----------------------------------------------------------------------------- a run's jobs

def job_costs(records: Sequence[Mapping]) -> dict:
    """What a run's jobs cost (their records: RUN_DIR/notebooks/jobs/<job>.json, written by the
    Slurm executor, tools/pipeline/slurm.py): per job its wall and CPU seconds and CPUs; the
    total CPU seconds; and the critical path, the chain of jobs (each waiting for the one
    before: its `deps`) with the largest summed wall time, which no number of nodes can beat.
    Only jobs that ended well count, each with its last record (a job skipped as done keeps its
    earlier run's); a dependency without an ok record adds 0. A job's seconds are those of its
    last run plus its earlier `attempts` (runs a node's end interrupted, or that ended before a
    rerun): a resumed training continues from its last checkpoint, so this is at most the
    checkpoints' interval and a rerun's loading more than one uninterrupted run, and never less."""
    ok = {r["job"]: r for r in records if r.get("status") == "ok"}

    def spent(r: Mapping, key: str) -> float:
        return float(r.get(key) or 0.0) + sum(float(a.get(key) or 0.0) for a in r.get("attempts", []))

    longest: dict[str, tuple[float, list[str]]] = {}

    def path_to(name: str) -> tuple[float, list[str]]:  # the longest chain ending with `name`
        if name not in longest:
            before = max((path_to(d) for d in ok[name].get("deps", []) if d in ok), default=(0.0, []))
            longest[name] = (before[0] + spent(ok[name], "wall_s"), before[1] + [name])
        return longest[name]

    critical = max((path_to(n) for n in ok), default=(0.0, []))
    return {"jobs": {n: dict(notebook=r.get("notebook"), wall_s=spent(r, "wall_s"), cpu_s=spent(r, "cpu_s"),
                              cpus=int(r.get("cpus", 1)), deps=list(r.get("deps", [])),
                              attempts=1 + len(r.get("attempts", []))) for n, r in ok.items()},
            "total_cpu_s": sum(spent(r, "cpu_s") for r in ok.values()),
            "total_wall_s": sum(spent(r, "wall_s") for r in ok.values()),
            "critical_path_s": critical[0], "critical_path": critical[1]}


def job_costs_table(costs: Mapping, cores: int) -> str:
    """Markdown: each job's wall and CPU minutes, then the total CPU time, what that is on one
    machine of `cores` cores (the CPU time spread over them, a lower bound), and the critical
    path (the least wall time on any number of nodes)."""
    if not costs.get("jobs"):
        return ""
    lines = [[name, j["notebook"] or "?", str(j["cpus"]), f"{j['wall_s'] / 60:.1f}", f"{j['cpu_s'] / 60:.1f}",
              str(j.get("attempts", 1))] for name, j in costs["jobs"].items()]
    table = md_table(["job", "notebook", "CPUs", "wall (min)", "CPU time (min)", "runs"], lines)
    hours = costs["total_cpu_s"] / 3600
    return (table + f"\nTotal: {hours:.1f} CPU-hours over {len(costs['jobs'])} jobs "
            f"({costs['total_wall_s'] / 3600:.1f} job-hours of wall time); on one machine of {cores} cores at "
            f"least {hours / cores:.1f} h. Critical path: {costs['critical_path_s'] / 3600:.1f} h "
            f"({' -> '.join(costs['critical_path'])}): the least wall time on any number of nodes. A job run "
            "more than once (interrupted, or rerun after a change) counts every run: a resumed training "
            "continues from its last checkpoint, so that overstates one uninterrupted run by at most a "
            "checkpoint interval and the rerun's loading.\n")
