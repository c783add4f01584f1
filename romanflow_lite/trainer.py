"""The one training loop of the kit, resumable to the same result.

    for step in range(start, learner.steps):
        batch  = data.sample(learner.batch_size, rng)
        logged = learner.update(batch, step, noise_gen)
        every log_every steps: a history row of the means of `logged` since the last row
        every ckpt_every steps: an atomic checkpoint

A learner owns its networks, optimisers and the equations of one update (il.NLLLearner: eq. 6;
offline_rl.NFIQL: eq. 7-12). `fit` owns what every stage needs once: the batch sampler
`np.random.default_rng(seed)`, the training-noise generator `torch.Generator().manual_seed(seed)`,
the history, the checkpoint cadence and the refusal to resume under other settings; the learners
share `gradient_step`, which stops with a NonFiniteError naming the step and the term. Everything
that decides the future of a run is in the checkpoint (the learner's state, both generators'
states, the history, the step), so a run interrupted at any checkpoint and resumed gives bit for
bit the weights and history of an uninterrupted run.

The checkpoint is flat: the learner's state_dict keys (IL: model, optimizer, schedule) next to
the loop's own (LOOP_KEYS), so `load_checkpoint(path)["model"]` reads a policy's weights.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .tools.files import load_checkpoint, save_checkpoint

LOOP_KEYS = ("rng", "noise_rng", "history", "step", "running", "settings", "seed")


class NonFiniteError(RuntimeError):
    """Training produced NaN or Inf; the message names the step and the term."""


class Learner:
    """What `fit` needs from a stage. Subclasses set the four ints and write the methods.

    steps, batch_size    total updates, windows per batch
    log_every            a history row every this many steps (and at the last step)
    ckpt_every           a checkpoint every this many steps (and where the call stops)
    log_at               further steps that end a history row (a phase boundary)
    postfix              progress-bar label -> history key shown after each row
    """

    steps: int
    batch_size: int
    log_every: int
    ckpt_every: int
    log_at: tuple = ()
    postfix: dict = {}

    def settings(self) -> dict:
        """Plain values that shape the run; resuming a checkpoint written under others is refused."""
        raise NotImplementedError

    def update(self, batch: dict, step: int, noise_gen: torch.Generator) -> dict:
        """One training step on `batch`; returns the scalars to log (tensors or floats)."""
        raise NotImplementedError

    def log_extras(self, step: int) -> dict:
        """Values recorded with the history row at `step`, next to the logged scalars' means."""
        return {}

    def state_dict(self) -> dict:
        """All that decides the run's future besides the loop's own: networks, optimisers,
        schedules, running statistics (tensors and plain values: weights_only checkpoints)."""
        raise NotImplementedError

    def load_state_dict(self, state: dict) -> None:
        """Restore from a checkpoint (a RuntimeError or KeyError is reported with its file)."""
        raise NotImplementedError

    def train(self, mode: bool = True) -> None:
        """Put the networks in training (True) or evaluation (False) mode."""
        raise NotImplementedError


def check_finite(value: torch.Tensor, step: int, term: str) -> None:
    if not torch.isfinite(value).all():
        raise NonFiniteError(f"step {step}: {term} is not finite ({float(value.detach())}); "
                             "training stopped (lower the learning rate or check the data)")


def gradient_step(loss: torch.Tensor, optimizer: torch.optim.Optimizer, grad_clip: float,
                  step: int, term: str) -> None:
    """Backpropagate `loss`, clip the gradient norm of the optimiser's parameters, step.

    Stops before the step if the loss or the norm is not finite, so no NaN reaches the weights.
    """
    check_finite(loss, step, term)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    params = [p for group in optimizer.param_groups for p in group["params"]]
    check_finite(nn.utils.clip_grad_norm_(params, grad_clip), step, f"the gradient norm of {term}")
    optimizer.step()


def lr_factor(step: int, warmup: int, total: int, floor: float) -> float:
    """Linear warm-up over `warmup` steps, then cosine from 1 down to `floor` at `total`."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))


def nll_per_dim(model: nn.Module, batch: dict, noise: bool, generator=None) -> torch.Tensor:
    """Mean negative log-likelihood of a batch, in nats per action dimension (eq. 6)."""
    actions = batch["actions"]
    log_prob = model.log_prob(batch["obs"], batch["task"], actions, noise=noise,
                              generator=generator)
    return -log_prob.mean() / (actions.shape[1] * actions.shape[2])


def check_resumable(saved: dict, now: dict, ckpt_path: Path) -> None:
    """Refuse to resume `ckpt_path` if any setting (or the seed) differs from the checkpoint's."""
    diff = [f"{k}: checkpoint {saved.get(k)!r}, now {now.get(k)!r}"
            for k in dict.fromkeys([*now, *saved]) if saved.get(k) != now.get(k)]
    if diff:
        raise ValueError(f"{ckpt_path}: cannot resume, the run's settings changed "
                         f"({'; '.join(diff)}); delete the checkpoint to train afresh")


def _load(learner: Learner, state: dict, ckpt_path: Path) -> None:
    try:
        learner.load_state_dict(state)
    except (RuntimeError, KeyError) as e:
        raise ValueError(f"{ckpt_path}: the checkpoint's weights do not fit this model "
                         f"(another size or benchmark?): {str(e).splitlines()[0]}") from None


def _append_row(history: dict, step: int, running: dict, extras: dict) -> None:
    """Add the row of `step`: each logged scalar's mean since the last row, then `extras`.

    A key seen for the first time gets NaN for the earlier rows, a key with no value this
    interval gets NaN now (the actors' terms during the critic warm-up)."""
    row = {**{k: float(np.mean(v)) for k, v in running.items()}, **extras}
    history.setdefault("step", []).append(step)
    for key in dict.fromkeys([*history, *row]):
        if key != "step":
            column = history.setdefault(key, [math.nan] * (len(history["step"]) - 1))
            column.append(row.get(key, math.nan))


def fit(learner: Learner, data, ckpt_path: str | Path, seed: int = 0, desc: str = "train",
        stop_after: int | None = None, progress: bool = True) -> dict:
    """Train `learner` on batches of `data` to learner.steps, resuming from `ckpt_path` if it
    exists (and returning at once if that run is finished); return the history.

    data: anything with `sample(batch_size, rng)` (a ChunkDataset).
    stop_after: return after this many steps of this call (used to test interruption).
    """
    from tqdm.auto import tqdm

    ckpt_path = Path(ckpt_path)
    rng = np.random.default_rng(seed)
    noise_gen = torch.Generator().manual_seed(seed)
    settings = {**learner.settings(), "seed": seed}
    history, step, running = {}, 0, {}  # running: logged scalars since the last history row
    if ckpt_path.exists():
        state = load_checkpoint(ckpt_path)
        if "settings" not in state:
            raise ValueError(f"{ckpt_path}: no 'settings' key (written by an older trainer?); "
                             "delete the checkpoint to train afresh")
        check_resumable(state["settings"], settings, ckpt_path)
        _load(learner, state, ckpt_path)
        rng.bit_generator.state = state["rng"]
        noise_gen.set_state(state["noise_rng"])
        history, step, running = state["history"], state["step"], state["running"]

    def save():
        own = learner.state_dict()
        clash = sorted(set(own) & set(LOOP_KEYS))
        if clash:
            raise ValueError(f"{type(learner).__name__}.state_dict uses the loop's keys {clash}")
        save_checkpoint({**own, "rng": rng.bit_generator.state, "noise_rng": noise_gen.get_state(),
                         "history": history, "step": step, "running": running,
                         "settings": settings, "seed": seed}, ckpt_path)

    learner.train(True)
    end = learner.steps if stop_after is None else min(learner.steps, step + stop_after)
    bar = tqdm(range(step, end), desc=desc, initial=step, total=learner.steps, disable=not progress)
    for _ in bar:
        logged = learner.update(data.sample(learner.batch_size, rng), step, noise_gen)
        step += 1
        for key, value in logged.items():
            # as a tensor first, so a float logs at the losses' precision (float32)
            running.setdefault(key, []).append(float(torch.as_tensor(value).detach()))
        if step % learner.log_every == 0 or step == learner.steps or step in learner.log_at:
            _append_row(history, step, running, learner.log_extras(step))
            running.clear()
            bar.set_postfix({label: f"{history[key][-1]:.3g}"
                             for label, key in learner.postfix.items() if key in history})
        if step % learner.ckpt_every == 0 or step == end:
            save()
    learner.train(False)
    return history
