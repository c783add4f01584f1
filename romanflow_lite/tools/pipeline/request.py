"""The request, checked before any notebook runs, and the run folder it locks.

A `Run` holds run_pipeline's arguments, checked (`check_request`): the scale, the selected
notebooks (--only), their parameters cells and their entries in the series manifest
(`romanflow_lite.series.SERIES`: a notebook file without one is an error, the runner would not
know when it is done), the run options (--option, checked against `run_options.RunOptions`), the data
folder and a writable run folder. Every fault here is a request error (exit 2) or a full disk
(exit 3), before an hour of training is spent.

`open_run_dir` then holds RUN_DIR/.pipeline.lock (flock) for the run, so a second runner on the
same folder is refused, and removes the temporaries a killed process left (atomic writes'
`.<name>.*.tmp`) in the run folder and DATA_DIR/<scale>; `--fresh` deletes the selected
notebooks' checkpoints. A worker inherits the lock (`HELD_LOCKS`, passed with Popen's pass_fds)
and holds it until it has exited, however the runner ends.
"""
from __future__ import annotations

import fcntl
import json
import os
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from ... import series
from ...base.files import RunPaths, remove_orphaned_temporaries, run_paths
from .errors import EXIT_DISK_FULL, NO_SPACE, PipelineError, write_failure

REPO_ROOT = Path(__file__).resolve().parents[3]
NOTEBOOKS_DIR = REPO_ROOT / "notebooks"

# A temporary older than this before the runner started belongs to no live writer: a file being
# written keeps a fresh modification time. The margin spares a JupyterLab kernel or a collect run
# writing into the same folders without the runner's lock.
ORPHAN_AGE_S = 60.0

# The lock file descriptors this runner holds. Each worker inherits them (Popen's pass_fds):
# flock belongs to the open file, so a folder stays locked until the runner and every worker
# it started have exited. A runner killed outright (SIGKILL) leaves no worker working beside a
# new runner: the orphan is told to stop (PR_SET_PDEATHSIG) and holds the lock until it has.
HELD_LOCKS: set = set()


@dataclass(frozen=True)
class NotebookFile:
    """A notebook of notebooks/: NN_<name>.ipynb."""

    number: str
    path: Path

    @property
    def name(self) -> str:
        return self.path.stem


@dataclass(frozen=True)
class Run:
    """One request (run_pipeline's arguments, resolved; `check_request`): what every step of the
    run reads, in place of long parameter lists."""

    scale: str
    seed: int
    run_dir: Path                        # absolute
    data_dir: Path                       # absolute
    cwd: Path                            # the notebooks' working folder (the repository root)
    notebooks: tuple[NotebookFile, ...]  # the selected ones, in series order
    manifest: Mapping[str, series.Notebook] = field(repr=False)  # declarations by number
    options: dict | None = None          # run_options.RunOptions values; part of the stamp
    force: bool = False                  # re-execute even if done (--fresh implies it)
    fresh: bool = False                  # delete the selected notebooks' checkpoints first
    jobs: int = 1                        # notebooks at once (schedule.py)
    started: float = 0.0                 # time.time() at the request: orphaned temporaries' age
    timings_file: Path | None = None     # where this process records timings (a cluster job: its own)
    reference: bool = False              # notebooks get REFERENCE=True: the shipped models (shipped.py)

    @property
    def paths(self) -> RunPaths:
        return run_paths(self.run_dir, create=False)

    @property
    def timings_path(self) -> Path:
        return self.timings_file or self.run_dir / "timings.json"

    def declared(self, nb: NotebookFile) -> series.Notebook:
        """The manifest's entry for `nb`: what it writes (its outputs) and reads (its inputs)."""
        try:
            return self.manifest[nb.number]
        except KeyError:
            raise PipelineError(
                f"{nb.path}: no declared outputs or inputs for notebook {nb.number}: it has no "
                "entry in romanflow_lite/series.py SERIES; add a Notebook there with the files "
                "it writes and the datasets and checkpoints it reads (none if it reads none)") from None


def manifest_of(entries=None) -> dict[str, series.Notebook]:
    """The declarations by number: `entries` (Notebook objects), by default the series manifest
    `romanflow_lite.series.SERIES` as it is now."""
    return {nb.number: nb for nb in (series.SERIES if entries is None else entries)}


def resolve(path: str | Path, cwd: Path) -> Path:
    """A relative --run-dir or --data-dir from the notebooks' working folder."""
    path = Path(path)
    return path if path.is_absolute() else cwd / path


def check_request(run: Run) -> None:
    """Every check of the request that `run` did not already make (its scale, --jobs and
    --only are checked as it is made), before any notebook runs."""
    check_options(run.options)
    check_data_dir(run.data_dir, run.scale)
    for nb in run.notebooks:  # check every request before spending time on any notebook
        check_parameters_cell(nb.path)
        run.declared(nb)
    check_writable(run.run_dir)


def discover(notebooks_dir: Path | None = None) -> list[NotebookFile]:
    """The series in order: every notebooks/NN_*.ipynb."""
    notebooks_dir = NOTEBOOKS_DIR if notebooks_dir is None else Path(notebooks_dir)
    found = []
    for path in sorted(notebooks_dir.glob("[0-9][0-9]_*.ipynb")):
        found.append(NotebookFile(path.name[:2], path))
    if not found:
        raise PipelineError(f"no notebooks named NN_*.ipynb in {notebooks_dir}")
    return found


def select(notebooks: list[NotebookFile], only: str | None) -> list[NotebookFile]:
    """Apply --only: a comma-separated list of notebook numbers such as "02,03" or "2,3"."""
    if not only:
        return notebooks
    available = {nb.number: nb for nb in notebooks}
    wanted = []
    for item in only.split(","):
        item = item.strip()
        if not item:
            continue
        key = item.zfill(2) if item.isdigit() else item
        if key not in available:
            raise PipelineError(
                f"--only {only!r}: {item!r} names no notebook; available: {', '.join(available)}")
        wanted.append(key)
    if not wanted:
        raise PipelineError(f"--only {only!r} names no notebook; available: {', '.join(available)}")
    return [nb for nb in notebooks if nb.number in set(wanted)]


def parameters_source(path: Path) -> str:
    """The source of the notebook's first code cell, which must be tagged `parameters`."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise PipelineError(f"{path}: cannot read notebook ({e})") from None
    code = [c for c in doc.get("cells", []) if c.get("cell_type") == "code"]
    if not code or "parameters" not in code[0].get("metadata", {}).get("tags", []):
        raise PipelineError(
            f"{path}: the first code cell is not tagged 'parameters'; papermill could not inject "
            "SCALE, SEED and RUN_DIR (tag it with `# %% tags=[\"parameters\"]` in the .py file)")
    return "".join(code[0].get("source", ""))


def check_parameters_cell(path: Path) -> None:
    """The first code cell must be tagged `parameters` and define SCALE, SEED and RUN_DIR."""
    source = parameters_source(path)
    missing = [name for name in ("SCALE", "SEED", "RUN_DIR")
               if not re.search(rf"^{name}\s*=", source, re.M)]
    if missing:
        raise PipelineError(f"{path}: the parameters cell does not define {', '.join(missing)}")


def declares(nb_path: Path, name: str) -> bool:
    """Whether the notebook's parameters cell defines `name`."""
    return re.search(rf"^{name}\s*=", parameters_source(nb_path), re.M) is not None


def parse_options(items: list[str] | None) -> dict:
    """`name=value` pairs (value as JSON, else as text) checked against run_options.RunOptions."""
    options = {}
    for item in items or []:
        name, eq, text = item.partition("=")
        if not eq or not name:
            raise PipelineError(f"--option {item!r}: expected name=value, e.g. seeds=[0,1] or baselines=false")
        try:
            options[name] = json.loads(text)
        except json.JSONDecodeError:
            options[name] = text
    check_options(options)
    return options


def check_options(options: dict | None) -> None:
    """Each option's name and JSON type (run_options.RunOptions.make), before any notebook runs:
    a mistyped value is a request error (exit 2) that names the option, its value and an example."""
    if options:
        from ...run_options import RunOptions  # imports the simulators: not at module level (__main__.py)
        try:
            RunOptions.make(**options)
        except (TypeError, ValueError) as e:
            raise PipelineError(f"--option: {e}") from None


def check_data_dir(data_dir: Path, scale: str) -> None:
    """The data folder, and its <scale> folder, must be folders where they exist (or the
    nearest existing path above them must be), not files."""
    for path in (data_dir / scale, data_dir, *data_dir.parents):
        if path.exists():
            if not path.is_dir():
                raise PipelineError(f"data folder {data_dir}: {path} is a file, not a folder; "
                                    "pass another --data-dir or move that file")
            return


def check_writable(run_dir: Path) -> None:
    """Fail early, not after an hour of training, if results could not be saved."""
    probe = run_dir / f".write-probe-{os.getpid()}"
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        if e.errno in NO_SPACE:
            raise PipelineError(f"run folder {run_dir}: disk full ({e.strerror})", EXIT_DISK_FULL) from None
        raise PipelineError(f"run folder {run_dir} is not writable: {e.strerror or e}") from None


# ----------------------------------------------------------------------------- the run folder

def lock_run_dir(run_dir: Path):
    """Hold RUN_DIR/.pipeline.lock (flock, released by the kernel when this process ends, however it
    ends): one runner per run folder, which is what makes removing orphaned temporaries safe."""
    path = run_dir / ".pipeline.lock"
    try:
        handle = open(path, "a+")
    except OSError as e:
        raise write_failure(path, e, "the run folder's lock") from None
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        owner = handle.read().strip() or "unknown"
        handle.close()
        if owner.isdigit() and not Path(f"/proc/{owner}").exists():  # its worker is still stopping
            raise PipelineError(f"another pipeline (pid {owner}) is running in {run_dir}: it has "
                                "ended and a notebook it started is still stopping; try again in a "
                                "few seconds") from None
        raise PipelineError(f"another pipeline (pid {owner}) is running in {run_dir}; "
                            f"wait for it or use another --run-dir") from None
    handle.seek(0)
    handle.truncate()
    handle.write(str(os.getpid()))
    handle.flush()
    HELD_LOCKS.add(handle.fileno())
    return handle


def release_run_dir(handle) -> None:
    HELD_LOCKS.discard(handle.fileno())
    handle.close()


def open_run_dir(run: Run) -> None:
    """With the lock held: make the run folder's layout, remove orphaned temporaries and, for
    --fresh, the selected notebooks' checkpoints (RUN_DIR/checkpoints/<NN>_*)."""
    from tqdm.auto import tqdm

    try:
        paths = run_paths(run.run_dir)
    except OSError as e:
        raise write_failure(run.run_dir, e, "making the run folder layout") from None
    for folder in (run.run_dir, run.data_dir / run.scale):
        for path in remove_orphaned_temporaries(folder, run.started - ORPHAN_AGE_S):
            tqdm.write(f"removed orphaned temporary {path}", file=sys.stderr)
    if run.fresh:
        for nb in run.notebooks:
            for path in sorted(paths.checkpoints.glob(f"{nb.number}_*")):
                path.unlink()
                tqdm.write(f"fresh: removed checkpoint {path}", file=sys.stderr)
