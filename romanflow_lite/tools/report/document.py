"""The markdown report of one run: its tables with the paper's rows, notes, claims and costs.
Notebook 07, the `tables` command and the README's Results section all print this text."""
from __future__ import annotations

from typing import Mapping

from ...sim.benchmarks import benchmark as _benchmark
from .paired import claims_table
from .costs import job_costs, job_costs_table, latency_table, timings_note, timings_table
from .load import benchmarks_of, missing_stages
from .tables import success_table, table_notes


def run_report(run: Mapping, heading: str = "###") -> str:
    """The markdown report of one run: tables with the paper's rows, notes, claims, costs."""
    parts = []
    for benchmark in benchmarks_of(run):
        record = _benchmark(benchmark)
        table = success_table(run, benchmark)
        shape = "Table 1" if record.groups is not None else "Table 4"
        parts.append(f"{heading} {record.title}, shaped like the paper's {shape} (success %)\n\n{table}")
        parts.append("".join(f"- {n}\n" for n in table_notes(run, benchmark)))
        ct = claims_table(run, benchmark)
        if ct:
            parts.append(f"Paired by seed (same held-out layouts and sampling seeds), mean over seeds with a "
                         f"Student-t 95% interval; differences in percentage points:\n\n{ct}")
    lt = latency_table(run.get("latency"))
    if lt:
        parts.append(f"{heading} Time per action chunk (notebook 06; median [quartiles] of repeated calls)\n\n{lt}")
    missing = missing_stages(run)
    if missing:
        parts.append("Missing:\n\n" + "".join(f"- {m}\n" for m in missing))
    tt = timings_table(run.get("timings"))
    if tt:
        parts.append(f"{heading} Cost per notebook ({timings_note(run.get('timings'))})\n\n{tt}")
    jt = job_costs_table(job_costs(run.get("jobs") or []), (run.get("timings") or {}).get("cpu_count") or 1)
    if jt:
        parts.append(f"{heading} Cost per job (the Slurm executor's job records; each job's wall and CPU time, "
                     f"and what the run takes on one machine and on many nodes)\n\n{jt}")
    return "\n".join(parts)
