"""Stage I of Algorithm 1: imitation learning of the AR-NF policy and of a Gaussian-BC baseline.

    L_IL = - E_{(c, a) ~ D_H} [ log pi_theta(a | c) ]                         (eq. 6)

A policy (policy.py) is built for a stage's windows (`prepare.TrainingData`: D_H split by episode,
with the state statistics), trained by `NLLLearner` in the shared loop `trainer.fit`, reloaded
from its checkpoint, and wrapped as the rollout harness's policy callable (`policy_fn`). The
benchmark's chunk length and action size arrive in the FlowConfig (`RunFolder.flow_config`): this
module knows no benchmark.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .base.files import load_checkpoint
from .chunks import ChunkDataset
from .config import FlowConfig, ILConfig
from .noise import EpisodeNoise
from .policy import FlowPolicy, GaussianBC
from .prepare import TrainingData, restrict
from .trainer import (Learner, check_model_config, fit, gradient_step, load_error, lr_factor,
                      nll_per_dim)

KINDS = ("flow", "bc")  # the AR-NF policy and the Gaussian-MLP baseline


def build_policy(kind: str, data: TrainingData, flow_cfg: FlowConfig, il_cfg: ILConfig,
                 seed: int = 0) -> torch.nn.Module:
    """A fresh FlowPolicy ("flow") or GaussianBC ("bc") with the data's state normalisation."""
    torch.manual_seed(seed)
    if kind == "flow":
        model = FlowPolicy(data.obs_dim, data.n_tasks, flow_cfg, hidden=il_cfg.encoder_hidden)
    elif kind == "bc":
        model = GaussianBC(data.obs_dim, data.n_tasks, flow_cfg.chunk, flow_cfg.action_dim,
                           n_context=flow_cfg.n_context, context_dim=flow_cfg.context_dim,
                           hidden=il_cfg.encoder_hidden)
    else:
        raise ValueError(f"unknown policy kind {kind!r}: choose one of {list(KINDS)}")
    model.encoder.set_normalization(data.stats["mean"], data.stats["std"])
    return model


def policy_config(model: torch.nn.Module) -> dict:
    """The plain values that shape a policy's weights and log-probs, named by the config they
    come from (what its checkpoint records and `load_policy` checks).

    A FlowPolicy depends on every FlowConfig field (log_scale_bound and train_noise change
    log-probs and training, not shapes); a GaussianBC only on the chunk and context sizes."""
    enc = model.encoder
    if isinstance(model, FlowPolicy):
        kind, flow = "flow", model.flow_cfg.to_dict()
    elif isinstance(model, GaussianBC):
        kind = "bc"
        flow = {"chunk": model.chunk, "action_dim": model.action_dim,
                "n_context": enc.n_context, "context_dim": enc.context_dim}
    else:  # any other model with log_prob trains too; its kind is all that is known
        return {"kind": type(model).__name__}
    return {"kind": kind, "obs_dim": enc.obs_dim, "n_tasks": enc.n_tasks,
            "ILConfig": {"encoder_hidden": enc.hidden}, "FlowConfig": flow}


class NLLLearner(Learner):
    """Stage I for `trainer.fit`: Adam on L_IL = -E_{(c, a) ~ D_H}[log pi(a | c)] (eq. 6).

    Any model with `log_prob(obs, task, actions, noise=, generator=)` (FlowPolicy, GaussianBC);
    gradient clipping, linear warm-up then cosine decay, and at each log point the NLL of fixed
    validation batches of `val` (picked by `val_seed`; train_policy passes the run's seed).
    NLL in nats per action dimension; history: step, train_nll (mean since the last row),
    val_step, val_nll.
    """

    # the settings that shape the optimisation trajectory (checked on resume)
    RESUME_FIELDS = ("steps", "batch_size", "lr", "warmup", "lr_floor", "grad_clip")
    postfix = {"train": "train_nll", "val": "val_nll"}
    optimizer_keys = ("optimizer", "schedule")

    def __init__(self, model: torch.nn.Module, cfg: ILConfig, val: ChunkDataset, val_seed: int = 0):
        self.model, self.cfg, self.val, self.val_seed = model, cfg, val, val_seed
        self.steps, self.batch_size = cfg.steps, cfg.batch_size
        self.log_every, self.ckpt_every = cfg.val_every, cfg.ckpt_every
        self.precision = cfg.precision  # the training pass's path; validation stays fp32
        self.optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        self.schedule = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: lr_factor(s, cfg.warmup, cfg.steps, cfg.lr_floor))

    def settings(self) -> dict:
        return {**{k: getattr(self.cfg, k) for k in self.RESUME_FIELDS}, "val_seed": self.val_seed}

    def model_config(self) -> dict:
        return policy_config(self.model)

    def update(self, batch: dict, step: int, noise_gen: torch.Generator) -> dict:
        """Eq. 6 on one batch (with the training noise on the actions), then the lr schedule."""
        with self.autocast():
            loss = nll_per_dim(self.model, batch, True, noise_gen)
        gradient_step(loss, self.optimizer, self.cfg.grad_clip, step, "the NLL loss")
        self.schedule.step()
        return {"train_nll": loss}

    def log_extras(self, step: int) -> dict:
        return {"val_step": step, "val_nll": self.validation_nll()}

    @torch.no_grad()
    def validation_nll(self, batch_size: int | None = None) -> float:
        """NLL per dim on fixed validation batches with fixed noise (comparable over time);
        batch_size (default cfg.batch_size) lets runs of other batch sizes see the same ones."""
        was_training = self.model.training
        self.model.eval()
        rng = np.random.default_rng(10_000 + self.val_seed)
        gen = torch.Generator().manual_seed(10_000 + self.val_seed)
        size = batch_size or self.cfg.batch_size
        batches = (self.val.sample(size, rng) for _ in range(self.cfg.val_batches))
        values = [float(nll_per_dim(self.model, batch, True, gen)) for batch in batches]
        self.model.train(was_training)
        return float(np.mean(values))

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "schedule": self.schedule.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.schedule.load_state_dict(state["schedule"])

    def train(self, mode: bool = True) -> None:
        self.model.train(mode)


def train_policy(kind: str, data: TrainingData, flow_cfg: FlowConfig, il_cfg: ILConfig,
                 ckpt_path: str | Path, seed: int = 0, progress: bool = True,
                 inputs: dict | None = None):
    """Train to il_cfg.steps (resuming, or returning at once if the checkpoint is finished).

    inputs: what the run consumes (e.g. {"dataset_sha256": ...}), recorded in the checkpoint;
    a checkpoint that records other inputs is moved aside and retrained (trainer.fit)."""
    model = build_policy(kind, data, flow_cfg, il_cfg, seed)
    learner = NLLLearner(model, il_cfg, data.val, val_seed=seed)
    history = fit(learner, data.train, ckpt_path, seed=seed, desc=f"IL {kind}", progress=progress,
                  inputs=inputs)
    return model, history


def load_policy(kind: str, data: TrainingData, flow_cfg: FlowConfig, il_cfg: ILConfig,
                ckpt_path: str | Path) -> torch.nn.Module:
    """Rebuild a trained policy from its checkpoint (weights_only load), refusing one made with
    another kind or settings in one line that names the setting."""
    model = build_policy(kind, data, flow_cfg, il_cfg)
    state = load_checkpoint(ckpt_path)
    if "model" not in state:
        raise KeyError(f"{ckpt_path}: no 'model' weights; it holds {sorted(state)}")
    if "model_config" not in state:
        raise KeyError(f"{ckpt_path}: no 'model_config' record (not an IL checkpoint?); "
                       f"it holds {sorted(state)}")
    check_model_config(state["model_config"], policy_config(model), ckpt_path)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as e:
        raise ValueError(f"{ckpt_path}: the weights do not fit a {kind!r} policy of these "
                         f"settings: {load_error(e)}") from None
    return model.eval()


def policy_fn(model: torch.nn.Module, temperature: float, seed: int = 0):
    """The rollout harness's policy callable (sim/rollout.py): (obs (N, D), task ids (N,)) -> chunks (N, H, d).

    The harness passes each row's (episode, chunk) index as `keys`, and the noise of a row is
    drawn from its own generator seeded by (seed, task, episode, chunk) (noise.EpisodeNoise):
    an episode's noise does not depend on the batch it is evaluated in (its actions only by a
    matrix product's rounding at another batch size). A wrapper of this callable must pass
    `keys` on and copy `episode_keys`, or it falls back to one generator for the batch. Called without keys,
    it draws from one generator seeded by `seed`."""
    generator = torch.Generator().manual_seed(seed)

    def policy(obs, task_ids, keys=None):
        noise = generator if keys is None else EpisodeNoise(seed, task_ids, keys)
        return model.act(obs, task_ids, temperature=temperature, generator=noise)
    policy.episode_keys = True  # rollout.evaluate passes keys to a policy that says it takes them
    return policy


def train_filtered(kind: str, data: TrainingData, flow_cfg: FlowConfig, il_cfg: ILConfig,
                   ckpt_path: str | Path, seed: int = 0, inputs: dict | None = None):
    """A policy of `kind` cloned by eq. 6 on the successful episodes of `data`'s split only
    ("bc": filtered BC; "flow": the filtered AR-NF, the same flow as IL with the success filter
    in place of the critic), trained or loaded from `ckpt_path`; None when tiny data leaves a
    part of the split without one. The successful episodes all end on a terminal, so no windowing
    option of `data` (dropping time-limit windows) removes one of their windows: any notebook's
    data gives the same."""
    what = {"bc": "filtered BC", "flow": "filtered AR-NF"}[kind]
    try:
        sub = restrict(data, lambda ep: ep.succeeded)
    except ValueError as e:
        print(f"{what} skipped: {e}")
        return None
    model, history = train_policy(kind, sub, flow_cfg, il_cfg, ckpt_path, seed, inputs=inputs)
    print(f"{what} on {len(sub.train_episodes)} successful training episodes, "
          f"final val NLL {history['val_nll'][-1]:.3f} nats/dim")
    return model
