"""Run the notebook series headless with papermill: `python -m romanflow_lite.tools.pipeline`.

    python -m romanflow_lite.tools.pipeline --scale smoke|lite|full [--only 00,01] [--run-dir DIR]
                                            [--data-dir DIR] [--seed N] [--force | --fresh]
                                            [--jobs N] [--option NAME=VALUE ...]

Notebooks run in order (00, 01, ...), each with the parameters SCALE, SEED, RUN_DIR and
DATA_DIR injected by papermill and the repository root as working directory. The executed copy
of each notebook lands in RUN_DIR/notebooks/ (written to a temporary file and renamed into place;
a failed run's partial copy is kept as <name>.failed.ipynb).

Skipping. A notebook is skipped when its declared outputs (OUTPUTS below) all exist and its
stamp RUN_DIR/notebooks/<name>.done.json says it last finished without error under the same
scale, seed, data folder, run options, notebook source, presets (every config of config.py and
sim/benchmarks.py resolved at the scale: `preset_configs`) and inputs (INPUTS below: the datasets
and checkpoints it reads, by sha256), and its outputs are still the files it wrote. A changed
input reruns the notebooks that read it, and through their changed outputs the ones that read
those; unrelated notebooks stay skipped. `--force` re-executes the selected notebooks anyway;
training is resumable and deterministic, so the stage layer still reuses finished checkpoints
whose recorded inputs match. `--fresh` also deletes the selected notebooks' checkpoints
(RUN_DIR/checkpoints/<NN>_*) first, so everything retrains.

`--jobs N` runs up to N notebooks at once, each as soon as the notebooks it reads from are done
(INPUTS against OUTPUTS and checkpoint prefixes: `prerequisites`), e.g. 04 and 05 together after
03; notebooks that time code (TIMES_CODE: 01, 06) run alone. A notebook sharing the CPU gets
TORCH_THREADS = cpu_count // N when its parameters cell declares it.

`--option` sets the stage layer's run options (`stages.RunOptions`: which seeds, baselines on or
off, keep already evaluated rows), the operations knobs that are not notebook parameters. Each
value is JSON of the option's kind (true/false, a list of seeds or names), checked with the
data folder before any notebook runs: a mistyped one is a request error (exit 2).

Faults end in one line `pipeline: error: ...` naming the notebook, the cell (when known) and the
cause, with an exit status a script can test (EXIT_* below). RUN_DIR/timings.json records each
notebook's status (ok, failed, interrupted, kernel_died, disk_full; `running` while it runs, so a
runner killed outright never leaves the previous run's `ok`), wall time, peak memory, and the
package versions used. A worker stops when its runner dies, however it dies, and holds the run
folder's lock until it has (`_HELD_LOCKS`). The runner holds RUN_DIR/.pipeline.lock while it runs, so a second
runner on the same folder is refused and the temporaries a killed process left (atomic writes'
`.<name>.*.tmp`) in the run folder and DATA_DIR/<scale> can be removed at the start of a run.

Each notebook runs in a worker subprocess of its own, so that the peak resident memory of its
kernel (a grandchild) can be read exactly from getrusage(RUSAGE_CHILDREN) once the kernel is
reaped, instead of being sampled; the worker also learns how the kernel ended (its exit signal).
"""
from __future__ import annotations

import os
import signal
import sys

if __name__ == "__main__":
    # Ctrl-C before the run has started (the imports below, torch's when options are checked)
    # has nothing to stop: one line and exit 130, not a traceback from inside an import.
    def _interrupted_early(signum, frame):
        sys.stderr.write(f"pipeline: error: interrupted by the user ({signal.Signals(signum).name}) "
                         "before any notebook started\n")
        sys.stderr.flush()
        os._exit(130)

    if "--_worker" in sys.argv[1:2]:  # a worker: the runner decides about Ctrl-C and reports
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, lambda *_: os._exit(130))
    else:
        for _sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(_sig, _interrupted_early)

import argparse
import errno
import fcntl
import functools
import glob
import hashlib
import json
import platform
import re
import subprocess
import tempfile
import threading
import time
from concurrent import futures
from dataclasses import dataclass
from fnmatch import fnmatch
from importlib import metadata
from pathlib import Path

from ..config import SCALES, check_scale
from .files import read_json, remove_orphaned_temporaries, run_paths, sha256_file, write_json

REPO_ROOT = Path(__file__).resolve().parents[2]
NOTEBOOKS_DIR = REPO_ROOT / "notebooks"

# Exit statuses of the command line (documented in --help and the README).
EXIT_OK = 0
EXIT_NOTEBOOK = 1      # a cell raised, or a notebook did not write its declared outputs
EXIT_REQUEST = 2       # a bad request: unknown scale or option, --only naming nothing, ... (as argparse)
EXIT_DISK_FULL = 3     # no space left (ENOSPC/EDQUOT), in a cell or in the runner's own writes
EXIT_KERNEL_DIED = 4   # the kernel died, e.g. killed by SIGKILL (the out-of-memory killer)
EXIT_INTERRUPTED = 130  # Ctrl-C (SIGINT) or SIGTERM: the kernel was stopped
STATUS_EXIT = {"failed": EXIT_NOTEBOOK, "disk_full": EXIT_DISK_FULL,
               "kernel_died": EXIT_KERNEL_DIED, "interrupted": EXIT_INTERRUPTED}

# Declared outputs per notebook number, as templates over {run_dir}, {data_dir} and {scale} (a glob
# is allowed: it must match at least one file). They and the notebook's stamp decide whether it is
# done (see the module docstring). A notebook without an entry here is an error: the runner would
# not know when it is done.
OUTPUTS: dict[str, list[str]] = {
    "00": [
        "{data_dir}/{scale}/metaworld_mt50.hdf5",
        "{data_dir}/{scale}/robosuite_*.hdf5",
        "{run_dir}/tables/00_dataset_summary.csv",
    ],
    "01": [
        "{run_dir}/checkpoints/01_toy_flow.pt",
        "{run_dir}/tables/01_inverse_timing.csv",
    ],
    "02": [
        "{run_dir}/results/il_results.json",
        "{run_dir}/results/il_summary.json",
    ],
    "03": [
        "{run_dir}/results/nfiql_results.json",
        "{run_dir}/results/nfiql_summary.json",
    ],
    "04": [
        "{run_dir}/results/hubl_results.json",
        "{run_dir}/results/hubl_summary.json",
    ],
    "05": [
        "{run_dir}/results/distill_results.json",
        "{run_dir}/results/distill_summary.json",
        "{run_dir}/checkpoints/05_student_*.pt",
    ],
    "06": [
        "{run_dir}/results/latency.json",
        "{run_dir}/figures/06_speed_performance.png",
    ],
    "07": [
        "{run_dir}/tables/07_report.md",
        "{run_dir}/videos/07_*.mp4",
    ],
}

# What each notebook reads that another step makes, same templates. Their sha256 goes into the
# stamp, so new data reruns exactly the notebooks that read it. [] says "reads nothing"; a notebook
# without an entry is an error, so a new notebook cannot silently skip over changed data.
DATASETS = ["{data_dir}/{scale}/metaworld_mt50.hdf5", "{data_dir}/{scale}/robosuite_*.hdf5"]
INPUTS: dict[str, list[str]] = {
    "00": [],
    "01": [],
    "02": DATASETS,
    "03": DATASETS + ["{run_dir}/checkpoints/02_il_*.pt"],
    # 04: its row at the benchmark's own HUBL strength is 03's NF-IQL run, loaded
    "04": DATASETS + ["{run_dir}/checkpoints/02_il_*.pt", "{run_dir}/checkpoints/03_filtered_bc_*.pt",
                      "{run_dir}/checkpoints/03_nfiql_*.pt"],
    "05": DATASETS + ["{run_dir}/checkpoints/02_il_flow_*.pt", "{run_dir}/checkpoints/03_nfiql_*.pt"],
    # 06: the timed checkpoints, and the success rates of its speed-performance figure
    "06": ["{run_dir}/checkpoints/02_il_bc_*.pt", "{run_dir}/checkpoints/03_nfiql_*_s*.pt",
           "{run_dir}/checkpoints/05_student_*.pt", "{run_dir}/results/il_results.json",
           "{run_dir}/results/nfiql_results.json", "{run_dir}/results/distill_results.json"],
    # 07: the stages' results and summaries (its tables), 06's latency, and the policies it films
    "07": DATASETS + ["{run_dir}/results/*_results.json", "{run_dir}/results/*_summary.json",
                      "{run_dir}/results/latency.json", "{run_dir}/figures/06_speed_performance.png",
                      "{run_dir}/checkpoints/02_il_flow_*.pt",
                      "{run_dir}/checkpoints/03_nfiql_*.pt", "{run_dir}/checkpoints/05_student_*.pt"],
}

# Notebooks whose tables are wall-clock measurements: with --jobs they run alone, so that no other
# notebook's training shares their cores (01 times the inverse, 06 the policies' latency).
TIMES_CODE = {"01", "06"}

VERSIONED_PACKAGES = (
    "torch", "numpy", "metaworld", "mujoco", "robosuite", "gymnasium", "h5py", "matplotlib",
    "papermill", "jupytext", "nbclient", "jupyter_client", "ipykernel", "ipywidgets", "mediapy",
    "imageio-ffmpeg",
)

# A temporary older than this before the runner started belongs to no live writer: a file being
# written keeps a fresh modification time. The margin spares a JupyterLab kernel or a collect run
# writing into the same folders without the runner's lock.
ORPHAN_AGE_S = 60.0
# An interrupted kernel gets SIGINT (the cell raises KeyboardInterrupt, as with JupyterLab's
# interrupt button); one still running this much later is killed.
KILL_AFTER_S = 10
# How long an interrupted worker may take to stop its kernel and report before it is killed.
STOP_TIMEOUT_S = 30.0
NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


class PipelineError(Exception):
    """A problem with the request or a notebook; the message says what and where, `code` is
    the exit status (EXIT_*)."""

    def __init__(self, message: str, code: int = EXIT_REQUEST):
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class Notebook:
    number: str
    path: Path

    @property
    def name(self) -> str:
        return self.path.stem


def discover(notebooks_dir: Path | None = None) -> list[Notebook]:
    """The series in order: every notebooks/NN_*.ipynb."""
    notebooks_dir = NOTEBOOKS_DIR if notebooks_dir is None else Path(notebooks_dir)
    found = []
    for path in sorted(notebooks_dir.glob("[0-9][0-9]_*.ipynb")):
        found.append(Notebook(path.name[:2], path))
    if not found:
        raise PipelineError(f"no notebooks named NN_*.ipynb in {notebooks_dir}")
    return found


def select(notebooks: list[Notebook], only: str | None) -> list[Notebook]:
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


def write_failure(path: Path, e: OSError, context: str = "") -> PipelineError:
    """The one-line error for a failed write of the runner's own files (timings, stamps, ...)."""
    where = f" ({context})" if context else ""
    if e.errno in NO_SPACE:
        return PipelineError(f"disk full: cannot write {path}{where}: {e.strerror}", EXIT_DISK_FULL)
    return PipelineError(f"cannot write {path}{where}: {e.strerror or e}", EXIT_NOTEBOOK)


def save_json(path: Path, obj, context: str = "") -> None:
    try:
        write_json(path, obj)
    except OSError as e:
        raise write_failure(path, e, context) from None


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
    _HELD_LOCKS.add(handle.fileno())
    return handle


def release_run_dir(handle) -> None:
    _HELD_LOCKS.discard(handle.fileno())
    handle.close()


# The lock file descriptors this runner holds. Each worker inherits them (Popen's pass_fds):
# flock belongs to the open file, so a folder stays locked until the runner and every worker
# it started have exited. A runner killed outright (SIGKILL) leaves no worker working beside a
# new runner: the orphan is told to stop (PR_SET_PDEATHSIG) and holds the lock until it has.
_HELD_LOCKS: set = set()


def _expand(templates: list[str], run_dir: Path, data_dir: Path, scale: str) -> dict[str, list[Path]]:
    """Each template as {path or glob pattern: the files it names now}."""
    found = {}
    for template in templates:
        literal = template.format(run_dir=run_dir, data_dir=data_dir, scale=scale)
        if glob.has_magic(template):  # escape the folders, which may hold [ ] (pytest's tmp names)
            pattern = template.format(run_dir=glob.escape(str(run_dir)),
                                      data_dir=glob.escape(str(data_dir)), scale=scale)
            found[literal] = sorted(Path(p) for p in glob.glob(pattern))
        else:
            found[literal] = [Path(literal)]
    return found


def declared_outputs(nb: Notebook, run_dir: Path, data_dir: Path, scale: str) -> dict[str, list[Path]]:
    if nb.number not in OUTPUTS:
        raise PipelineError(
            f"{nb.path}: no declared outputs for notebook {nb.number} in "
            "romanflow_lite/tools/pipeline.py OUTPUTS; add the files it writes there")
    return _expand(OUTPUTS[nb.number], run_dir, data_dir, scale)


def declared_inputs(nb: Notebook, run_dir: Path, data_dir: Path, scale: str) -> dict[str, list[Path]]:
    if nb.number not in INPUTS:
        raise PipelineError(
            f"{nb.path}: no declared inputs for notebook {nb.number} in "
            "romanflow_lite/tools/pipeline.py INPUTS; list the datasets and checkpoints it reads "
            "there ([] if it reads none)")
    return _expand(INPUTS[nb.number], run_dir, data_dir, scale)


def missing_files(declared: dict[str, list[Path]]) -> list[str]:
    return [name for name, paths in declared.items() if not paths or not all(p.exists() for p in paths)]


def file_sha256(path: Path) -> str | None:
    """sha256 of a file, None if it does not exist. A dataset's comes from its manifest
    (`<file>.manifest.json`, written by data.write_dataset after the file) while that still
    describes the file (same size, not older), so a large HDF5 file is not read on every run."""
    try:
        size, mtime = path.stat().st_size, path.stat().st_mtime
    except FileNotFoundError:
        return None
    manifest = Path(f"{path}.manifest.json")
    try:
        info = read_json(manifest)
        if (isinstance(info, dict) and info.get("sha256") and info.get("bytes") == size
                and manifest.stat().st_mtime >= mtime):
            return info["sha256"]
    except (OSError, ValueError):  # no manifest, or a damaged one: read the file itself
        pass
    return sha256_file(path)


def identities(declared: dict[str, list[Path]]) -> dict[str, str | None]:
    """{file: sha256} for every file named; a template that names nothing maps to None."""
    ids: dict[str, str | None] = {}
    for name, paths in declared.items():
        if not paths:
            ids[name] = None
        for p in paths:
            ids[str(p)] = file_sha256(p)
    return ids


def source_sha256(path: Path) -> str:
    """sha256 of a notebook's cells (type and source) only: JupyterLab's autosave writes outputs
    and execution counts into the .ipynb, which change nothing the notebook computes."""
    try:
        cells = json.loads(path.read_text())["cells"]
        text = json.dumps([[c.get("cell_type"), "".join(c.get("source", ""))] for c in cells])
    except (ValueError, KeyError, TypeError):  # not notebook JSON: the bytes are all there is
        return sha256_file(path)
    return hashlib.sha256(text.encode()).hexdigest()


def stamp_for(nb: Notebook, scale: str, seed: int, data_dir: Path, options: dict | None = None,
              inputs: dict | None = None, configs: dict | None = None) -> dict:
    """What a finished run of `nb` depended on; a different stamp means its outputs are stale.

    configs: the package's presets resolved at `scale` (`preset_configs`), so an edit of
    config.py or sim/benchmarks.py that changes a value reruns the notebooks; every notebook's
    stamp holds all of them (a rerun reuses its checkpoints and evaluations where their own
    recorded settings still match, so this costs little and is never stale)."""
    stamp = {"scale": scale, "seed": seed, "data_dir": str(data_dir),
             "notebook_sha256": source_sha256(nb.path), "inputs": inputs or {}}
    if configs is not None:
        stamp["configs"] = configs
    if options:
        stamp["options"] = options
    return stamp


def parse_options(items: list[str] | None) -> dict:
    """`name=value` pairs (value as JSON, else as text) checked against stages.RunOptions."""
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
    """Each option's name and JSON type (stages.RunOptions.make), before any notebook runs:
    a mistyped value is a request error (exit 2) that names the option, its value and an example."""
    if options:
        from ..stages import RunOptions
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


@functools.lru_cache(maxsize=None)
def _preset_configs_json(scale: str) -> str:
    from ..sim.benchmarks import resolved_configs
    return json.dumps(resolved_configs(scale), sort_keys=True)


def preset_configs(scale: str) -> dict:
    """Every config the series runs with at `scale`, per dataset, as JSON values
    (`sim.benchmarks.resolved_configs`), read once per process."""
    return json.loads(_preset_configs_json(scale))


def is_done(outputs: dict[str, list[Path]], stamp: dict, stamp_path: Path) -> bool:
    """Outputs exist, the stamp matches, and the outputs are still what the notebook wrote
    (a dataset regenerated by hand makes notebook 00's summary table stale too)."""
    if missing_files(outputs) or not stamp_path.exists():
        return False
    try:
        done = read_json(stamp_path)
    except ValueError:  # a damaged stamp proves nothing
        return False
    if not isinstance(done, dict):
        return False
    wrote = done.pop("outputs", None)
    return done == stamp and wrote == identities(outputs)


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in VERSIONED_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def _signal_name(returncode: int | None) -> str:
    """How a process ended, from its Popen returncode (negative: killed by that signal)."""
    if returncode is None:
        return "killed (signal unknown)"
    if returncode >= 0:
        return f"exited with code {returncode}"
    try:
        name = signal.Signals(-returncode).name
    except ValueError:
        name = f"signal {-returncode}"
    return f"killed by {name}" + (" (out of memory?)" if -returncode == signal.SIGKILL else "")


# Worker processes now running (a --jobs run has several), each mapped to the reason it was told
# to stop (None while it runs normally).
_LIVE: dict = {}
_LIVE_LOCK = threading.Lock()


def stop_live_workers(reason: str) -> None:
    """SIGTERM every running worker (each stops its kernel and reports the cell it was in)."""
    with _LIVE_LOCK:
        for proc in _LIVE:
            _LIVE[proc] = reason
            if proc.poll() is None:
                proc.terminate()


def run_one(nb_path: Path, out_path: Path, parameters: dict, cwd: Path, options: dict | None = None) -> dict:
    """Execute one notebook in a worker process; return its status, wall time, peak memory and
    any error with the cell at fault.

    `options` (stages.RunOptions) reach the kernel, which inherits the worker's environment,
    as the JSON of $ROMANFLOW_OPTIONS. On Ctrl-C (KeyboardInterrupt here) the worker is told to
    stop its kernel with SIGTERM and still reports the cell it was in."""
    spec = json.dumps({"input": str(nb_path), "output": str(out_path),
                       "parameters": parameters, "cwd": str(cwd), "runner_pid": os.getpid()})
    env = {**os.environ, "ROMANFLOW_OPTIONS": json.dumps(options or {})}
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "romanflow_lite.tools.pipeline", "--_worker", spec],
                            stdout=subprocess.PIPE, text=True, env=env,  # stderr: papermill's cell bar
                            pass_fds=tuple(sorted(_HELD_LOCKS)))
    interrupted = None
    with _LIVE_LOCK:
        _LIVE[proc] = None
    try:
        stdout, _ = proc.communicate()
        interrupted = _LIVE.get(proc)  # set by stop_live_workers (a parallel run's Ctrl-C)
    except KeyboardInterrupt as e:
        interrupted = str(e) or "SIGINT"
        proc.terminate()
        try:
            stdout, _ = proc.communicate(timeout=STOP_TIMEOUT_S)
        except (KeyboardInterrupt, subprocess.TimeoutExpired):  # a second Ctrl-C, or a stuck worker
            proc.kill()  # its kernel follows: ipykernel exits when its parent is gone
            stdout, _ = proc.communicate()
    finally:
        with _LIVE_LOCK:
            _LIVE.pop(proc, None)
    wall = time.perf_counter() - start
    result = None
    for line in reversed((stdout or "").splitlines()):
        if line.startswith("ROMANFLOW_RESULT "):
            result = json.loads(line[len("ROMANFLOW_RESULT "):])
            break
    if result is None:  # the worker itself died (import error, killed for memory, ...)
        result = {"status": "kernel_died",
                  "error": f"the runner's worker process {_signal_name(proc.returncode)}"}
        if proc.returncode is not None and proc.returncode > 0:
            result = {"status": "failed", "error": f"the runner's worker process exited with code "
                      f"{proc.returncode} (see its messages above)"}
    if interrupted:  # whatever the worker saw, the user stopped it
        result["status"] = "interrupted"
        result["error"] = f"interrupted by the user ({interrupted})"
    result["wall_s"] = round(wall, 2)
    return result


# Popen objects of the kernels this worker started: after the kernel dies, its returncode says
# by which signal (jupyter_client forgets the process once it has reaped it).
_KERNELS: list = []
_STOPPING = False  # the runner asked this worker to stop (SIGTERM)


def _signal_kernels(sig: int) -> None:
    """Send `sig` to each live kernel's process group (a kernel leads its own, with whatever
    subprocesses it started)."""
    for process in _KERNELS:
        if process.poll() is None:
            try:
                os.killpg(process.pid, sig)
            except ProcessLookupError:
                pass


def _on_stop(signum, frame) -> None:
    """SIGTERM from the runner: interrupt the running cell, so papermill reports it and shuts the
    kernel down as after any error; kill the kernel if it has not stopped KILL_AFTER_S later (an
    interrupt between cells is lost). With no kernel yet there is nothing to wait for."""
    global _STOPPING
    _STOPPING = True
    if not any(p.poll() is None for p in _KERNELS):
        raise KeyboardInterrupt
    _signal_kernels(signal.SIGINT)
    signal.signal(signal.SIGALRM, lambda *_: _signal_kernels(signal.SIGKILL))
    signal.alarm(KILL_AFTER_S)


def _kernel_manager_class():
    from jupyter_client.manager import AsyncKernelManager

    class RecordingKernelManager(AsyncKernelManager):
        """nbclient's default kernel manager, remembering the kernel's process."""

        async def start_kernel(self, **kw):
            await super().start_kernel(**kw)
            process = getattr(self.provisioner, "process", None)
            if process is not None:
                _KERNELS.append(process)

    return RecordingKernelManager


def _stop_kernels() -> None:
    """Kill what is left of the kernels, when papermill's own shutdown did not get to them."""
    _signal_kernels(signal.SIGKILL)
    for process in _KERNELS:
        process.wait()


def _stop_with_runner(runner_pid: int | None) -> None:
    """Have the kernel send this worker SIGTERM (the runner's own stop, `_on_stop`) when the
    runner dies, however it dies: Linux's PR_SET_PDEATHSIG. A runner already gone stops it now."""
    try:
        import ctypes
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the lock still passes to this worker
        pass
    if runner_pid is not None and os.getppid() != runner_pid:
        os._exit(EXIT_INTERRUPTED)


def _cell_at(notebook_path: str) -> dict:
    """The cell that was running, from the partial notebook papermill wrote: the last cell it
    started (papermill sets start_time when a cell starts). {} if it cannot be read."""
    try:
        cells = json.loads(Path(notebook_path).read_text()).get("cells", [])
    except (OSError, ValueError):
        return {}
    started = [i for i, c in enumerate(cells) if c.get("metadata", {}).get("papermill", {}).get("start_time")]
    if not started:
        return {}
    cell = cells[started[-1]]
    source = "".join(cell.get("source", ""))
    return {"cell_index": started[-1], "exec_count": cell.get("execution_count"),
            "cell_first_line": next((l for l in source.splitlines() if l.strip()), "")}


def _is_no_space(text: str) -> bool:
    return "No space left on device" in text or "[Errno 28]" in text or "Disk quota exceeded" in text


def _worker(spec_json: str) -> None:
    """Inside the worker: run papermill, then report the outcome and the kernel's peak RSS."""
    import resource
    import warnings

    import papermill as pm
    from nbclient.exceptions import DeadKernelError
    from papermill.exceptions import PapermillExecutionError

    # The runner decides about Ctrl-C: the terminal's SIGINT reaches this process too, but only
    # the runner's SIGTERM stops it, so the stop happens once, here (_on_stop).
    signal.signal(signal.SIGINT, lambda *_: None)
    signal.signal(signal.SIGTERM, _on_stop)
    spec = json.loads(spec_json)
    _stop_with_runner(spec.get("runner_pid"))
    # The output is a temporary `.<name>.*.tmp` (renamed by the runner); papermill would warn.
    warnings.filterwarnings("ignore", message=r"The specified file .* does not end in one of")

    result: dict = {"status": "ok"}
    try:
        pm.execute_notebook(spec["input"], spec["output"], parameters=spec["parameters"],
                            cwd=spec["cwd"], kernel_name="python3", progress_bar=True,
                            log_output=False, kernel_manager_class=_kernel_manager_class())
    except PapermillExecutionError as e:
        first_line = next((l for l in e.source.splitlines() if l.strip()), "")
        error = f"{e.ename}: {e.evalue}"
        status = ("disk_full" if _is_no_space(error) else
                  "interrupted" if e.ename == "KeyboardInterrupt" else "failed")
        result = {"status": status, "cell_index": e.cell_index, "exec_count": e.exec_count,
                  "cell_first_line": first_line, "error": error}
    except DeadKernelError:
        process = _KERNELS[-1] if _KERNELS else None
        how = _signal_name(process.poll()) if process is not None else "killed (signal unknown)"
        result = {"status": "kernel_died", "error": f"kernel {how}", **_cell_at(spec["output"])}
    except KeyboardInterrupt:  # the runner's SIGTERM before a kernel ran; `finally` stops it
        result = {"status": "interrupted", **_cell_at(spec["output"])}
    except OSError as e:  # papermill could not save the executed notebook
        status = "disk_full" if e.errno in NO_SPACE else "failed"
        result = {"status": status, "error": f"cannot write the executed notebook: {e.strerror or e}",
                  **_cell_at(spec["output"])}
    except Exception as e:  # bad notebook JSON, a kernel that did not start, ...
        status = "kernel_died" if "Kernel died" in str(e) else "failed"
        result = {"status": status, "error": f"{type(e).__name__}: {e}", **_cell_at(spec["output"])}
    finally:
        signal.alarm(0)
        _stop_kernels()
    if _STOPPING:  # however the notebook ended meanwhile, the user stopped it
        result.update(status="interrupted", error="interrupted by the user")
    # ru_maxrss is in KiB on Linux; children = the kernel, reaped by papermill at shutdown.
    result["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1)
    print("ROMANFLOW_RESULT " + json.dumps(result), flush=True)


def _failure_message(nb: Notebook, result: dict) -> str:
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


def _keep_executed(tmp: Path, out_path: Path, failed_path: Path, ok: bool) -> str:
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


def run_pipeline(scale: str = "lite", only: str | None = None, run_dir: str | Path | None = None,
                 data_dir: str | Path = "data", seed: int = 0, force: bool = False,
                 notebooks_dir: Path | None = None, cwd: Path = REPO_ROOT,
                 options: dict | None = None, fresh: bool = False, jobs: int = 1) -> dict:
    """Run (part of) the series; return the timings record. Raises PipelineError on failure
    (its `code` is the exit status).

    options: run options of the stage layer (`stages.RunOptions`: seeds, baselines, ...), the
    operations knobs that are not notebook parameters; they are part of the stamp.
    force: re-execute the selected notebooks even if done. fresh: also delete their checkpoints
    first (implies force). jobs: notebooks run at once, each once those it reads from are done
    (`prerequisites`; 1: one after another)."""
    from tqdm.auto import tqdm

    started = time.time()
    check_scale(scale)
    if not (isinstance(jobs, int) and jobs >= 1):
        raise PipelineError(f"--jobs must be a whole number >= 1, got {jobs!r}")
    run_dir = Path(run_dir if run_dir is not None else Path("runs") / scale)
    run_dir = (cwd / run_dir) if not run_dir.is_absolute() else run_dir
    data_dir = Path(data_dir)
    data_dir = (cwd / data_dir) if not data_dir.is_absolute() else data_dir
    notebooks = select(discover(notebooks_dir), only)
    check_options(options)
    check_data_dir(data_dir, scale)
    for nb in notebooks:  # check every request before spending time on any notebook
        check_parameters_cell(nb.path)
        declared_outputs(nb, run_dir, data_dir, scale)
        declared_inputs(nb, run_dir, data_dir, scale)
    check_writable(run_dir)
    lock = lock_run_dir(run_dir)
    try:
        try:
            paths = run_paths(run_dir)
        except OSError as e:
            raise write_failure(run_dir, e, "making the run folder layout") from None
        for folder in (run_dir, data_dir / scale):
            for path in remove_orphaned_temporaries(folder, started - ORPHAN_AGE_S):
                tqdm.write(f"removed orphaned temporary {path}", file=sys.stderr)
        if fresh:
            force = True
            for nb in notebooks:
                for path in sorted(paths.checkpoints.glob(f"{nb.number}_*")):
                    path.unlink()
                    tqdm.write(f"fresh: removed checkpoint {path}", file=sys.stderr)
        return _run_series(notebooks, scale, seed, run_dir, data_dir, paths, force, cwd, options, jobs)
    finally:
        release_run_dir(lock)


def _run_series(notebooks, scale, seed, run_dir, data_dir, paths, force, cwd, options, jobs=1) -> dict:
    from tqdm.auto import tqdm

    timings_path = run_dir / "timings.json"
    try:
        record = read_json(timings_path) if timings_path.exists() else {}
    except ValueError:  # damaged: start a new record rather than refuse to run
        record = {}
    record.update({"scale": scale, "seed": seed, "versions": package_versions(),
                   "torch_threads": _torch_threads(), "cpu_count": os.cpu_count(), "jobs": jobs})
    record.setdefault("notebooks", {})

    bar = tqdm(notebooks, desc=f"pipeline ({scale})", unit="notebook")
    run = lambda nb, threads=None: _run_notebook(nb, record, scale, seed, run_dir, data_dir, paths,
                                                 force, cwd, options, threads)
    if jobs > 1:
        try:
            _run_parallel(notebooks, run, jobs, bar)
        finally:
            bar.close()  # before the error line, so that it is the last line on the terminal
    else:
        for nb in bar:
            bar.set_postfix_str(nb.name)
            try:
                run(nb)
            except KeyboardInterrupt as e:  # outside the worker (hashing inputs, saving): record it
                _record_interrupted(record, nb, timings_path)
                raise PipelineError(f"interrupted by the user ({e or 'SIGINT'}) at notebook "
                                    f"{nb.path.name}, outside its cells", EXIT_INTERRUPTED) from None
    save_json(timings_path, record, "at the end of the run")
    return record


def _record_interrupted(record: dict, nb, timings_path: Path) -> None:
    entry = record["notebooks"].get(nb.name, {})
    if entry.get("status") == "running":
        entry.update({"status": "interrupted", "ok": False})
        try:
            write_json(timings_path, record)
        except OSError:
            pass  # the interruption is the news


def depends_on(later: Notebook, earlier: Notebook) -> bool:
    """`later` reads what `earlier` makes: a checkpoint named by `earlier`'s number
    (checkpoints/NN_*), or a file one of `earlier`'s declared outputs names."""
    for wanted in INPUTS.get(later.number, []):
        if f"/checkpoints/{earlier.number}_" in wanted:
            return True
        if any(fnmatch(made, wanted) or fnmatch(wanted, made) for made in OUTPUTS.get(earlier.number, [])):
            return True
    return False


def prerequisites(notebooks: list[Notebook]) -> dict[str, list[str]]:
    """For each selected notebook, the earlier selected notebooks it must wait for (one not
    selected is taken as done, as in a sequential run)."""
    return {b.name: [a.name for a in notebooks if a.number < b.number and depends_on(b, a)]
            for b in notebooks}


def _run_parallel(notebooks, run, jobs: int, bar) -> None:
    """Run up to `jobs` notebooks at once, each as soon as the notebooks it reads from are done
    (`prerequisites`), in series order otherwise; a TIMES_CODE notebook runs alone. A notebook
    that shares the CPU with others gets an equal share of its threads (TORCH_THREADS). After a
    failure nothing new starts; the running ones finish, and the first failure is raised."""
    needs = prerequisites(notebooks)
    pending, running, finished, failure = list(notebooks), {}, set(), None
    share = max(1, (os.cpu_count() or 1) // jobs)

    def startable(nb, busy):
        if any(d not in finished for d in needs[nb.name]):
            return False
        return not busy or (nb.number not in TIMES_CODE and
                            not any(r.number in TIMES_CODE for r in busy))

    with futures.ThreadPoolExecutor(max_workers=jobs) as pool:
        try:
            while pending or running:
                if failure is None:
                    for nb in list(pending):
                        busy = list(running.values())
                        if len(busy) >= jobs or not startable(nb, busy):
                            continue
                        # alone now and nothing could join it: all threads; else its share
                        others = [o for o in pending if o is not nb and startable(o, busy + [nb])]
                        alone = not busy and (nb.number in TIMES_CODE or not others)
                        pending.remove(nb)
                        running[pool.submit(run, nb, None if alone else share)] = nb
                        bar.set_postfix_str(", ".join(n.name for n in running.values()))
                if not running:  # a failure, or nothing can start (cannot happen: deps are earlier)
                    break
                done, _ = futures.wait(running, return_when=futures.FIRST_COMPLETED)
                for fut in done:
                    nb = running.pop(fut)
                    try:
                        fut.result()
                        finished.add(nb.name)
                        bar.update(1)
                    except PipelineError as e:
                        failure = failure or e
        except KeyboardInterrupt as e:
            reason = f"interrupted by the user ({e or 'SIGINT'})"
            stop_live_workers(reason)
            stopped = []  # each running notebook's own report: the cell it was stopped in
            for fut in running:
                try:
                    fut.result()
                except PipelineError as err:
                    stopped.append(err)
            raise (stopped[0] if stopped else PipelineError(
                f"{reason} while running " + ", ".join(nb.path.name for nb in running.values()),
                EXIT_INTERRUPTED)) from None
    if failure is not None:
        raise failure


def _run_notebook(nb, record, scale, seed, run_dir, data_dir, paths, force, cwd, options,
                  threads: int | None = None) -> None:
    """Skip `nb` if done, else run it and record the outcome; raise PipelineError on a fault.
    threads: TORCH_THREADS for a notebook that declares it (a parallel run's share of the CPU)."""
    with _RECORD_LOCK:  # a --jobs run records several notebooks in one timings.json
        ready = _prepare_notebook(nb, record, scale, seed, run_dir, data_dir, paths, force, options)
    if ready is None:
        return
    stamp, stamp_path, tmp, out_path, failed_path = ready
    parameters = {"SCALE": scale, "SEED": seed, "RUN_DIR": str(run_dir), "DATA_DIR": str(data_dir)}
    if threads is not None and declares(nb.path, "TORCH_THREADS"):
        parameters["TORCH_THREADS"] = threads
    result = run_one(nb.path, tmp, parameters, cwd, options)
    with _RECORD_LOCK:
        _finish_notebook(nb, record, result, stamp, stamp_path, tmp, out_path, failed_path,
                         run_dir, data_dir, scale, threads)


_RECORD_LOCK = threading.RLock()


def declares(nb_path: Path, name: str) -> bool:
    """Whether the notebook's parameters cell defines `name`."""
    return re.search(rf"^{name}\s*=", parameters_source(nb_path), re.M) is not None


def _prepare_notebook(nb, record, scale, seed, run_dir, data_dir, paths, force, options):
    """The stamp check, then the record's `running` entry and the executed copy's temporary;
    None when `nb` is done and skipped."""
    from tqdm.auto import tqdm

    timings_path = run_dir / "timings.json"
    # Inputs are read now, after the notebooks before this one ran: their new outputs count.
    outputs = declared_outputs(nb, run_dir, data_dir, scale)
    inputs = identities(declared_inputs(nb, run_dir, data_dir, scale))
    stamp = stamp_for(nb, scale, seed, data_dir, options, inputs, preset_configs(scale))
    stamp_path = paths.notebooks / f"{nb.name}.done.json"
    if not force and is_done(outputs, stamp, stamp_path):
        tqdm.write(f"skip {nb.name}: done with these settings and inputs (use --force to rerun)",
                   file=sys.stderr)
        record["notebooks"].setdefault(nb.name, {})["skipped_last_run"] = True
        return
    stamp_path.unlink(missing_ok=True)
    out_path = paths.notebooks / nb.path.name
    failed_path = paths.notebooks / f"{nb.name}.failed.ipynb"
    # Before it runs, timings.json says so: a runner killed outright leaves "running",
    # never the previous run's "ok".
    entry = {"status": "running", "ok": False, "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
             "skipped_last_run": False}
    record["notebooks"][nb.name] = entry
    save_json(timings_path, record, f"before running {nb.path.name}")
    try:  # papermill saves after every cell; it writes a temporary renamed into place
        fd, tmp = tempfile.mkstemp(prefix=f".{out_path.name}.", suffix=".tmp", dir=out_path.parent)
        os.close(fd)
    except OSError as e:
        raise write_failure(out_path, e, f"the executed copy of {nb.path.name}") from None
    return stamp, stamp_path, Path(tmp), out_path, failed_path


def _finish_notebook(nb, record, result, stamp, stamp_path, tmp, out_path, failed_path,
                     run_dir, data_dir, scale, threads) -> None:
    """Record a run's outcome, keep its executed copy and write its stamp."""
    from tqdm.auto import tqdm

    timings_path = run_dir / "timings.json"
    entry = record["notebooks"][nb.name]
    status = result["status"]
    outputs = declared_outputs(nb, run_dir, data_dir, scale)  # again: a glob names what was written
    if status == "ok" and missing_files(outputs):
        status = result["status"] = "failed"
        result["error"] = ("ran but did not write its declared outputs: "
                           + ", ".join(missing_files(outputs)))
    entry.update({"status": status, "ok": status == "ok", "wall_s": result["wall_s"],
                  "peak_rss_mb": result.get("peak_rss_mb"),
                  "finished": time.strftime("%Y-%m-%dT%H:%M:%S")})
    if threads is not None:
        entry["torch_threads"] = threads  # its share in a --jobs run
    if status != "ok":
        entry.update({k: result[k] for k in ("cell_index", "cell_first_line", "error") if k in result})
    message = _failure_message(nb, result) if status != "ok" else ""
    try:
        message += _keep_executed(tmp, out_path, failed_path, status == "ok")
        save_json(timings_path, record, f"after running {nb.path.name}")
        if status == "ok":
            stamp["outputs"] = identities(declared_outputs(nb, run_dir, data_dir, scale))
            save_json(stamp_path, stamp, f"the stamp of {nb.path.name}")
    except (OSError, PipelineError) as e:
        tmp.unlink(missing_ok=True)
        if isinstance(e, OSError):
            e = write_failure(out_path, e, f"the executed copy of {nb.path.name}")
        if status == "ok":  # the notebook ran, but its results could not be recorded
            raise PipelineError(f"notebook {nb.path.name} ran, but {e}", e.code) from None
        message += f"; also {e}"  # the notebook's own failure comes first
    if status != "ok":
        raise PipelineError(message, STATUS_EXIT[status])
    tqdm.write(f"done {nb.name}: {result['wall_s']:.1f} s, peak {result.get('peak_rss_mb')} MB",
               file=sys.stderr)


def _torch_threads() -> int | None:
    try:
        import torch
        return torch.get_num_threads()
    except ImportError:
        return None


EPILOG = """\
skipping: a notebook is skipped when its outputs exist and its stamp matches: scale, seed, data
  folder, --option values, notebook source, the presets resolved at the scale (config.py and
  sim/benchmarks.py), and the sha256 of what it reads (INPUTS in
  romanflow_lite/tools/pipeline.py: the datasets, 02's checkpoints for 03). New data reruns the
  notebooks that read it, and what reads their new outputs; unrelated notebooks stay skipped.
--force   re-executes the selected notebooks; training is resumable and deterministic, so finished
          checkpoints are reused unless their recorded inputs changed.
--fresh   deletes the selected notebooks' checkpoints (RUN_DIR/checkpoints/<NN>_*) first, then
          re-executes them: everything retrains.

exit status:
  0    every selected notebook is done
  1    a notebook failed (a cell raised, or its declared outputs are missing)
  2    bad request (unknown scale or option, --only naming nothing, a run folder in use, ...)
  3    disk full (in a cell, or writing the executed notebook, timings.json or a stamp)
  4    the kernel died (killed by a signal; SIGKILL usually means out of memory)
  130  interrupted (Ctrl-C or SIGTERM); the kernel is stopped, timings.json says "interrupted"
"""


def _interrupt(signum, frame):
    """SIGTERM (and SIGINT) as KeyboardInterrupt naming the signal, so both stop the kernel."""
    raise KeyboardInterrupt(signal.Signals(signum).name)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--_worker"]:
        _worker(argv[1])
        return 0
    parser = argparse.ArgumentParser(prog="python -m romanflow_lite.tools.pipeline",
                                     description="Run the notebook series with papermill.",
                                     epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scale", default="lite",
                        help=f"one of {', '.join(SCALES)} (default lite)")
    parser.add_argument("--only", help="comma-separated notebook numbers, e.g. 02,03")
    parser.add_argument("--run-dir", help="output folder (default runs/<scale>)")
    parser.add_argument("--data-dir", default="data", help="dataset folder (default data)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--force", action="store_true",
                        help="re-execute the selected notebooks even if done (checkpoints are reused)")
    parser.add_argument("--fresh", action="store_true",
                        help="delete the selected notebooks' checkpoints first, then re-execute them")
    parser.add_argument("--jobs", type=int, default=1,
                        help="notebooks run at once, each once the notebooks it reads from are done "
                             "(e.g. 04 and 05 together after 03; 01 and 06 time code and run alone); "
                             "each then gets its share of the CPU as TORCH_THREADS (default 1)")
    parser.add_argument("--option", action="append", metavar="NAME=VALUE",
                        help="a stage run option (romanflow_lite.stages.RunOptions), e.g. "
                             "seeds=[1,2], baselines=false, skip_evaluated=true, tasks=[\"lift\"], "
                             "benchmarks=[\"metaworld\"]")
    args = parser.parse_args(argv)
    try:
        check_scale(args.scale)
        options = parse_options(args.option)  # imports torch: still under the early handler
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, _interrupt)
        run_pipeline(scale=args.scale, only=args.only, run_dir=args.run_dir,
                     data_dir=args.data_dir, seed=args.seed, force=args.force, fresh=args.fresh,
                     options=options, jobs=args.jobs)
    except PipelineError as e:
        print("pipeline: error: " + " ".join(str(e).split("\n")), file=sys.stderr)
        return e.code
    except ValueError as e:
        print(f"pipeline: error: {e}", file=sys.stderr)
        return EXIT_REQUEST
    except KeyboardInterrupt as e:  # between notebooks: nothing was running
        print(f"pipeline: error: interrupted by the user ({e or 'SIGINT'}) between notebooks",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
