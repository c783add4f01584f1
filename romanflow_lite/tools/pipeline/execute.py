"""One notebook of a run, on the runner's side: skip it if done, else record it as `running`,
execute it in a worker and record the outcome (timings.json), keep its executed copy and write
its stamp.

The executed copy lands in RUN_DIR/notebooks/ (papermill writes a temporary that is renamed into
place; a failed run's partial copy is kept as <name>.failed.ipynb). timings.json says `running`
while a notebook runs, so a runner killed outright never leaves the previous run's `ok`. A fault
is one line naming the notebook, the cell (when known) and the cause (`failure_message`).
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from ...base.files import read_json
from .errors import STATUS_EXIT, PipelineError, save_json, write_failure
from .request import NotebookFile, Run, declares
from .stamps import (declared_inputs, declared_outputs, identities, is_done, missing_files, package_versions,
                     stamp_for, stamp_path, torch_threads)
from .worker import run_one

# A --jobs run records several notebooks in one timings.json.
RECORD_LOCK = threading.RLock()


@dataclass(frozen=True)
class Attempt:
    """One execution of a notebook: the stamp it earns if it ends well, the temporary papermill
    writes its executed copy to, and its share of the CPU (TORCH_THREADS; None: all)."""

    nb: NotebookFile
    stamp: dict
    tmp: Path
    threads: int | None = None

    def executed_path(self, run: Run) -> Path:
        return run.paths.notebooks / self.nb.path.name

    def failed_path(self, run: Run) -> Path:
        return run.paths.notebooks / f"{self.nb.name}.failed.ipynb"


def open_record(run: Run) -> dict:
    """The timings record: the last run's (a damaged one starts anew), with this run's settings,
    package versions and CPU."""
    try:
        record = read_json(run.timings_path) if run.timings_path.exists() else {}
    except ValueError:  # damaged: start a new record rather than refuse to run
        record = {}
    record.update({"scale": run.scale, "seed": run.seed, "versions": package_versions(),
                   "torch_threads": torch_threads(), "cpu_count": os.cpu_count(), "jobs": run.jobs})
    record.setdefault("notebooks", {})
    return record


def run_notebook(run: Run, record: dict, nb: NotebookFile, threads: int | None = None,
                 kernel_options: dict | None = None) -> None:
    """Skip `nb` if done, else run it and record the outcome; raise PipelineError on a fault.
    threads: TORCH_THREADS for a notebook that declares it (a parallel run's share of the CPU).
    kernel_options: the run options the kernel gets, if not run.options (the stamp keeps
    run.options): a cluster run's whole-notebook job keeps its jobs' rows (skip_evaluated)."""
    with RECORD_LOCK:
        attempt = _prepare(run, record, nb, threads)
    if attempt is None:
        return
    parameters = {"SCALE": run.scale, "SEED": run.seed, "RUN_DIR": str(run.run_dir),
                  "DATA_DIR": str(run.data_dir)}
    if threads is not None and declares(nb.path, "TORCH_THREADS"):
        parameters["TORCH_THREADS"] = threads
    if run.reference and declares(nb.path, "REFERENCE"):
        parameters["REFERENCE"] = True
    result = run_one(nb.path, attempt.tmp, parameters, run.cwd,
                     run.options if kernel_options is None else kernel_options)
    with RECORD_LOCK:
        _finish(run, record, attempt, result)


def _prepare(run: Run, record: dict, nb: NotebookFile, threads: int | None) -> Attempt | None:
    """The stamp check, then the record's `running` entry and the executed copy's temporary;
    None when `nb` is done and skipped."""
    from tqdm.auto import tqdm

    # Inputs are read now, after the notebooks before this one ran: their new outputs count.
    outputs = declared_outputs(run, nb)
    stamp = stamp_for(run, nb, identities(declared_inputs(run, nb)))
    if not run.force and is_done(outputs, stamp, stamp_path(run, nb)):
        tqdm.write(f"skip {nb.name}: done with these settings and inputs (use --force to rerun)",
                   file=sys.stderr)
        record["notebooks"].setdefault(nb.name, {})["skipped_last_run"] = True
        return None
    stamp_path(run, nb).unlink(missing_ok=True)
    out_path = run.paths.notebooks / nb.path.name
    # Before it runs, timings.json says so: a runner killed outright leaves "running",
    # never the previous run's "ok".
    entry = {"status": "running", "ok": False, "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
             "skipped_last_run": False}
    record["notebooks"][nb.name] = entry
    save_json(run.timings_path, record, f"before running {nb.path.name}")
    try:  # papermill saves after every cell; it writes a temporary renamed into place
        fd, tmp = tempfile.mkstemp(prefix=f".{out_path.name}.", suffix=".tmp", dir=out_path.parent)
        os.close(fd)
    except OSError as e:
        raise write_failure(out_path, e, f"the executed copy of {nb.path.name}") from None
    return Attempt(nb, stamp, Path(tmp), threads)


def _finish(run: Run, record: dict, attempt: Attempt, result: dict) -> None:
    """Record a run's outcome, keep its executed copy and write its stamp."""
    from tqdm.auto import tqdm

    nb = attempt.nb
    status = _record_outcome(run, record, attempt, result)
    message = failure_message(nb, result) if status != "ok" else ""
    try:
        message += keep_executed(attempt.tmp, attempt.executed_path(run), attempt.failed_path(run),
                                 status == "ok")
        save_json(run.timings_path, record, f"after running {nb.path.name}")
        if status == "ok":
            stamp = {**attempt.stamp, "outputs": identities(declared_outputs(run, nb))}
            save_json(stamp_path(run, nb), stamp, f"the stamp of {nb.path.name}")
    except (OSError, PipelineError) as e:
        attempt.tmp.unlink(missing_ok=True)
        if isinstance(e, OSError):
            e = write_failure(attempt.executed_path(run), e, f"the executed copy of {nb.path.name}")
        if status == "ok":  # the notebook ran, but its results could not be recorded
            raise PipelineError(f"notebook {nb.path.name} ran, but {e}", e.code) from None
        message += f"; also {e}"  # the notebook's own failure comes first
    if status != "ok":
        raise PipelineError(message, STATUS_EXIT[status])
    tqdm.write(f"done {nb.name}: {result['wall_s']:.1f} s, peak {result.get('peak_rss_mb')} MB",
               file=sys.stderr)


def _record_outcome(run: Run, record: dict, attempt: Attempt, result: dict) -> str:
    """The notebook's entry in the record from the worker's `result` (an ok run that did not
    write its declared outputs failed); returns its status."""
    entry = record["notebooks"][attempt.nb.name]
    status = result["status"]
    outputs = declared_outputs(run, attempt.nb)  # again: a glob names what was written
    if status == "ok" and missing_files(outputs):
        status = result["status"] = "failed"
        result["error"] = ("ran but did not write its declared outputs: "
                           + ", ".join(missing_files(outputs)))
    entry.update({"status": status, "ok": status == "ok", "wall_s": result["wall_s"],
                  "peak_rss_mb": result.get("peak_rss_mb"),
                  "finished": time.strftime("%Y-%m-%dT%H:%M:%S")})
    if attempt.threads is not None:
        entry["torch_threads"] = attempt.threads  # its share in a --jobs run
    if status != "ok":
        entry.update({k: result[k] for k in ("cell_index", "cell_first_line", "error") if k in result})
    return status


def record_interrupted(run: Run, record: dict, nb: NotebookFile) -> None:
    """A Ctrl-C outside the worker (hashing inputs, saving): a `running` entry becomes
    `interrupted`, as far as the disk allows (the interruption is the news)."""
    entry = record["notebooks"].get(nb.name, {})
    if entry.get("status") == "running":
        entry.update({"status": "interrupted", "ok": False})
        try:
            save_json(run.timings_path, record)
        except PipelineError:
            pass


def failure_message(nb: NotebookFile, result: dict) -> str:
    """One line: the notebook, the cause, the cell when known."""
    error = (result.get("error") or "").strip().splitlines()
    error = error[0] if error else "unknown error"
    where = ""
    if result.get("cell_index") is not None:
        count = result.get("exec_count")
        where = (f" in cell {result['cell_index']}"
                 + (f" (In [{count}])" if count is not None else "")
                 + f", starting {result.get('cell_first_line', '')!r}")
    what = {"failed": "failed", "disk_full": "hit a full disk",
            "kernel_died": "lost its kernel", "interrupted": "was interrupted"}[result["status"]]
    return f"notebook {nb.path.name} {what}{where}: {error}"


def _publish(tmp: Path, path: Path) -> None:
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp made it owner-only
    os.replace(tmp, path)


def keep_executed(tmp: Path, out_path: Path, failed_path: Path, ok: bool) -> str:
    """Rename papermill's temporary output into place; a failure's partial copy becomes
    <name>.failed.ipynb (if it is whole JSON: a disk-full write can leave it cut short), and
    the last complete executed copy stays. Returns a note for the error message."""
    if ok:
        _publish(tmp, out_path)
        failed_path.unlink(missing_ok=True)
        return ""
    try:
        json.loads(tmp.read_text())
    except (OSError, ValueError):
        tmp.unlink(missing_ok=True)
        return "; no partial notebook kept (it could not be written whole)"
    _publish(tmp, failed_path)
    return f"; partial notebook kept at {failed_path}"
