"""Training speed that counts: `python -m romanflow_lite.tools.bench train [--seconds N] ...`.

A faster training step is a speed-up only if it reaches at least as good a model in the same
wall time. So the bench trains the IL flow (il.NLLLearner, eq. 6) twice side by side for a
fixed budget of training wall time each, and prints for both the training samples per second
and the validation NLL (nats per action dimension, float32, on fixed batches) at the budget:

    old   ILConfig precision "fp32": the path every run took before bf16 autocast
    new   precision "auto" (bf16 where the CPU has bf16 units: trainer.cpu_bf16_units), and the
          batch size given by --new-batch (default: the scale's)

Fairness on a shared machine: the two runs alternate in slices of SLICE_S seconds, so a change
of load hits both alike; each starts from the same initial weights and draws the same batches
and training noise. Validation runs outside the timed slices, at the end (the step that
crosses the budget finishes) and every VAL_EVERY steps, so the NLL can also be compared at an
equal step (the largest both reached), which separates what the precision does to learning
from what the speed does. Both runs follow the scale's learning-rate schedule
(ILConfig.steps), each as far as its budget takes it.

Data: the file --data names, else the scale's MetaWorld MT50 dataset
(`data/<scale>/metaworld_mt50.hdf5`, notebook 00) if it is there; without it (or with
--data synthetic) synthetic episodes of its shapes (39-dim state, 50 tasks, H = 5, d = 4)
whose actions follow the state, so the NLL can fall (`synthetic_data`).
"""
from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..config import FlowConfig, ILConfig
from ..datasets import Dataset, Episode, load_dataset
from ..il import NLLLearner, build_policy
from ..trainer import cpu_bf16_units, resolve_precision
from ..base.files import project_path

SLICE_S = 2.0  # seconds one run trains before the other takes its turn
VAL_EVERY = 50  # steps between untimed validations (the equal-step comparison)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=120.0,
                        help="training wall time per run (old and new), excluding validation")
    parser.add_argument("--new-batch", type=int, default=None,
                        help="the new run's batch size (default: the scale's ILConfig.batch_size)")
    parser.add_argument("--data", default=None,
                        help="an MT50 dataset file, or 'synthetic' (default: "
                             "data/<scale>/metaworld_mt50.hdf5 if present, else synthetic)")


def synthetic_data(tasks: list[str], episodes_per_task: int = 4, T: int = 200,
                   obs_dim: int = 39, action_dim: int = 4, seed: int = 0) -> list[Episode]:
    """Episodes shaped like MetaWorld MT50's: a drifting state, actions tanh(W_task s) + noise
    (one linear map per task, so the task id matters), in [-1, 1]."""
    rng = np.random.default_rng(seed)
    maps = rng.normal(scale=0.3, size=(len(tasks), obs_dim, action_dim))
    episodes = []
    for i, task in enumerate(tasks):
        for k in range(episodes_per_task):
            obs = np.cumsum(rng.normal(scale=0.1, size=(T + 1, obs_dim)), axis=0).astype(np.float32)
            noise = 0.1 * rng.normal(size=(T, action_dim))
            actions = np.clip(np.tanh(obs[:-1] @ maps[i]) + noise, -1, 1).astype(np.float32)
            zeros = np.zeros(T, np.float32)
            episodes.append(Episode(
                obs={"state": obs[:-1]}, next_obs={"state": obs[1:]}, actions=actions,
                rewards=zeros, dones=zeros.astype(np.uint8), success=zeros.astype(np.uint8),
                dense_rewards=zeros,
                attrs={"env": "metaworld", "task": task, "operator": "synthetic",
                       "goal_id": k, "seed": k}))
    return episodes


def bench_data(scale: str, path: str | None, seed: int = 0):
    """(TrainingData, description) for MetaWorld's record: the dataset file if present, else
    synthetic episodes with the record's task names."""
    # the records pull in the simulators: imported when the bench runs
    from ..prepare import prepare
    from ..sim.benchmarks import benchmark

    record = benchmark("metaworld")
    cfg = record.config(ILConfig, scale)
    file = project_path(path if path not in (None, "synthetic") else
                        f"data/{scale}/metaworld_mt50.hdf5")
    if path != "synthetic" and file.exists():
        dataset = load_dataset(file, progress=False)
        what = f"{file.name} ({len(dataset.episodes)} episodes)"
    elif path not in (None, "synthetic"):
        raise FileNotFoundError(f"--data {path}: no such file")
    else:
        episodes = synthetic_data(list(record.tasks), action_dim=record.action_dim, seed=seed)
        dataset = Dataset(path=Path("synthetic"), attrs={}, episodes=episodes)
        what = f"synthetic ({len(episodes)} episodes of {len(episodes[0])} steps, MT50 shapes)"
    return prepare(dataset, record, cfg.val_fraction, seed), what


@dataclass
class Run:
    """One side of the comparison: a learner, its own batch sampler and noise, its clock."""

    name: str
    learner: NLLLearner
    data: object            # the training windows (a ChunkDataset)
    rng: np.random.Generator
    noise: torch.Generator
    steps: int = 0
    wall: float = 0.0       # seconds of training (the timed slices only)
    cpu: float = 0.0        # process CPU seconds in those slices
    val: dict = field(default_factory=dict)  # step -> validation NLL
    val_batch: int = 256    # the validation batches' size, one for both runs (the same windows)

    def validation_nll(self) -> float:
        return self.learner.validation_nll(self.val_batch)

    def train_for(self, seconds: float, budget: float) -> None:
        """Train until `seconds` of this slice or the run's `budget` is used up."""
        t0, c0 = time.perf_counter(), time.process_time()
        end = min(seconds, budget - self.wall)
        while time.perf_counter() - t0 < end:
            batch = self.data.sample(self.learner.batch_size, self.rng)
            self.learner.update(batch, self.steps, self.noise)
            self.steps += 1
            if self.steps % VAL_EVERY == 0:
                self.wall += time.perf_counter() - t0
                self.cpu += time.process_time() - c0
                self.val[self.steps] = self.validation_nll()
                t0, c0 = time.perf_counter(), time.process_time()
        self.wall += time.perf_counter() - t0
        self.cpu += time.process_time() - c0


def make_run(name: str, data, scale: str, precision: str, batch_size: int | None,
             seed: int = 0) -> Run:
    from ..sim.benchmarks import benchmark

    record = benchmark("metaworld")
    changes = {"precision": precision, **({"batch_size": batch_size} if batch_size else {})}
    cfg = record.config(ILConfig, scale, **changes)
    flow_cfg = FlowConfig.at(scale, chunk=record.chunk, action_dim=record.action_dim)
    model = build_policy("flow", data, flow_cfg, cfg, seed)
    learner = NLLLearner(model, cfg, data.val, val_seed=seed)
    learner.precision = resolve_precision(cfg.precision)  # as trainer.fit does for a fresh run
    learner.train(True)
    return Run(name, learner, data.train, np.random.default_rng(seed),
               torch.Generator().manual_seed(seed),
               val_batch=record.config(ILConfig, scale).batch_size)


def bench(args) -> dict:
    """Old (fp32) against new (auto precision, --new-batch) for --seconds each, alternating."""
    from tqdm.auto import tqdm

    if not args.seconds > 0:
        raise ValueError(f"--seconds must be > 0, got {args.seconds}")
    data, what = bench_data(args.scale, args.data)
    runs = [make_run("old", data, args.scale, "fp32", None),
            make_run("new", data, args.scale, "auto", args.new_batch)]
    load_before = os.getloadavg()[0]
    bar = tqdm(total=round(2 * args.seconds), desc="bench train", unit="s", leave=False)
    while any(r.wall < args.seconds for r in runs):
        for r in runs:
            if r.wall < args.seconds:
                before = r.wall
                r.train_for(SLICE_S, args.seconds)
                bar.update(round(r.wall - before))
    bar.close()
    out = {"scale": args.scale, "data": what, "threads": torch.get_num_threads(),
           "cpu_bf16_units": ",".join(cpu_bf16_units()) or "none",
           "load_1min_start": round(load_before, 2), "load_1min_end": round(os.getloadavg()[0], 2),
           "seconds_per_run": args.seconds}
    for r in runs:
        r.val[r.steps] = r.validation_nll()
        out[f"{r.name}_precision"] = r.learner.precision
        out[f"{r.name}_batch"] = r.learner.batch_size
        out[f"{r.name}_steps"] = r.steps
        out[f"{r.name}_ms_per_step"] = 1e3 * r.wall / r.steps
        out[f"{r.name}_cpu_ms_per_step"] = 1e3 * r.cpu / r.steps
        out[f"{r.name}_samples_per_s"] = r.steps * r.learner.batch_size / r.wall
        out[f"{r.name}_val_nll_at_budget"] = r.val[r.steps]
    out["speedup_samples_per_s"] = out["new_samples_per_s"] / out["old_samples_per_s"]
    both = sorted(set(runs[0].val) & set(runs[1].val))
    if both:  # an equal-step comparison, where both runs validated at the same step
        out["equal_step"] = both[-1]
        for r in runs:
            out[f"{r.name}_val_nll_at_equal_step"] = r.val[both[-1]]
    out["verdict"] = verdict(out["speedup_samples_per_s"], out["old_val_nll_at_budget"],
                             out["new_val_nll_at_budget"])
    return out


def verdict(speedup: float, old_nll: float, new_nll: float) -> str:
    """A new path counts as a speed-up only if it is faster and ends no worse in the same time."""
    if new_nll > old_nll:
        return "worse NLL at the budget: not a speed-up"
    return "faster, NLL no worse: a speed-up" if speedup > 1 else "not faster"
