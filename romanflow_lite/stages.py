"""The stage layer: what every training notebook does around the method, in a few calls.

    stage = Stage(SCALE, SEED, RUN_DIR, DATA_DIR, BENCHMARKS)
    for name in stage.names:                            # "metaworld", "robosuite/lift", ...
        data = stage.data(name)                         # train/val windows D_H, split by episode
        flow_cfg, il_cfg = stage.flow_config(name), stage.config(ILConfig, name)
        ckpt = stage.checkpoint("02_il_flow", name)     # runs/<scale>/checkpoints/02_il_flow_metaworld.pt
        ...train or load...
        for seed in stage.seeds(name):
            stage.evaluate(name, "RoMAN-Flow IL", policy, seed)   # held-out layouts -> results
    stage.save_results("il_results.json")               # merged into what the file holds

A dataset name is a benchmark ("metaworld": one multitask dataset) or a benchmark and task
("robosuite/lift": one dataset and one network per task), as the benchmark record says. Every
per-benchmark number (chunk length, steps, discount, clip, evaluation episodes) comes from the
record (`sim/benchmarks.py`) through `stage.config`.

Operations knobs, the ones a student does not need (evaluate only some seeds, skip baselines,
keep rows already evaluated when resuming), are `RunOptions`; the pipeline sets them with
`--option name=value` (they reach the kernel as the ROMANFLOW_OPTIONS environment variable), so
the notebooks' parameters cells keep only what a student would change.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .config import CollectConfig, EvalConfig, FlowConfig, check_scale
from .data import ChunkDataset, Dataset, load_dataset, manifest_path, obs_stats, split_episodes
from .sim import collect, rollout
from .sim.benchmarks import BENCHMARKS, Benchmark, benchmark, of_dataset
from .tools import results as res
from .tools.files import project_path, read_json, run_paths, sha256_file, write_json, write_text

OPTIONS_ENV = "ROMANFLOW_OPTIONS"


# ----------------------------------------------------------------------------- data of a stage

@dataclass
class StageData:
    """Train/validation windows of one dataset, and what a policy needs to know about it."""

    train: ChunkDataset
    val: ChunkDataset
    obs_keys: list[str]
    task_index: dict[str, int]
    stats: dict[str, np.ndarray]
    tasks: list[str]
    train_episodes: list = field(default_factory=list)  # ChunkDataset.episode indexes these
    val_episodes: list = field(default_factory=list)
    window_options: dict = field(default_factory=dict)

    @property
    def obs_dim(self) -> int:
        return self.train.obs_dim

    @property
    def n_tasks(self) -> int:
        return max(self.task_index.values()) + 1


def prepare(dataset: Dataset, record: Benchmark, val_fraction: float, seed: int = 0,
            **window_options) -> StageData:
    """Split by episode (per task), window both parts with the record's chunk length, and take
    state statistics from the training part.

    window_options go to ChunkDataset (gamma, drop_truncated): the split depends only on the
    episodes and the seed, so every stage trained with one seed sees the same episodes."""
    train_eps, val_eps = split_episodes(dataset.episodes, val_fraction, seed)
    if not val_eps:
        raise ValueError(f"{dataset.path}: too few episodes per task for a validation split "
                         f"(val_fraction {val_fraction})")
    return _stage_data(train_eps, val_eps, record.chunk, dataset.obs_keys, record.task_index(),
                       window_options)


def _stage_data(train_eps, val_eps, chunk, keys, index, window_options) -> StageData:
    return StageData(train=ChunkDataset(train_eps, chunk, keys, index, **window_options),
                     val=ChunkDataset(val_eps, chunk, keys, index, **window_options), obs_keys=keys,
                     task_index=index, stats=obs_stats(train_eps, keys),
                     tasks=sorted({str(ep.attrs["task"]) for ep in train_eps + val_eps}),
                     train_episodes=train_eps, val_episodes=val_eps, window_options=window_options)


def restrict(data: StageData, keep: Callable) -> StageData:
    """The same split with only the episodes where keep(episode) is true (filtered BC: the
    successful ones), so a baseline on a subset never trains on another stage's validation."""
    train_eps = [ep for ep in data.train_episodes if keep(ep)]
    val_eps = [ep for ep in data.val_episodes if keep(ep)]
    if not train_eps or not val_eps:
        raise ValueError(f"restrict: {len(train_eps)} training and {len(val_eps)} validation episodes "
                         "pass the filter; both parts need at least one")
    return _stage_data(train_eps, val_eps, data.train.H, data.obs_keys, data.task_index,
                       data.window_options)


# ----------------------------------------------------------------------------- run options

def _option(default, kind: str, example: str):
    """A run option's field: `kind` is the JSON it takes ("bool", "ints", "names"), `example`
    a value that would be accepted, for the error message."""
    return field(default=default, metadata={"kind": kind, "example": example})


_KIND_WORDS = {"bool": "a JSON boolean (true or false)",
               "ints": "a JSON list of whole numbers >= 0",
               "names": "a JSON list of strings"}


@dataclass(frozen=True)
class RunOptions:
    """How a run is operated, not what it teaches (set with `pipeline --option name=value`)."""

    seeds: tuple | None = _option(None, "ints", "[0,1,2]")  # stage seeds to run; None: EvalConfig's (per benchmark)
    control_benchmarks: tuple = _option(("metaworld",), "names", '["metaworld"]')  # notebook 03: plain-NLL control
    control_seeds: tuple | None = _option(None, "ints", "[0]")  # ... and its seeds; None: all
    ablation_benchmarks: tuple | None = _option(None, "names", '["metaworld"]')  # notebook 05: the 3 ablation students; None: all
    baselines: bool = _option(True, "bool", "false")  # train and evaluate the baselines (off in a parallel run)
    skip_evaluated: bool = _option(False, "bool", "true")  # keep rows already in the results file (resume a run)
    tasks: tuple | None = _option(None, "names", '["lift","can"]')  # per-task benchmarks: these tasks only; None: all with data
    benchmarks: tuple | None = _option(None, "names", '["robosuite"]')  # these of a notebook's BENCHMARKS only; None: all

    @classmethod
    def from_env(cls) -> "RunOptions":
        text = os.environ.get(OPTIONS_ENV, "")
        try:
            values = json.loads(text) if text else {}
        except json.JSONDecodeError as e:
            raise ValueError(f"${OPTIONS_ENV} is not JSON ({e}): {text!r}") from None
        return cls.make(**values)

    @classmethod
    def make(cls, **values) -> "RunOptions":
        """Options from JSON values, each checked against its kind: a typo such as
        `skip_evaluated="no"` or `benchmarks="metaworld"` is refused here, at request time,
        not misread an hour into a run."""
        spec = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - set(spec))
        if unknown:
            raise ValueError(f"unknown run option(s) {unknown}; options are {sorted(spec)}")
        for name, value in values.items():
            _check_option(name, value, spec[name].metadata)
        tuples = {k: tuple(v) for k, v in values.items() if isinstance(v, list)}
        return cls(**{**values, **tuples})


def _check_option(name: str, value, meta) -> None:
    kind, example = meta["kind"], meta["example"]
    if kind == "bool":
        ok = isinstance(value, bool)
    elif value is None:  # null: the default of a list option (all seeds, all tasks)
        ok = True
    elif kind == "ints":
        ok = isinstance(value, (list, tuple)) and all(
            isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value)
    else:
        ok = isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value)
    problem = None if ok else _KIND_WORDS[kind]
    if ok and value and name.endswith("benchmarks"):
        problem = next((f"one of {sorted(BENCHMARKS)}" for v in value if v not in BENCHMARKS), None)
    if ok and value and name == "tasks":
        from .sim.benchmarks import of_task
        for task in value:
            try:
                of_task(task)
            except ValueError as e:
                problem = f"known task names ({e})"
                break
    if problem:
        raise ValueError(f"run option {name}={json.dumps(value)}: expected {problem}, "
                         f"e.g. --option {name}={example}")


# ----------------------------------------------------------------------------- the stage

class Stage:
    """One notebook's run: its scale, seed, folders, datasets, evaluations and results."""

    def __init__(self, scale: str, seed: int, run_dir, data_dir, benchmarks: Sequence[str] | None = None,
                 options: RunOptions | None = None):
        self.scale, self.seed = check_scale(scale), int(seed)
        self.paths = run_paths(run_dir)
        self.data_dir = project_path(data_dir)  # relative: from the project root, in Lab too
        self.options = RunOptions.from_env() if options is None else options
        self.benchmarks = [benchmark(b) for b in (benchmarks or list(BENCHMARKS))]
        if self.options.benchmarks is not None:  # e.g. a MetaWorld-only run of the whole series
            keep = {benchmark(b).name for b in self.options.benchmarks}
            self.benchmarks = [b for b in self.benchmarks if b.name in keep]
        if not self.benchmarks:
            raise ValueError(f"Stage: no benchmark selected (notebook: {list(benchmarks or BENCHMARKS)}, "
                             f"run option benchmarks: {self.options.benchmarks})")
        self.names = [n for b in self.benchmarks for n in self._dataset_names(b)]
        self.results: dict = {}
        self.eval_log: list[dict] = []
        self.consumed: dict[str, str] = {}  # what this run read, by sha256 (for the summaries)
        self.started = time.perf_counter()
        self._datasets: dict[str, Dataset] = {}
        self._data: dict = {}
        self._pools: dict[str, dict] = {}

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
        return record.config(cls, self.scale, task=task, **changes)

    def flow_config(self, name: str, **changes) -> FlowConfig:
        """The scale's AR-NF with the benchmark's chunk length H and action size d."""
        record = self.record(name)
        return FlowConfig.at(self.scale, **{"chunk": record.chunk, "action_dim": record.action_dim,
                                            **changes})

    def seeds(self, name: str) -> list[int]:
        """The stage seeds of dataset `name`: options.seeds, else EvalConfig's for its benchmark."""
        if self.options.seeds is not None:
            return [int(s) for s in self.options.seeds]
        return list(self.config(EvalConfig, name).seeds)

    # -- data ----------------------------------------------------------------------------------
    def dataset(self, name: str) -> Dataset:
        """Notebook 00's dataset `name`, generated first with the same settings if it is missing."""
        if name not in self._datasets:
            path = collect.ensure_dataset(self.data_dir, self.scale, name, self.seed)
            self._datasets[name] = load_dataset(path, progress=False)
        return self._datasets[name]

    def data(self, name: str, val_fraction: float, **window_options) -> StageData:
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
        path = collect.dataset_path(self.data_dir, self.scale, name)
        self.dataset(name)  # generated if missing, and validated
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
        """checkpoints/<stem>_<name with / as _>[_s<seed>]<tag>.pt"""
        suffix = "" if seed is None else f"_s{seed}"
        return self.paths.checkpoints / f"{stem}_{name.replace('/', '_')}{suffix}{tag}.pt"

    def upstream(self, path: Path, notebook: str) -> Path:
        """`path` if it exists, else a FileNotFoundError saying which notebook makes it."""
        if not Path(path).exists():
            raise FileNotFoundError(f"{Path(path).resolve()}: not found; run notebook {notebook} first "
                                    f"(same RUN_DIR, SCALE and BENCHMARKS)")
        return Path(path)

    # -- baselines -----------------------------------------------------------------------------
    def filtered_bc(self, name: str, data: StageData, il_cfg):
        """Filtered BC on dataset `name`: the Gaussian-BC baseline cloned on the successful
        episodes of `data`'s split only, trained once (notebook 03's checkpoint, which later
        notebooks reuse) or loaded; None when tiny data leaves a part of the split without one."""
        from . import il
        try:
            sub = restrict(data, lambda ep: ep.succeeded)
        except ValueError as e:
            print(f"{name}: filtered BC skipped: {e}")
            return None
        # the successful episodes all end on a terminal, so no option of `data`'s windowing
        # (dropping time-limit windows) removes one of their windows: any stage's data gives BC's
        model, history = il.train_policy("bc", sub, self.flow_config(name), il_cfg,
                                         self.checkpoint("03_filtered_bc", name), self.seed,
                                         inputs=self.inputs(name))
        print(f"{name}: filtered BC on {len(sub.train_episodes)} successful training episodes, "
              f"final val NLL {history['val_nll'][-1]:.3f} nats/dim")
        return model

    # -- evaluation ----------------------------------------------------------------------------
    def evaluate(self, name: str, method: str, policy: rollout.Policy, seed: int,
                 chunk: int | None = None, source: tuple | None = None, **log) -> dict:
        """Roll `policy` out on dataset `name`'s tasks, on held-out layouts; add the counts to
        `self.results` under (benchmark, method, seed) and return them. With
        options.skip_evaluated, counts already in `self.earlier` are kept instead.

        source: (checkpoint file, which policy in it) when `policy` is exactly that file's
        policy. The evaluation is then keyed (`policy_key`) and, if an earlier notebook of this
        run already evaluated the same key (same file bytes, policy, temperature, seed, layouts),
        its counts are reused instead of rolling out again: notebooks 04 and 05 show IL and
        notebook 03's NF-IQL beside their own rows, and 03 evaluated those already."""
        record = self.record(name)
        tasks = self.dataset(name).tasks
        chunk = record.chunk if chunk is None else chunk
        earlier = getattr(self, "earlier", {}).get(record.name, {}).get(method, {}).get(str(seed), {})
        if self.options.skip_evaluated and set(tasks) <= set(earlier):
            counts = {t: earlier[t] for t in tasks}
            print(f"{name} {method} seed {seed}: kept from an earlier run (skip_evaluated)")
        else:  # the checkpoint is hashed only when the row is not kept
            key = None if source is None else self.policy_key(name, source, seed, chunk, log.get("temperature"))
            reused = None if key is None else self.reusable(name, key)
            if reused is not None:
                counts, origin = reused
                cost = dict(env_steps=0, wall_s=0.0, reused_from=origin)
                how = (f"the same policy's evaluation in {origin} (same checkpoint, temperature, seed "
                       "and layouts), reused")
            else:
                cfg = self.config(EvalConfig, name)
                if name not in self._pools:
                    self._pools[name] = rollout.make_env_pool(tasks, cfg.episodes_per_task, cfg.max_envs)
                run = rollout.evaluate(policy, tasks, cfg.episodes_per_task, seed=seed, chunk=chunk,
                                       max_envs=cfg.max_envs, envs=self._pools[name],
                                       max_steps=cfg.max_steps)
                counts, how = run.counts, f"in {run.wall_s:.0f} s"
                cost = dict(env_steps=run.env_steps, wall_s=run.wall_s)
            s, n = (sum(c[k] for c in counts.values()) for k in ("successes", "episodes"))
            keyed = {} if key is None else {"policy_key": key}
            self.eval_log.append(dict(dataset=name, method=method, seed=seed, successes=s, episodes=n,
                                      **cost, **keyed, **log))
            print(f"{name} {method} seed {seed}: {s}/{n} {how}")
        res.add_result(self.results, record.name, method, seed, counts)
        return counts

    def policy_key(self, name: str, source: tuple, seed: int, chunk: int, temperature) -> str:
        """What fixes an evaluation's counts, hashed: the checkpoint's bytes and which policy in it
        (source = (path, part)), the sampling temperature and seed, the dataset's layouts and the
        envs stepped together."""
        path, part = source
        cfg = self.config(EvalConfig, name)
        what = dict(file_sha256=sha256_file(path), part=str(part), dataset=name, scale=self.scale,
                    seed=int(seed), chunk=int(chunk), temperature=temperature,
                    episodes_per_task=cfg.episodes_per_task, max_steps=cfg.max_steps,
                    max_envs=cfg.max_envs)  # the pool size decides which noise draw meets which episode
        return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:20]

    def reusable(self, name: str, key: str) -> tuple[dict, str] | None:
        """(counts, results file) of an evaluation with policy key `key` in this run's results
        folder, or None. Only a row whose latest evaluation has that key counts: a row evaluated
        again later (another checkpoint, same method and seed) holds other counts."""
        tasks = self.dataset(name).tasks
        found = []  # (a reuse itself?, log file, its entries, the hit): first rollouts sort first
        for log_path in sorted(self.paths.results.glob("*_eval_log.json")):
            entries = [e for e in read_json(log_path) if e.get("dataset") == name]
            hits = [e for e in entries if e.get("policy_key") == key]
            if hits:
                found.append(("reused_from" in hits[-1], log_path, entries, hits[-1]))
        for _, log_path, entries, hit in sorted(found, key=lambda f: f[0]):
            latest = [e for e in entries if (e.get("method"), e.get("seed")) == (hit["method"], hit["seed"])][-1]
            results_path = log_path.with_name(log_path.name.replace("_eval_log.json", "_results.json"))
            if latest is not hit or not results_path.exists():
                continue
            row = res.load_results(results_path).get(self.record(name).name, {}).get(
                hit["method"], {}).get(str(hit["seed"]), {})
            if set(tasks) <= set(row):
                return {t: dict(row[t]) for t in tasks}, results_path.name
        return None

    def release(self, name: str) -> None:
        """Close dataset `name`'s evaluation envs (robosuite envs hold a simulator each)."""
        for envs in self._pools.pop(name, {}).values():
            for env in envs:
                getattr(env, "close", lambda: None)()

    def load_earlier(self, filename: str) -> dict:
        """The results file as it is (empty if absent); kept as `self.earlier` for skip_evaluated."""
        path = self.paths.results / filename
        self.earlier = res.load_results(path) if path.exists() else {}
        return self.earlier

    def save_results(self, filename: str) -> dict:
        """Merge `self.results` into results/<filename> (a row evaluated again replaces its
        counts; rows of other runs, e.g. other seeds, stay), append the evaluation log beside
        it, and return the merged results."""
        path = self.paths.results / filename
        merged = res.load_results(path) if path.exists() else {}
        for b, methods in self.results.items():
            for m, per_seed in methods.items():
                for s, counts in per_seed.items():
                    res.add_result(merged, b, m, int(s), counts)
        res.save_results(path, merged)
        log_path = path.with_name(path.stem.replace("_results", "") + "_eval_log.json")
        write_json(log_path, (read_json(log_path) if log_path.exists() else []) + self.eval_log)
        self.eval_log = []
        return merged

    def save_summary(self, filename: str, summary: dict, keep: Sequence[str] = ()) -> dict:
        """Write `summary` to results/<filename>; each entry of the dicts under `keep` that an
        earlier run of the notebook recorded there (other seeds or tasks) stays unless this run
        has it too. Returns what was written."""
        path = self.paths.results / filename
        earlier = read_json(path) if path.exists() else {}
        summary = {**summary, **{k: {**earlier.get(k, {}), **summary[k]} for k in keep}}
        write_json(path, summary)
        return summary

    def write_tables(self, results: dict, prefix: str, header: Callable[[Benchmark], str],
                     order: Sequence[str]) -> dict[str, str]:
        """One markdown table per benchmark in `results` (rows in `order`, then any others),
        written to tables/<prefix>_<benchmark>.md and printed; {benchmark: table}."""
        tables = {}
        for name, methods in results.items():
            rows = [m for m in order if m in methods] + sorted(set(methods) - set(order))
            text = header(benchmark(name)) + "\n\n" + res.markdown_table(results, name, methods=rows)
            write_text(self.paths.tables / f"{prefix}_{name}.md", text)
            print(text)
            tables[name] = text
        return tables

    def summaries(self, results: dict) -> dict:
        """{benchmark: {method: group summary over seeds}} of `results`."""
        out = {}
        for name, methods in results.items():
            groups = res.result_groups(results, name)
            out[name] = {m: res.method_summary(per_seed, groups) for m, per_seed in methods.items()}
        return out

    @property
    def wall_s(self) -> float:
        return time.perf_counter() - self.started
