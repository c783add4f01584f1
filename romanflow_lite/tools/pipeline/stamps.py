"""Stamps: what a finished notebook depended on, and the done/skip decision.

A notebook is skipped when its declared outputs (`Notebook.declared_outputs` in
romanflow_lite/series.py) all exist and its stamp RUN_DIR/notebooks/<name>.done.json says it last
finished without error under the same scale, seed, data folder, run options, notebook source,
presets (every config of config.py and sim/benchmarks.py resolved at the scale: `preset_configs`)
and inputs (`Notebook.declared_inputs`: the datasets and checkpoints it reads, by sha256), and its
outputs are still the files it wrote. A changed input reruns the notebooks that read it, and
through their changed outputs the ones that read those; unrelated notebooks stay skipped.
Declared paths are templates over {run_dir}, {data_dir} and {scale}; a glob must match at least
one file.

timings.json records the package versions a run used (`package_versions`).
"""
from __future__ import annotations

import functools
import glob
import hashlib
import json
import platform
from importlib import metadata
from pathlib import Path

from ...base.files import read_json, sha256_file
from .request import NotebookFile, Run

VERSIONED_PACKAGES = (
    "torch", "numpy", "metaworld", "mujoco", "robosuite", "gymnasium", "h5py", "matplotlib",
    "papermill", "jupytext", "nbclient", "jupyter_client", "ipykernel", "ipywidgets", "mediapy",
    "imageio-ffmpeg",
)


def expand(templates: list[str], run: Run) -> dict[str, list[Path]]:
    """Each template as {path or glob pattern: the files it names now}."""
    found = {}
    for template in templates:
        literal = template.format(run_dir=run.run_dir, data_dir=run.data_dir, scale=run.scale)
        if glob.has_magic(template):  # escape the folders, which may hold [ ] (pytest's tmp names)
            pattern = template.format(run_dir=glob.escape(str(run.run_dir)),
                                      data_dir=glob.escape(str(run.data_dir)), scale=run.scale)
            found[literal] = sorted(Path(p) for p in glob.glob(pattern))
        else:
            found[literal] = [Path(literal)]
    return found


def declared_outputs(run: Run, nb: NotebookFile) -> dict[str, list[Path]]:
    return expand(run.declared(nb).declared_outputs, run)


def declared_inputs(run: Run, nb: NotebookFile) -> dict[str, list[Path]]:
    return expand(run.declared(nb).declared_inputs, run)


def missing_files(declared: dict[str, list[Path]]) -> list[str]:
    return [name for name, paths in declared.items() if not paths or not all(p.exists() for p in paths)]


def file_sha256(path: Path) -> str | None:
    """sha256 of a file, None if it does not exist. A dataset's comes from its manifest
    (`<file>.manifest.json`, written by datasets.write_dataset after the file) while that still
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


def stamp_for(run: Run, nb: NotebookFile, inputs: dict | None = None) -> dict:
    """What a finished run of `nb` depended on; a different stamp means its outputs are stale.

    It holds the package's presets resolved at the scale (`preset_configs`), so an edit of
    config.py or sim/benchmarks.py that changes a value reruns the notebooks; every notebook's
    stamp holds all of them (a rerun reuses its checkpoints and evaluations where their own
    recorded settings still match, so this costs little and is never stale)."""
    stamp = {"scale": run.scale, "seed": run.seed, "data_dir": str(run.data_dir),
             "notebook_sha256": source_sha256(nb.path), "inputs": inputs or {},
             "configs": preset_configs(run.scale)}
    if run.options:
        stamp["options"] = run.options
    if run.reference:
        stamp["reference"] = True
    return stamp


def stamp_path(run: Run, nb: NotebookFile) -> Path:
    return run.paths.notebooks / f"{nb.name}.done.json"


@functools.lru_cache(maxsize=None)
def _preset_configs_json(scale: str) -> str:
    from ...sim.benchmarks import resolved_configs
    return json.dumps(resolved_configs(scale), sort_keys=True)


def preset_configs(scale: str) -> dict:
    """Every config the series runs with at `scale`, per dataset, as JSON values
    (`sim.benchmarks.resolved_configs`), read once per process."""
    return json.loads(_preset_configs_json(scale))


def is_done(outputs: dict[str, list[Path]], stamp: dict, path: Path) -> bool:
    """Outputs exist, the stamp matches the one at `path`, and the outputs are still what the
    notebook wrote (a dataset regenerated by hand makes notebook 00's summary table stale too)."""
    if missing_files(outputs) or not path.exists():
        return False
    try:
        done = read_json(path)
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


def torch_threads() -> int | None:
    """torch's thread count in the runner (timings.json), None without torch."""
    try:
        import torch
        return torch.get_num_threads()
    except ImportError:
        return None
