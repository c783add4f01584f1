"""Data preparation for training: a dataset split by episode and windowed into D_H.

    data = prepare(dataset, record, val_fraction, seed)   # train/val ChunkDatasets + statistics
    ok = restrict(data, lambda ep: ep.succeeded)          # the same split, successful episodes only

The split depends only on the episodes and the seed, so every notebook trained with one seed sees
the same training episodes; `record` is a benchmark record (`sim/benchmarks.py`), read here only
for its chunk length H and its task index.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .chunks import ChunkDataset, obs_stats
from .datasets import Dataset, split_episodes


@dataclass
class TrainingData:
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


def prepare(dataset: Dataset, record, val_fraction: float, seed: int = 0, **window_options) -> TrainingData:
    """Split by episode (per task), window both parts with the record's chunk length, and take
    state statistics from the training part. window_options go to ChunkDataset (gamma,
    drop_truncated)."""
    train_eps, val_eps = split_episodes(dataset.episodes, val_fraction, seed)
    if not val_eps:
        raise ValueError(f"{dataset.path}: too few episodes per task for a validation split "
                         f"(val_fraction {val_fraction})")
    return _windows(train_eps, val_eps, record.chunk, dataset.obs_keys, record.task_index(), window_options)


def _windows(train_eps, val_eps, chunk, keys, index, window_options) -> TrainingData:
    return TrainingData(train=ChunkDataset(train_eps, chunk, keys, index, **window_options),
                        val=ChunkDataset(val_eps, chunk, keys, index, **window_options), obs_keys=keys,
                        task_index=index, stats=obs_stats(train_eps, keys),
                        tasks=sorted({str(ep.attrs["task"]) for ep in train_eps + val_eps}),
                        train_episodes=train_eps, val_episodes=val_eps, window_options=window_options)


def restrict(data: TrainingData, keep: Callable) -> TrainingData:
    """The same split with only the episodes where keep(episode) is true (filtered BC: the
    successful ones), so a baseline on a subset never trains on another notebook's validation."""
    train_eps = [ep for ep in data.train_episodes if keep(ep)]
    val_eps = [ep for ep in data.val_episodes if keep(ep)]
    if not train_eps or not val_eps:
        raise ValueError(f"restrict: {len(train_eps)} training and {len(val_eps)} validation episodes "
                         "pass the filter; both parts need at least one")
    return _windows(train_eps, val_eps, data.train.H, data.obs_keys, data.task_index, data.window_options)
