"""Run the notebook series headless with papermill: `python -m romanflow_lite.tools.pipeline`.

    python -m romanflow_lite.tools.pipeline --scale smoke|lite|full [--only 00,01] [--run-dir DIR]
                                            [--data-dir DIR] [--seed N] [--force]
                                            [--option NAME=VALUE ...]

Notebooks run in order (00, 01, ...), each with the parameters SCALE, SEED, RUN_DIR and
DATA_DIR injected by papermill and the repository root as working directory. The executed copy
of each notebook lands in RUN_DIR/notebooks/. A notebook is skipped (unless --force) when its
declared outputs (OUTPUTS below) all exist and its stamp RUN_DIR/notebooks/<name>.done.json says
it last finished without error under the same scale, seed, data folder, run options and
notebook source, and no notebook before it ran in this invocation (a rerun upstream makes
everything after it stale). `--option` sets the stage layer's run options (`stages.RunOptions`:
which seeds, baselines on or off, keep already evaluated rows), the operations knobs that are
not notebook parameters. On failure the runner stops, names the notebook and the failing cell, and keeps the partially executed notebook. RUN_DIR/timings.json records each
notebook's wall time and peak memory, and the package versions used.

Each notebook runs in a worker subprocess of its own, so that the peak resident memory of its
kernel (a grandchild) can be read exactly from getrusage(RUSAGE_CHILDREN) once the kernel is
reaped, instead of being sampled.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

from ..config import SCALES, check_scale
from .files import read_json, run_paths, write_json

REPO_ROOT = Path(__file__).resolve().parents[2]
NOTEBOOKS_DIR = REPO_ROOT / "notebooks"

# Declared outputs per notebook number, as templates over {run_dir}, {data_dir} and {scale}.
# They and the notebook's stamp decide whether it is done (see the module docstring). A notebook in
# notebooks/ without an entry here is an error: the runner would not know when it is done.
OUTPUTS: dict[str, list[str]] = {
    "00": [
        "{data_dir}/{scale}/metaworld_mt50.hdf5",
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
}

VERSIONED_PACKAGES = (
    "torch", "numpy", "metaworld", "mujoco", "robosuite", "gymnasium", "h5py", "matplotlib",
    "papermill", "jupytext", "nbclient", "jupyter_client", "ipykernel", "ipywidgets", "mediapy",
    "imageio-ffmpeg",
)


class PipelineError(Exception):
    """A problem with the request or a notebook; the message says what and where."""


@dataclass(frozen=True)
class Notebook:
    number: str
    path: Path

    @property
    def name(self) -> str:
        return self.path.stem


def discover(notebooks_dir: Path = NOTEBOOKS_DIR) -> list[Notebook]:
    """The series in order: every notebooks/NN_*.ipynb."""
    found = []
    for path in sorted(Path(notebooks_dir).glob("[0-9][0-9]_*.ipynb")):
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


def check_parameters_cell(path: Path) -> None:
    """The first code cell must be tagged `parameters` and define SCALE, SEED and RUN_DIR."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise PipelineError(f"{path}: cannot read notebook ({e})") from None
    code = [c for c in doc.get("cells", []) if c.get("cell_type") == "code"]
    if not code or "parameters" not in code[0].get("metadata", {}).get("tags", []):
        raise PipelineError(
            f"{path}: the first code cell is not tagged 'parameters'; papermill could not inject "
            "SCALE, SEED and RUN_DIR (tag it with `# %% tags=[\"parameters\"]` in the .py file)")
    source = "".join(code[0].get("source", ""))
    missing = [name for name in ("SCALE", "SEED", "RUN_DIR")
               if not re.search(rf"^{name}\s*=", source, re.M)]
    if missing:
        raise PipelineError(f"{path}: the parameters cell does not define {', '.join(missing)}")


def check_writable(run_dir: Path) -> None:
    """Fail early, not after an hour of training, if results could not be saved."""
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        probe = run_dir / f".write-probe-{os.getpid()}"
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        raise PipelineError(f"run folder {run_dir} is not writable: {e.strerror or e}") from None


def declared_outputs(nb: Notebook, run_dir: Path, data_dir: Path, scale: str) -> list[Path]:
    if nb.number not in OUTPUTS:
        raise PipelineError(
            f"{nb.path}: no declared outputs for notebook {nb.number} in "
            "romanflow_lite/tools/pipeline.py OUTPUTS; add the files it writes there")
    return [Path(t.format(run_dir=run_dir, data_dir=data_dir, scale=scale)) for t in OUTPUTS[nb.number]]


def stamp_for(nb: Notebook, scale: str, seed: int, data_dir: Path, options: dict | None = None) -> dict:
    """What a finished run of `nb` depended on; a different stamp means its outputs are stale."""
    stamp = {"scale": scale, "seed": seed, "data_dir": str(data_dir),
             "notebook_sha256": hashlib.sha256(nb.path.read_bytes()).hexdigest()}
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
    if options:
        from ..stages import RunOptions
        try:
            RunOptions.make(**options)
        except (TypeError, ValueError) as e:
            raise PipelineError(f"--option: {e}") from None
    return options


def is_done(nb: Notebook, outputs: list[Path], stamp: dict, stamp_path: Path) -> bool:
    if not all(p.exists() for p in outputs) or not stamp_path.exists():
        return False
    try:
        return read_json(stamp_path) == stamp
    except ValueError:  # a damaged stamp proves nothing
        return False


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in VERSIONED_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def run_one(nb_path: Path, out_path: Path, parameters: dict, cwd: Path, options: dict | None = None) -> dict:
    """Execute one notebook in a worker process; return wall time, peak memory and any error.

    `options` (stages.RunOptions) reach the kernel, which inherits the worker's environment,
    as the JSON of $ROMANFLOW_OPTIONS."""
    spec = json.dumps({"input": str(nb_path), "output": str(out_path),
                       "parameters": parameters, "cwd": str(cwd)})
    env = {**os.environ, "ROMANFLOW_OPTIONS": json.dumps(options or {})}
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "romanflow_lite.tools.pipeline", "--_worker", spec],
                          stdout=subprocess.PIPE, text=True, env=env)  # stderr: papermill's cell bar
    wall = time.perf_counter() - start
    result = None
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith("ROMANFLOW_RESULT "):
            result = json.loads(line[len("ROMANFLOW_RESULT "):])
            break
    if result is None:  # the worker itself died (import error, killed for memory, ...)
        result = {"ok": False, "error": f"worker exited with code {proc.returncode} "
                  f"(see its messages above): {proc.stdout[-2000:]}"}
    result["wall_s"] = round(wall, 2)
    return result


def _worker(spec_json: str) -> None:
    """Inside the worker: run papermill, then report the kernel's peak RSS."""
    import resource

    import papermill as pm
    from papermill.exceptions import PapermillExecutionError

    spec = json.loads(spec_json)
    result: dict = {"ok": True}
    try:
        pm.execute_notebook(spec["input"], spec["output"], parameters=spec["parameters"],
                            cwd=spec["cwd"], kernel_name="python3", progress_bar=True,
                            log_output=False)
    except PapermillExecutionError as e:
        first_line = next((l for l in e.source.splitlines() if l.strip()), "")
        result = {"ok": False, "cell_index": e.cell_index, "exec_count": e.exec_count,
                  "cell_first_line": first_line, "error": f"{e.ename}: {e.evalue}"}
    except Exception as e:  # kernel died, bad notebook JSON, ...
        result = {"ok": False, "error": f"{type(e).__name__}: {e}"}
    # ru_maxrss is in KiB on Linux; children = the kernel, reaped by papermill at shutdown.
    result["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1)
    print("ROMANFLOW_RESULT " + json.dumps(result), flush=True)


def run_pipeline(scale: str = "lite", only: str | None = None, run_dir: str | Path | None = None,
                 data_dir: str | Path = "data", seed: int = 0, force: bool = False,
                 notebooks_dir: Path = NOTEBOOKS_DIR, cwd: Path = REPO_ROOT,
                 options: dict | None = None) -> dict:
    """Run (part of) the series; return the timings record. Raises PipelineError on failure.

    options: run options of the stage layer (`stages.RunOptions`: seeds, baselines, ...), the
    operations knobs that are not notebook parameters; they are part of the stamp."""
    from tqdm.auto import tqdm

    check_scale(scale)
    run_dir = Path(run_dir if run_dir is not None else Path("runs") / scale)
    run_dir = (cwd / run_dir) if not run_dir.is_absolute() else run_dir
    data_dir = Path(data_dir)
    data_dir = (cwd / data_dir) if not data_dir.is_absolute() else data_dir
    notebooks = select(discover(notebooks_dir), only)
    for nb in notebooks:  # check every request before spending time on any notebook
        check_parameters_cell(nb.path)
        declared_outputs(nb, run_dir, data_dir, scale)
    check_writable(run_dir)
    paths = run_paths(run_dir)

    timings_path = run_dir / "timings.json"
    record = read_json(timings_path) if timings_path.exists() else {}
    record.update({"scale": scale, "seed": seed, "versions": package_versions(),
                   "torch_threads": _torch_threads(), "cpu_count": os.cpu_count()})
    record.setdefault("notebooks", {})
    parameters = {"SCALE": scale, "SEED": seed, "RUN_DIR": str(run_dir), "DATA_DIR": str(data_dir)}

    bar = tqdm(notebooks, desc=f"pipeline ({scale})", unit="notebook")
    upstream_ran = False
    for nb in bar:
        bar.set_postfix_str(nb.name)
        outputs = declared_outputs(nb, run_dir, data_dir, scale)
        stamp = stamp_for(nb, scale, seed, data_dir, options)
        stamp_path = paths.notebooks / f"{nb.name}.done.json"
        if not force and not upstream_ran and is_done(nb, outputs, stamp, stamp_path):
            tqdm.write(f"skip {nb.name}: done with these settings (use --force to rerun)",
                       file=sys.stderr)
            record["notebooks"].setdefault(nb.name, {})["skipped_last_run"] = True
            continue
        upstream_ran = True
        stamp_path.unlink(missing_ok=True)
        out_path = paths.notebooks / nb.path.name
        result = run_one(nb.path, out_path, parameters, cwd, options)
        entry = {"wall_s": result["wall_s"], "peak_rss_mb": result.get("peak_rss_mb"),
                 "ok": result["ok"], "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
                 "skipped_last_run": False}
        record["notebooks"][nb.name] = entry
        write_json(timings_path, record)
        if not result["ok"]:
            where = ""
            if "cell_index" in result:
                where = (f" in cell {result['cell_index']} of the executed notebook (In "
                         f"[{result['exec_count']}], starting "
                         f"{result['cell_first_line']!r})")
            raise PipelineError(f"notebook {nb.path.name} failed{where}: {result['error']}\n"
                                f"partially executed notebook kept at {out_path}")
        missing = [str(p) for p in outputs if not p.exists()]
        if missing:
            raise PipelineError(f"notebook {nb.path.name} ran but did not write its declared "
                                f"outputs: {', '.join(missing)}")
        write_json(stamp_path, stamp)
        tqdm.write(f"done {nb.name}: {result['wall_s']:.1f} s, peak {result.get('peak_rss_mb')} MB", file=sys.stderr)
    write_json(timings_path, record)
    return record


def _torch_threads() -> int | None:
    try:
        import torch
        return torch.get_num_threads()
    except ImportError:
        return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--_worker"]:
        _worker(argv[1])
        return 0
    parser = argparse.ArgumentParser(prog="python -m romanflow_lite.tools.pipeline",
                                     description="Run the notebook series with papermill.")
    parser.add_argument("--scale", default="lite",
                        help=f"one of {', '.join(SCALES)} (default lite)")
    parser.add_argument("--only", help="comma-separated notebook numbers, e.g. 02,03")
    parser.add_argument("--run-dir", help="output folder (default runs/<scale>)")
    parser.add_argument("--data-dir", default="data", help="dataset folder (default data)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--force", action="store_true", help="rerun notebooks whose outputs exist")
    parser.add_argument("--option", action="append", metavar="NAME=VALUE",
                        help="a stage run option (romanflow_lite.stages.RunOptions), e.g. "
                             "seeds=[1,2], baselines=false, skip_evaluated=true, tasks=[\"lift\"]")
    args = parser.parse_args(argv)
    try:
        check_scale(args.scale)
        run_pipeline(scale=args.scale, only=args.only, run_dir=args.run_dir,
                     data_dir=args.data_dir, seed=args.seed, force=args.force,
                     options=parse_options(args.option))
    except (PipelineError, ValueError) as e:
        print(f"pipeline: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
