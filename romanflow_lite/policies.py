"""One loader for every trained policy of the series, by checkpoint stem (`series.py`).

    flow = policies.load(folder, series.IL_FLOW, name, seed)         # notebook 02's AR-NF
    teacher = policies.load(folder, series.NFIQL, name, seed)        # notebook 03's actor
    student = policies.load(folder, series.STUDENT, name, seed, teacher=teacher)

The sizes a network is built with (state size, number of tasks) are read from the checkpoint's
recorded model config, and the state normalisation comes with the weights, so loading needs no
dataset: the evaluator's notebooks, the latency benchmark and notebook 07 load the same way.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from torch import nn

from . import distill, il, series
from .base.files import load_checkpoint
from .config import DistillConfig, FlowConfig, ILConfig

FLOWS = (series.IL_FLOW,)
GAUSSIANS = (series.IL_BC, series.FILTERED_BC)
TEACHERS = (series.NFIQL, series.NFIQL_HUBL)
STUDENTS = (series.STUDENT, series.STUDENT_NO_STATE, series.STUDENT_NO_PRIOR, series.STUDENT_NO_DENOISE)


@dataclass
class Sizes:
    """What `il.build_policy` reads of the training data, as a checkpoint records it."""

    obs_dim: int
    n_tasks: int

    @property
    def stats(self) -> dict:
        return {"mean": np.zeros(self.obs_dim), "std": np.ones(self.obs_dim)}


def recorded_sizes(path: str | Path, *keys: str) -> Sizes:
    """The (obs_dim, n_tasks) recorded in checkpoint `path` under model_config[keys...]."""
    config = load_checkpoint(path).get("model_config", {})
    for key in keys:
        config = config.get(key, {})
    if "obs_dim" not in config:
        raise ValueError(f"{path}: records no model_config{''.join(f'[{k!r}]' for k in keys)} "
                         "sizes (obs_dim, n_tasks); retrain it with the current notebooks (--fresh)")
    return Sizes(int(config["obs_dim"]), int(config["n_tasks"]))


def load_file(stem: str, path: str | Path, flow_cfg: FlowConfig, il_cfg: ILConfig,
              d_cfg: DistillConfig | None = None, teacher: nn.Module | None = None) -> nn.Module:
    """The policy in checkpoint `path`, which notebook `stem`'s code wrote, in eval mode."""
    if stem in FLOWS or stem in GAUSSIANS:
        kind = "flow" if stem in FLOWS else "bc"
        return il.load_policy(kind, recorded_sizes(path), flow_cfg, il_cfg, path)
    if stem in TEACHERS:
        return distill.load_teacher(path, recorded_sizes(path, "actors", "flow"), flow_cfg, il_cfg)
    if stem in STUDENTS:
        if teacher is None or d_cfg is None:
            raise ValueError(f"{path}: a student loads onto its teacher's encoder: pass teacher= and d_cfg=")
        return distill.load_student(path, teacher, d_cfg)
    raise ValueError(f"{path}: no loader for checkpoints named {stem!r}; "
                     f"known: {sorted(FLOWS + GAUSSIANS + TEACHERS + STUDENTS)}")


def load(folder, stem: str, name: str, seed: int | None = None, tag: str = "",
         teacher: nn.Module | None = None) -> nn.Module:
    """The policy of dataset `name` (and stage seed `seed`) in run folder `folder` (a RunFolder),
    with the configs of its scale and benchmark; an error naming the notebook that makes it
    if the file is missing."""
    path = folder.upstream(stem, name, seed, tag)
    return load_file(stem, path, folder.flow_config(name), folder.config(ILConfig, name),
                     folder.config(DistillConfig, name), teacher)


# the policies notebook 07 films, by short label: their checkpoint stems (each per stage seed)
FILMED = {"IL": series.IL_FLOW, "NF-IQL": series.NFIQL, "One-Step": series.STUDENT}


def trained(folder, name: str, seed: int) -> tuple[dict[str, nn.Module], list[str]]:
    """({label: model} of FILMED whose checkpoints exist in `folder`, [a line per missing one]).
    The student loads onto its teacher, so it needs notebook 03's checkpoint too."""
    found, missing = {}, []
    for label, stem in FILMED.items():
        path = folder.checkpoint(stem, name, seed)
        if not path.exists():
            missing.append(f"{label}: {path.resolve()} not found; run notebook {series.maker_of(stem).number} first")
        elif label == "One-Step" and "NF-IQL" not in found:
            missing.append(f"One-Step: needs its NF-IQL teacher's checkpoint (notebook "
                           f"{series.maker_of(series.NFIQL).number}) to load")
        else:
            found[label] = load(folder, stem, name, seed, teacher=found.get("NF-IQL"))
    return found, missing
