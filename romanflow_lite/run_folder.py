"""The run folder of one notebook: its settings, datasets, checkpoint names, upstream checks,
provenance, summaries and tables.

    folder = RunFolder("03", SCALE, SEED, RUN_DIR, DATA_DIR, BENCHMARKS, threads=TORCH_THREADS)
    for name in folder.names:                          # "metaworld", "robosuite/lift", ...
        data = folder.data(name, val_fraction)         # train/val windows D_H (prepare.py)
        il_ckpt = folder.upstream(series.IL_FLOW, name, seed)  # notebook 02's, or an error naming 02
        ckpt = folder.checkpoint(series.NFIQL, name, seed)
    folder.save_summary(summary)                       # results/nfiql_summary.json

A dataset name is a benchmark ("metaworld": one multitask dataset) or a benchmark and task
("robosuite/lift": one dataset and one network per task), as the benchmark record says; every
per-benchmark number (chunk length, steps, discount, evaluation episodes) comes from the record
(`sim/benchmarks.py`) through `folder.config`. File names come from the series manifest
(`series.py`); evaluation is `evaluator.py`'s.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Callable, Sequence

import torch

from . import series, shipped
from .base.files import (load_checkpoint, locked, project_path, read_json, run_paths, sha256_file, write_json,
                         write_text)
from .base import results as res
from .config import CollectConfig, EvalConfig, FlowConfig, ILConfig, check_scale
from .datasets import Dataset, load_dataset, manifest_path
from .prepare import TrainingData, prepare
from .run_options import RunOptions
from .sim import collect
from .sim.benchmarks import BENCHMARKS, Benchmark, benchmark, of_dataset, result_groups


REFERENCE_MODES = (False, True, "upstream")


def check_reference(reference) -> bool | str:
    """A notebook's REFERENCE parameter: False (train and read the run folder's own), True (the
    reference's shipped models, upstream and this stage's own) or "upstream" (shipped upstream
    models, this stage trained)."""
    if type(reference).__name__ == "bool_":  # numpy's, from a widget or an array
        reference = bool(reference)
    if reference not in REFERENCE_MODES or isinstance(reference, (int, float)) and not isinstance(reference, bool):
        raise ValueError(f"REFERENCE must be one of {REFERENCE_MODES}, got {reference!r}")
    return reference


def reference_sample(episodes_per_task: int) -> int:
    """Episodes per task a reference-mode notebook replays: the first tenth (at least one)."""
    return max(1, episodes_per_task // 10)


class RunFolder:
    """One notebook's view of a run: scale, seed, folders, datasets and the files it writes."""

    def __init__(self, notebook: str, scale: str, seed: int, run_dir, data_dir,
                 benchmarks: Sequence[str] | None = None, options: RunOptions | None = None,
                 threads: int | None = None, reference: bool | str = False):
        if threads is not None:
            torch.set_num_threads(int(threads))
        self.notebook = series.notebook(notebook)
        self.scale, self.seed = check_scale(scale), int(seed)
        self.paths = run_paths(run_dir)
        self.data_dir = project_path(data_dir)  # relative: from the project root, in Lab too
        self.options = RunOptions.from_env() if options is None else options
        self.reference = check_reference(reference)
        self.installed: list[str] = []  # shipped checkpoints this notebook copied into the run
        if self.reference and self.seed != shipped.SEED:
            raise ValueError(f"RunFolder: reference mode replays the reference's runs, made with SEED "
                             f"{shipped.SEED} (its data split); got SEED {self.seed}")
        self._check_mode()
        if self.reference:  # the shipped models only: no row whose network is not shipped
            self.options = dataclasses.replace(self.options, baselines=False, control_benchmarks=(),
                                               ablation_benchmarks=())
        self.benchmarks = [benchmark(b) for b in (benchmarks or list(BENCHMARKS))]
        if self.options.benchmarks is not None:  # e.g. a MetaWorld-only run of the whole series
            keep = {benchmark(b).name for b in self.options.benchmarks}
            self.benchmarks = [b for b in self.benchmarks if b.name in keep]
        if not self.benchmarks:
            raise ValueError(f"RunFolder: no benchmark selected (notebook: {list(benchmarks or BENCHMARKS)}, "
                             f"run option benchmarks: {self.options.benchmarks})")
        self.names = [n for b in self.benchmarks for n in self._dataset_names(b)]
        if self.reference:
            if not shipped.available(self.scale):
                raise FileNotFoundError(
                    f"RunFolder: reference mode, but the {self.scale} reference ships no checkpoints "
                    f"(none under {shipped.reference_root()}/{self.scale}/*/checkpoints/); run with "
                    "REFERENCE = False to train")
            self.names = [n for n in self.names if n in shipped.SHIPPED]
            if not self.names:
                raise ValueError(f"RunFolder: reference mode, but none of {[b.name for b in self.benchmarks]} "
                                 f"has shipped models (shipped.SHIPPED: {sorted(shipped.SHIPPED)})")
        self.consumed: dict[str, str] = {}  # what this run read, by sha256 (for the summaries)
        self.started = time.perf_counter()
        self._datasets: dict[str, Dataset] = {}
        self._data: dict = {}

    def _check_mode(self) -> None:
        """A run folder holds one mode: reference-mode rows (a tenth of the episodes, shipped
        models) never merge into a run's own, nor the other way round. The first notebook to
        write results marks the folder (reference_mode.json)."""
        marker = self.paths.root / "reference_mode.json"
        mode = read_json(marker)["reference"] if marker.exists() else None
        if mode is None and any(self.paths.results.glob("*_results.json")):
            mode = False  # a folder from before the marker: a run's own
        if mode is not None and mode != self.reference:
            want = "runs/<scale>-reference" if self.reference else "runs/<scale>"
            raise ValueError(f"{self.paths.root}: a run folder of REFERENCE = {mode!r}, asked for REFERENCE = "
                             f"{self.reference!r}; use another RUN_DIR (e.g. {want}) so that the rows "
                             "of the two modes do not mix")
        if mode is None:
            write_json(marker, {"reference": self.reference})

    def _dataset_names(self, record: Benchmark) -> list[str]:
        """The datasets notebook 00 makes for `record` at this scale (less any not in options.tasks)."""
        cfg = record.config(CollectConfig, self.scale)
        tasks = [record.canonical(t) for t in cfg.tasks] or list(record.tasks)
        if record.per_task and self.options.tasks is not None:
            keep = {record.canonical(t) for t in self.options.tasks}
            tasks = [t for t in tasks if t in keep]
        return record.dataset_names(tasks)

    # -- configs -------------------------------------------------------------------------------
    def record(self, name: str) -> Benchmark:
        return of_dataset(name)[0]

    def config(self, cls: type, name: str, **changes):
        """`cls` at this scale with the record's overrides for dataset `name` (and its task, for
        a per-task benchmark) applied."""
        record, task = of_dataset(name)
        cfg = record.config(cls, self.scale, task=task, **changes)
        if cls is EvalConfig and self.reference and "episodes_per_task" not in changes:
            # a sample of the reference's episodes: the first tenth of each task's
            cfg = dataclasses.replace(cfg, episodes_per_task=reference_sample(cfg.episodes_per_task))
        return cfg

    def flow_config(self, name: str, **changes) -> FlowConfig:
        """The scale's AR-NF with the benchmark's chunk length H and action size d."""
        record = self.record(name)
        return FlowConfig.at(self.scale, **{"chunk": record.chunk, "action_dim": record.action_dim,
                                            **changes})

    def run_seeds(self, name: str) -> list[int]:
        """The run's stage seeds of dataset `name`: options.seeds, else EvalConfig's for its
        benchmark."""
        if self.options.seeds is not None:
            return [int(s) for s in self.options.seeds]
        return list(self.config(EvalConfig, name).seeds)

    def seeds(self, name: str) -> list[int]:
        """The stage seeds this invocation trains and evaluates for dataset `name`: the run's
        (`run_seeds`), less those a cluster job leaves to other jobs (options.job_seeds)."""
        if self.reference:
            return [shipped.SEED]  # the shipped models' stage seed
        job, run = self.options.job_seeds, self.run_seeds(name)
        if job is not None and not set(job) <= set(run):
            raise ValueError(f"run option job_seeds={list(job)}: {name}'s stage seeds are {run}; "
                             "a job's seeds must be among them")
        return [s for s in run if job is None or s in job]

    def temperature(self, value: float | None = None) -> float:
        """The AR-NF's sampling temperature: `value` (a notebook's TEMPERATURE), else the scale's."""
        return ILConfig.at(self.scale).temperature if value is None else float(value)

    # -- data ----------------------------------------------------------------------------------
    def dataset_path(self, name: str) -> Path:
        return collect.dataset_path(self.data_dir, self.scale, name)

    def dataset(self, name: str) -> Dataset:
        """Notebook 00's dataset `name`; a FileNotFoundError saying how to make it if it is missing
        (nothing here generates data: that is notebook 00's and `sim/collect.py`'s)."""
        if name not in self._datasets:
            path = collect.existing_dataset(self.data_dir, self.scale, name)
            self._datasets[name] = load_dataset(path, progress=False)
        return self._datasets[name]

    def data(self, name: str, val_fraction: float, **window_options) -> TrainingData:
        """Train/validation windows of dataset `name`, split by episode with the stage seed."""
        key = (name, val_fraction, tuple(sorted(window_options.items())))
        if key not in self._data:
            self._data[key] = prepare(self.dataset(name), self.record(name), val_fraction,
                                      self.seed, **window_options)
        return self._data[key]

    # -- provenance ----------------------------------------------------------------------------
    def dataset_id(self, name: str) -> str:
        """The sha256 of dataset `name`'s file: its manifest's (checked against the file when it
        is loaded), else the file's own. Recorded in `self.consumed`."""
        path = self.dataset_path(name)
        self.dataset(name)  # validated
        manifest = manifest_path(path)
        sha = read_json(manifest)["sha256"] if manifest.exists() else sha256_file(path)
        self.consumed[f"dataset {name}"] = sha
        return sha

    def file_id(self, path) -> str:
        """The sha256 of an upstream file (a checkpoint), recorded in `self.consumed`."""
        sha = sha256_file(path)
        self.consumed[str(Path(path).name)] = sha
        return sha

    def inputs(self, name: str, **upstream) -> dict:
        """What a training run on dataset `name` consumes, by sha256: the dataset and the
        upstream files given by keyword (e.g. il_flow=path). A checkpoint made from other
        inputs is stale and is trained afresh (trainer.fit)."""
        return {"dataset": self.dataset_id(name), **{k: self.file_id(p) for k, p in upstream.items()}}

    # -- files ---------------------------------------------------------------------------------
    def checkpoint(self, stem: str, name: str, seed: int | None = None, tag: str = "") -> Path:
        """checkpoints/<stem>_<name with / as _>[_s<seed>]<tag>.pt (series.checkpoint_name).

        In reference mode a missing checkpoint that the reference ships is copied in first
        (shipped.install): another notebook's always, this notebook's own unless reference is
        "upstream" (then this stage trains)."""
        path = self.paths.checkpoints / series.checkpoint_name(stem, name, seed, tag)
        own = stem in self.notebook.checkpoints
        if self.reference and not path.exists() and (self.reference is True or not own):
            if shipped.install(self.scale, path.name, path):
                self._check_installed(path, name)
                self.installed.append(path.name)
                print(f"{path.name}: the reference's shipped checkpoint")
            elif not tag and seed == shipped.SEED and stem in shipped.SHIPPED.get(name, ()):
                raise FileNotFoundError(f"{path.name}: reference mode, but the {self.scale} reference does "
                                        f"not ship it (under {shipped.reference_root()}/{self.scale}/*/checkpoints/)")
        return path

    def _check_installed(self, path: Path, name: str) -> None:
        """A shipped model fits only the reference's dataset: another one (notebook 00 made other
        bytes here) would make trainer.fit set it aside as stale and train for an hour."""
        recorded = (load_checkpoint(path).get("inputs") or {}).get("dataset")
        here = self.dataset_id(name)
        if recorded is not None and recorded != here:
            path.unlink()
            raise ValueError(f"{path.name}: the reference trained it on dataset sha256 {recorded[:12]}..., but "
                             f"{self.dataset_path(name)} is {here[:12]}...: make the data with notebook 00 of "
                             "this repository at this scale (same seed) to use the shipped models")

    def upstream(self, stem: str, name: str, seed: int | None = None, tag: str = "") -> Path:
        """Another notebook's checkpoint if it exists, else a FileNotFoundError saying which
        notebook makes it."""
        path = self.checkpoint(stem, name, seed, tag)
        if not path.exists():
            raise FileNotFoundError(f"{path.resolve()}: not found; run notebook {series.maker_of(stem).number} "
                                    f"first (same RUN_DIR, SCALE and BENCHMARKS)")
        return path

    def save_summary(self, summary: dict, keep: Sequence[str] = ()) -> dict:
        """Write `summary` to results/<notebook's key>_summary.json; each entry of the dicts under
        `keep` that an earlier run of the notebook recorded there (other seeds or tasks) stays
        unless this run has it too. Returns what was written."""
        path = self.paths.results / self.notebook.results_file("summary")
        with locked(path):  # other jobs of this notebook may write theirs at the same time
            earlier = read_json(path) if path.exists() else {}
            summary = {**summary, **{k: {**earlier.get(k, {}), **summary[k]} for k in keep}}
            write_json(path, summary)
        return summary

    def write_tables(self, results: dict, header: Callable[[Benchmark], str],
                     order: Sequence[str]) -> dict[str, str]:
        """One markdown table per benchmark in `results` (rows in `order`, then any others),
        written to tables/<notebook's table prefix>_<benchmark>.md and printed; {benchmark: table}."""
        tables = {}
        for name, methods in results.items():
            rows = [m for m in order if m in methods] + sorted(set(methods) - set(order))
            text = header(benchmark(name)) + "\n\n" + res.markdown_table(
                results, name, result_groups(results, name), methods=rows, runs=series.runs_cell)
            write_text(self.paths.tables / f"{self.notebook.tables}_{name}.md", text)
            print(text)
            tables[name] = text
        return tables

    @staticmethod
    def summaries(results: dict) -> dict:
        """{benchmark: {method: group summary over seeds}} of `results`."""
        out = {}
        for name, methods in results.items():
            groups = result_groups(results, name)
            out[name] = {m: res.method_summary(per_seed, groups) for m, per_seed in methods.items()}
        return out

    @property
    def wall_s(self) -> float:
        return time.perf_counter() - self.started
