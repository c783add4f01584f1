"""Reading a run folder: the stage results and summaries, notebook 06's latency, the pipeline's
timings and a reference's provenance, with what is missing and which notebook would write it."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

from ... import series
from ...base import results as res
from ...base.files import read_json
from ...sim.benchmarks import BENCHMARKS

# results/<key>_results.json (and <key>_summary.json) -> the notebook that writes it
STAGE_FILES = {key: nb.name for key, nb in series.BY_RESULTS.items()}


def load_run(folder: str | os.PathLike) -> dict:
    """What a run folder (runs/<scale>/, or a reference folder: the same layout) holds for the
    report: {"folder", "results": {key: results}, "summaries": {key: summary}, "latency",
    "timings", "provenance", "jobs": [a Slurm run's job records], "missing": {file: notebook that
    writes it}}. Absent files are
    listed in "missing", never an error; a damaged one is (its path is named)."""
    folder = Path(folder)
    run = {"folder": str(folder), "results": {}, "summaries": {}, "latency": None, "timings": None,
           "provenance": None, "missing": {}}
    for key, notebook in STAGE_FILES.items():
        for kind, loader in (("results", res.load_results), ("summary", read_json)):
            path = folder / "results" / f"{key}_{kind}.json"
            if path.exists():
                run["results" if kind == "results" else "summaries"][key] = loader(path)
            else:
                run["missing"][f"results/{path.name}"] = notebook
    # a Slurm run's job records (tools/pipeline/slurm.py), for the cost of its jobs
    run["jobs"] = [read_json(p) for p in sorted((folder / "notebooks" / "jobs").glob("*.json"))
                   if not p.name.endswith(".timings.json")]
    for name, path, notebook in (("latency", folder / "results" / "latency.json", "06"),
                                 ("timings", folder / "timings.json", "the pipeline runner"),
                                 ("provenance", folder / "provenance.json", None)):
        if path.exists():
            run[name] = read_json(path)
        elif notebook is not None:  # provenance.json exists only in a reference folder
            run["missing"][str(path.relative_to(folder))] = notebook
    return run


def per_seed_training(run: Mapping) -> bool:
    """Whether the run's notebook 02 trained IL and BC per stage seed (its il summary says so);
    a run made before it did trained them once (series.seed_kind). A run without notebook 02's
    summary is taken to be of the current series."""
    il = run["summaries"].get("il")
    return True if il is None else bool(il.get("per_seed_training", False))


def missing_stages(run: Mapping) -> list[str]:
    """One line per missing stage file: which notebook to run (the report shows the rest)."""
    return [f"{file}: not found; run notebook {nb} first (same RUN_DIR and SCALE)"
            if nb.startswith("0") else f"{file}: not found (written by {nb})"
            for file, nb in run["missing"].items()]


def run_scale(run: Mapping) -> str | None:
    """The scale the run's files say they were made at (timings, else any summary)."""
    for source in [run.get("timings")] + list(run["summaries"].values()):
        if isinstance(source, Mapping) and source.get("scale"):
            return str(source["scale"])
    return None


def benchmarks_of(run: Mapping) -> list[str]:
    """The benchmarks any stage file of the run has results for, in the records' order."""
    present = {b for r in run["results"].values() for b in r}
    return [b for b in BENCHMARKS if b in present]
