"""Maximum-likelihood training of a chunk policy (paper eq. 6), resumable to the same result.

    L_IL = - E_{(c, a) ~ D_H} [ log pi_theta(a | c) ]

`fit` trains any model with `log_prob(obs, task, actions, noise=, generator=)` (FlowPolicy,
GaussianBC) on a ChunkDataset: Adam, gradient clipping, linear warm-up then cosine decay, a
held-out validation NLL, tqdm progress, and atomic checkpoints. Everything that decides the
future of the run is in the checkpoint (weights, Adam moments, schedule position, the batch
sampler's and the noise generator's RNG states, the history), so a run interrupted at any
checkpoint and resumed gives bit-for-bit the weights and metrics of an uninterrupted run.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .config import ILConfig
from .tools.files import load_checkpoint, save_checkpoint


class NonFiniteError(RuntimeError):
    """Training produced NaN or Inf; the message names the step and the term."""


def lr_factor(step: int, warmup: int, total: int, floor: float) -> float:
    """Linear warm-up over `warmup` steps, then cosine from 1 down to `floor` at `total`."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))


def nll_per_dim(model: nn.Module, batch: dict, noise: bool, generator=None) -> torch.Tensor:
    """Mean negative log-likelihood of a batch, in nats per action dimension."""
    actions = batch["actions"]
    log_prob = model.log_prob(batch["obs"], batch["task"], actions, noise=noise,
                              generator=generator)
    return -log_prob.mean() / (actions.shape[1] * actions.shape[2])


@torch.no_grad()
def validation_nll(model: nn.Module, val, cfg: ILConfig, seed: int) -> float:
    """NLL per dim on fixed validation batches, with fixed training noise (comparable over time)."""
    was_training = model.training
    model.eval()
    rng = np.random.default_rng(10_000 + seed)
    gen = torch.Generator().manual_seed(10_000 + seed)
    values = [float(nll_per_dim(model, val.sample(cfg.batch_size, rng), True, gen))
              for _ in range(cfg.val_batches)]
    model.train(was_training)
    return float(np.mean(values))


# The settings that shape the optimisation trajectory: resuming under other values would give a
# run that neither configuration describes, so it is refused.
RESUME_FIELDS = ("steps", "batch_size", "lr", "warmup", "lr_floor", "grad_clip")


def check_resumable(state: dict, cfg, seed: int, ckpt_path: Path, fields=RESUME_FIELDS) -> None:
    """Refuse to resume `ckpt_path` under other values of `fields` of cfg, or another seed."""
    saved = state.get("config", {})
    diff = [f"{k}: checkpoint {saved.get(k)!r}, now {getattr(cfg, k)!r}"
            for k in fields if saved.get(k) != getattr(cfg, k)]
    if state.get("seed") != seed:
        diff.append(f"seed: checkpoint {state.get('seed')!r}, now {seed!r}")
    if diff:
        raise ValueError(f"{ckpt_path}: cannot resume, the run's settings changed ({'; '.join(diff)}); "
                         "delete the checkpoint to train afresh")


def check_finite(value: torch.Tensor, step: int, term: str) -> None:
    if not torch.isfinite(value).all():
        raise NonFiniteError(f"step {step}: {term} is not finite ({float(value.detach())}); "
                             "training stopped (lower the learning rate or check the data)")


def fit(model: nn.Module, train, val, cfg: ILConfig, ckpt_path: str | Path, seed: int = 0,
        desc: str = "IL", stop_after: int | None = None, progress: bool = True) -> dict:
    """Train `model` to cfg.steps, resuming from `ckpt_path` if it exists; return the history.

    stop_after: return after this many steps of this call (used to test interruption).
    History: {"step": [...], "train_nll": [...], "val_step": [...], "val_nll": [...]}, NLL in
    nats per action dimension (train: running mean since the last log point).
    """
    from tqdm.auto import tqdm

    ckpt_path = Path(ckpt_path)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, cfg.warmup, cfg.steps, cfg.lr_floor))
    rng = np.random.default_rng(seed)
    noise_gen = torch.Generator().manual_seed(seed)
    history = {"step": [], "train_nll": [], "val_step": [], "val_nll": []}
    step, running = 0, []  # running: train losses since the last log point
    if ckpt_path.exists():
        state = load_checkpoint(ckpt_path)
        check_resumable(state, cfg, seed, ckpt_path)
        try:
            model.load_state_dict(state["model"])
        except RuntimeError as e:
            raise ValueError(f"{ckpt_path}: the checkpoint's weights do not fit this model "
                             f"(another size or benchmark?): {str(e).splitlines()[0]}") from None
        optimizer.load_state_dict(state["optimizer"])
        schedule.load_state_dict(state["schedule"])
        rng.bit_generator.state = state["rng"]
        noise_gen.set_state(state["noise_rng"])
        history, step, running = state["history"], state["step"], state["running"]

    def save():
        save_checkpoint({"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                         "schedule": schedule.state_dict(), "rng": rng.bit_generator.state,
                         "noise_rng": noise_gen.get_state(), "history": history, "step": step, "running": running,
                         "config": cfg.to_dict(), "seed": seed}, ckpt_path)

    model.train()
    end = cfg.steps if stop_after is None else min(cfg.steps, step + stop_after)
    bar = tqdm(range(step, end), desc=desc, initial=step, total=cfg.steps, disable=not progress)
    for _ in bar:
        loss = nll_per_dim(model, train.sample(cfg.batch_size, rng), True, noise_gen)
        check_finite(loss, step, "the NLL loss")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        check_finite(grad_norm, step, "the gradient norm")
        optimizer.step()
        schedule.step()
        step += 1
        running.append(loss.item())
        if step % cfg.val_every == 0 or step == cfg.steps:
            history["step"].append(step)
            history["train_nll"].append(float(np.mean(running)))
            running.clear()
            history["val_step"].append(step)
            history["val_nll"].append(validation_nll(model, val, cfg, seed))
            bar.set_postfix(train=f"{history['train_nll'][-1]:.3f}", val=f"{history['val_nll'][-1]:.3f}")
        if step % cfg.ckpt_every == 0 or step == end:
            save()
    model.eval()
    return history
