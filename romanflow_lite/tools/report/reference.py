"""The committed reference run: `data/reference/<scale>/<benchmarks>/` holds the small JSON
files of one complete run and provenance.json (versions, machine, commit). A scale's reference is
one run, or several whose benchmarks do not overlap (a MetaWorld run and a robosuite run, each
its own folder, where on 2 cores the two are too long to run as one)."""
from __future__ import annotations

import json
import os
import platform
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Mapping, Sequence

from ...base.files import PROJECT_ROOT, read_json, sha256_file, write_json, write_text
from ...config import SCALES, check_scale
from ... import shipped
from ...sim.benchmarks import of_dataset
from .load import benchmarks_of, load_run

REFERENCE_ROOT = shipped.REFERENCE_ROOT
REFERENCE_GLOBS = ("results/*_results.json", "results/*_summary.json", "results/*_eval_log.json",
                   "results/latency.json", "timings.json",
                   "notebooks/jobs/*.json")  # the last: a Slurm run's job records (their costs)


def reference_dir(scale: str, root: str | os.PathLike = REFERENCE_ROOT) -> Path:
    """The folder of a scale's reference: one subfolder per part (`reference_parts`)."""
    return Path(root) / check_scale(scale)


def part_name(benchmarks: Sequence[str]) -> str:
    """A reference part's folder name: the benchmarks its run has results for."""
    return "-".join(benchmarks)


def reference_parts(scale: str, root: str | os.PathLike = REFERENCE_ROOT) -> list[Path]:
    """The runs a scale's reference is made of: its subfolders holding provenance.json, by name."""
    folder = reference_dir(scale, root)
    return sorted(p.parent for p in folder.glob("*/provenance.json")) if folder.is_dir() else []


def reference_scales(root: str | os.PathLike = REFERENCE_ROOT) -> list[str]:
    """Scales with a committed reference (at least one part), in SCALES order."""
    return [s for s in SCALES if reference_parts(s, root)]


def load_reference(scale: str, root: str | os.PathLike = REFERENCE_ROOT) -> list[dict]:
    """`load_run` of each part of a scale's reference ([] if none is committed)."""
    return [load_run(p) for p in reference_parts(scale, root)]


def machine() -> dict:
    """The machine a reference run is copied on (the run's own versions come from timings.json)."""
    info = {"platform": platform.platform(), "machine": platform.machine(), "python": platform.python_version(),
            "cpu_count": os.cpu_count()}
    try:
        model = re.search(r"^model name\s*:\s*(.+)$", Path("/proc/cpuinfo").read_text(), re.M)
        if model:
            info["cpu"] = model.group(1).strip()
    except OSError:  # no /proc (not Linux): the CPU model goes unrecorded
        pass
    try:
        info["memory_gb"] = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2 ** 30, 1)
    except (ValueError, OSError, AttributeError):
        pass
    return info


def git_state(repo: Path = PROJECT_ROOT) -> dict:
    """The commit the project is at, and whether tracked files differ from it (None: no git)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=repo,
                               capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "modified": None}
    return {"commit": head.stdout.strip(), "modified": bool(dirty.stdout.strip())}


def check_complete(run_dir: Path, timings: Mapping, notebooks: Sequence[str]) -> None:
    """A reference is one complete run: every notebook of the series finished ok in it."""
    entries = timings.get("notebooks", {})
    bad = [f"{n} ({entries[n].get('status', '?')})" if n in entries else f"{n} (never ran)"
           for n in notebooks if entries.get(n, {}).get("status") != "ok"]
    if bad:
        raise ValueError(f"{run_dir}/timings.json: not a complete run; not ok: {', '.join(bad)}. "
                         "Finish it (./run.sh pipeline resumes) before making it the reference")


def run_options(run_dir: Path) -> dict:
    """The pipeline's --option values each notebook last ran with (from its stamp), so that a
    narrowed run (one benchmark, fewer seeds) says so wherever its numbers are shown."""
    found = {}
    for stamp in sorted((Path(run_dir) / "notebooks").glob("*.done.json")):
        options = read_json(stamp).get("options") or {}
        if options:
            found[stamp.name[: -len(".done.json")]] = options
    return found


def _finished_run(run_dir: Path, root: str | os.PathLike, notebooks: Sequence[str] | None) -> tuple[dict, str, list[str]]:
    """timings.json, the scale and the benchmarks of a run fit to be a reference; else the reason."""
    timings_path = run_dir / "timings.json"
    if not timings_path.exists():
        raise FileNotFoundError(f"{timings_path}: not found; is {run_dir} a pipeline run folder?")
    timings = read_json(timings_path)
    scale = check_scale(str(timings.get("scale")))
    if scale == "smoke" and Path(root).resolve() == REFERENCE_ROOT.resolve():
        raise ValueError(f"{run_dir}: a smoke run only tests code paths; its numbers are no reference")
    if notebooks is None:
        from ..pipeline import discover  # by default, the series the pipeline would run
        notebooks = [nb.name for nb in discover()]
    check_complete(run_dir, timings, notebooks)
    loaded = load_run(run_dir)
    for key, summary in loaded["summaries"].items():
        if summary.get("scale") not in (None, scale):
            raise ValueError(f"{run_dir}/results/{key}_summary.json: scale {summary.get('scale')}, but "
                             f"timings.json says {scale}")
    benchmarks = benchmarks_of(loaded)
    if not benchmarks:
        raise ValueError(f"{run_dir}/results: no stage results for any benchmark; nothing to make a reference of")
    return timings, scale, benchmarks


PROVENANCE_MARGIN = 100_000  # bytes held back for the provenance.json written last (a lite one: 3-4 kB)


def save_reference(run_dir: str | os.PathLike, root: str | os.PathLike = REFERENCE_ROOT,
                   notebooks: Sequence[str] | None = None) -> Path:
    """Copy the small JSON files of a finished run into root/<scale>/<its benchmarks>/, removing
    the parts of the scale's reference that share a benchmark with it, with provenance.json:
    the versions timings.json recorded, this machine, the commit, and the sha256 of every
    copied file. `notebooks`: the series that must all be ok (default: every notebook in
    notebooks/). Returns the part's folder."""
    run_dir = Path(run_dir)
    timings, scale, benchmarks = _finished_run(run_dir, root, notebooks)
    files = sorted({p for pattern in REFERENCE_GLOBS for p in run_dir.glob(pattern)})
    git = git_state()  # before the copy: replacing a tracked reference is no local change of the code
    target = reference_dir(scale, root) / part_name(benchmarks)
    # the stage-seed-0 models of its datasets, weights only, packed first, so that a run that
    # cannot ship them (a file missing, an upstream not shipped) leaves the old reference as it was
    names = [n for n in shipped.SHIPPED if of_dataset(n)[0].name in benchmarks
             and (run_dir / "checkpoints" / shipped.shipped_files([n])[0][1]).exists()]
    Path(root).mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".shipping-", dir=root))  # same filesystem: one rename
    try:
        packed = shipped.ship(run_dir / "checkpoints", staging, names)
        # the scale's folder as it will be: what stays (other parts, findings.json), the new
        # part's files, and a margin for the provenance.json not written yet
        scale_dir = reference_dir(scale, root)
        removed = [old for old in reference_parts(scale, root)
                   if old == target or set(benchmarks) & set(benchmarks_of(load_run(old)))]
        size = ((shipped.folder_bytes(scale_dir) if scale_dir.exists() else 0)
                - sum(shipped.folder_bytes(old) for old in removed)
                + shipped.folder_bytes(staging) + sum(p.stat().st_size for p in files) + PROVENANCE_MARGIN)
        if size > shipped.BUDGET_BYTES:
            largest = sorted(((f.stat().st_size, f.name) for f in staging.iterdir()), reverse=True)[:4]
            raise ValueError(f"{run_dir}: its reference would hold {size / 1e6:.1f} MB in "
                             f"{reference_dir(scale, root)}, over the {shipped.BUDGET_BYTES / 1e6:.0f} MB budget "
                             f"(largest shipped: {', '.join(f'{n} {b / 1e6:.1f} MB' for b, n in largest)}); "
                             "ship fewer or smaller checkpoints (shipped.SHIPPED)")
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    for old in reference_parts(scale, root) + [target]:
        # a benchmark's reference is one run: a part sharing a benchmark with this run goes,
        # with everything in it
        if old.exists() and (old == target or set(benchmarks) & set(benchmarks_of(load_run(old)))):
            shutil.rmtree(old)
    copied = {}
    for src in files:
        rel = src.relative_to(run_dir)
        dest = target / rel
        write_text(dest, src.read_text())
        copied[str(rel)] = sha256_file(dest)
    if packed:
        os.replace(staging, target / "checkpoints")
        copied.update({f"checkpoints/{file}": sha for file, sha in packed.items()})
    else:
        shutil.rmtree(staging, ignore_errors=True)
    write_json(target / "provenance.json", {
        "scale": scale, "benchmarks": benchmarks, "copied": time.strftime("%Y-%m-%d"), "run_dir": run_dir.name,
        "versions": timings.get("versions", {}), "torch_threads": timings.get("torch_threads"),
        "run_cpu_count": timings.get("cpu_count"), "machine": machine(), "git": git,
        "run_options": run_options(run_dir), "files": copied})
    return target


def options_line(p: Mapping) -> str:
    """'A narrowed run ...' for a reference made by a narrowed run; '' for a run of the presets.
    Notebooks resumed with other options (more seeds for the stages that take them) are named
    beside their options."""
    by_options: dict[str, list[str]] = {}
    for notebook, options in sorted((p.get("run_options") or {}).items()):
        by_options.setdefault(json.dumps(options, sort_keys=True), []).append(notebook[:2])
    if not by_options:
        return ""

    def text(options: str) -> str:
        return ", ".join(f"{k}={json.dumps(v)}" for k, v in sorted(json.loads(options).items()))

    if len(by_options) == 1:
        (options,) = by_options
        said = text(options)
    else:
        said = "; ".join(f"notebooks {', '.join(nbs)}: {text(o)}"
                         for o, nbs in sorted(by_options.items(), key=lambda kv: kv[1]))
    return (f" **A narrowed run** (pipeline `--option` {said}): only those benchmarks and stage seeds, "
            "not the scale's full preset. A notebook's options are those of its last invocation; its "
            "results file also keeps the rows its earlier invocations in the same run folder wrote.")


def provenance_line(p: Mapping) -> str:
    m, v, g = p.get("machine", {}), p.get("versions", {}), p.get("git", {})
    commit = (g.get("commit") or "unknown")[:12] + (" (with local changes)" if g.get("modified") else "")
    return (f"Copied {p.get('copied')} from `{p.get('run_dir')}` at commit {commit}; "
            f"{m.get('cpu', m.get('machine', '?'))}, {m.get('cpu_count', '?')} CPUs, {m.get('memory_gb', '?')} GB; "
            f"torch {v.get('torch', '?')} at {p.get('torch_threads', '?')} thread(s), python {v.get('python', '?')}, "
            f"mujoco {v.get('mujoco', '?')}, metaworld {v.get('metaworld', '?')}, robosuite {v.get('robosuite', '?')}.")
