"""The one training loop of the kit, resumable to the same result.

    for step in range(start, learner.steps):
        batch  = data.sample(learner.batch_size, rng)
        logged = learner.update(batch, step, noise_gen)
        every log_every steps: a history row of the means of `logged` since the last row
        every ckpt_every steps: an atomic checkpoint

A learner owns its networks, optimisers and the equations of one update (il.NLLLearner: eq. 6;
offline_rl.NFIQL: eq. 8-13). `fit` owns what every stage needs once: the batch sampler
`np.random.default_rng(seed)`, the training-noise generator `torch.Generator().manual_seed(seed)`,
the history, the checkpoint cadence and the refusal to resume under other settings; the learners
share `gradient_step`, which stops with a NonFiniteError naming the step and the term. Everything
that decides the future of a run is in the checkpoint (the learner's state, both generators'
states, the history, the step), so a run interrupted at any checkpoint and resumed gives bit for
bit the weights and history of an uninterrupted run.

The checkpoint is flat: the learner's state_dict keys (IL: model, optimizer, schedule) next to
the loop's own (LOOP_KEYS), so `load_checkpoint(path)["model"]` reads a policy's weights.
Beside the weights it records what they were made from: `model_config` (the plain values that
shape the networks, checked by the loaders and on resume) and `inputs` (what the run consumed,
as the caller identifies it: the dataset's and upstream checkpoints' sha256, base.files.sha256_file). A checkpoint
whose recorded inputs differ from the given ones is stale: it is moved aside to
`<name>.stale.pt` and the run trains afresh. base.files adds the checkpoint format ("format"),
and refuses a checkpoint of another format on load, so every key here is always present.

Precision (the configs' `precision`, config.PRECISIONS): "bf16" runs a learner's training
passes under bf16 autocast (`Learner.autocast`): matrix products in bfloat16, weights, optimiser
states, read-outs (nets.fp32_linear), log-determinant sums and losses in float32. "fp32" is the
computation as it was before, bit for bit. "auto" picks bf16 where the CPU multiplies bf16
matrices in hardware (`cpu_bf16_units`), else fp32; resuming, it keeps the checkpoint's path.
`fit` prints the path that runs and records it in the settings that resume checks
("precision": "bf16" or "fp32").

What training cost is kept beside the checkpoint, not in it (identical weights stay identical
bytes): `<name>.cost.json` holds the wall and CPU seconds spent on the steps the checkpoint holds,
summed over every call that resumed it (`cost_path`, `read_cost`); the run's cost table
(tools/report/costs.py) adds them up per job.
Evaluation, validation NLL and every inverse stay float32.
"""
from __future__ import annotations

import functools
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .config import PRECISIONS
from .base.files import load_checkpoint, read_json, save_checkpoint, write_json

# the loop's keys of a checkpoint, and base.files' "format", which save_checkpoint adds
LOOP_KEYS = ("rng", "noise_rng", "history", "step", "running", "settings", "seed",
             "model_config", "inputs", "format")


# /proc/cpuinfo flags of the units that multiply bf16 matrices in hardware (Intel AMX; the
# AVX-512 bf16 dot products). Without them torch emulates bf16 and it is slower than fp32.
BF16_FLAGS = ("amx_bf16", "avx512_bf16")


@functools.cache  # the CPU does not change under a running process
def cpu_bf16_units(cpuinfo: str | Path = "/proc/cpuinfo") -> tuple[str, ...]:
    """The BF16_FLAGS this CPU has (none where the file is missing, as off Linux)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return ()
    flags = set()
    for line in text.splitlines():
        if line.startswith("flags"):
            flags.update(line.partition(":")[2].split())
    return tuple(f for f in BF16_FLAGS if f in flags)


def check_precision(precision: str) -> str:
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return precision


def resolve_precision(precision: str, resumed: str | None = None) -> str:
    """The path a run takes: "bf16" or "fp32". "auto" keeps a resumed run's path (`resumed`),
    else takes bf16 where the CPU has bf16 units."""
    if check_precision(precision) != "auto":
        return precision
    if resumed is not None:
        return resumed
    return "bf16" if cpu_bf16_units() else "fp32"


def describe_precision(precision: str) -> str:
    """One line for the log: the path and why."""
    units = cpu_bf16_units()
    if precision == "bf16":
        return ("bf16 autocast (fp32 weights, log-determinants and losses; CPU has "
                f"{', '.join(units) if units else 'no bf16 units: emulated, slow'})")
    return f"fp32 (CPU bf16 units: {', '.join(units) if units else 'none'})"


def autocast(precision: str):
    """The context of a training pass: bf16 autocast on the CPU for "bf16", nothing for "fp32"."""
    if precision not in ("bf16", "fp32"):
        raise ValueError(f"autocast: precision must be 'bf16' or 'fp32' (resolve 'auto' first), "
                         f"got {precision!r}")
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16")


class NonFiniteError(RuntimeError):
    """Training produced NaN or Inf; the message names the step and the term."""


class Learner:
    """What `fit` needs from a stage. Subclasses set the four ints and write the methods.

    steps, batch_size    total updates, windows per batch
    log_every            a history row every this many steps (and at the last step)
    ckpt_every           a checkpoint every this many steps (and where the call stops)
    log_at               further steps that end a history row (a phase boundary)
    postfix              progress-bar label -> history key shown after each row
    precision            "auto" | "bf16" | "fp32", from the stage's config; `fit` resolves
                         "auto" to the path that runs, and `update` wraps its training passes
                         in `with self.autocast():`
    """

    steps: int
    batch_size: int
    log_every: int
    ckpt_every: int
    log_at: tuple = ()
    postfix: dict = {}
    precision: str = "fp32"
    # keys of state_dict that only resuming needs (optimiser moments, schedules): a shipped
    # checkpoint (shipped.py) leaves them out, and a finished run loads without them
    optimizer_keys: tuple = ()
    # {key: stand-in}: training state that deployment never reads because another key holds the
    # weights it uses (the target critics, the EMA student); a shipped checkpoint leaves the key
    # out and load_checkpoint reads the stand-in in its place
    stand_ins: dict = {}

    def autocast(self):
        """The context for this learner's training passes (forward; backward follows it)."""
        return autocast(resolve_precision(self.precision))

    def settings(self) -> dict:
        """Plain values that shape the run; resuming a checkpoint written under others is refused."""
        raise NotImplementedError

    def model_config(self) -> dict:
        """Plain values that shape the networks (nested dicts, named by the config they come from);
        a checkpoint made under others is refused before its weights are loaded."""
        return {}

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


def _flatten(config: dict, prefix: str = "") -> dict:
    """{"FlowConfig": {"width": 32}} -> {"FlowConfig.width": 32}: one name per setting."""
    flat = {}
    for key, value in config.items():
        if isinstance(value, dict) and value:
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _differing(saved: dict, now: dict) -> tuple[list[str], dict, dict]:
    """The flat names whose values differ (in `now`'s order, then `saved`'s), and both flat dicts."""
    flat_saved, flat_now = _flatten(saved), _flatten(now)
    names = [k for k in dict.fromkeys([*flat_now, *flat_saved]) if flat_saved.get(k) != flat_now.get(k)]
    return names, flat_saved, flat_now


def check_model_config(saved: dict, now: dict, ckpt_path: str | Path) -> None:
    """Refuse weights made for another model, in one line naming the file and the setting.

    `saved` is the checkpoint's model_config, `now` the model's. A different policy kind is
    named alone (every other difference follows from it); otherwise the first differing
    setting with both values, then the names of the others."""
    diff, flat_saved, flat_now = _differing(saved, now)
    if not diff:
        return
    for key in diff:
        was, asked = flat_saved.get(key), flat_now.get(key)
        if key == "kind":
            raise ValueError(f"{ckpt_path} is a {was!r} checkpoint, asked to load a {asked!r}")
        if key.endswith(".kind"):  # one of several networks (an NF-IQL actor)
            raise ValueError(f"{ckpt_path}: its {key.removesuffix('.kind')} is a {was!r}, "
                             f"asked to load a {asked!r}")
    first, others = diff[0], diff[1:]
    also = f" (also differ: {', '.join(others)})" if others else ""
    raise ValueError(f"{ckpt_path}: made with {first} {flat_saved.get(first)!r}, this model has "
                     f"{flat_now.get(first)!r}{also}")


def load_error(e: Exception) -> str:
    """torch's load_state_dict error in one line (its first; the rest lists every key)."""
    lines = str(e).strip().splitlines()
    return lines[0] if lines else type(e).__name__


def _load(learner: Learner, state: dict, ckpt_path: Path) -> None:
    if state.get("weights_only"):  # the optimiser state it lacks is never used: the run is finished
        state = {**learner.state_dict(), **state}
    try:
        learner.load_state_dict(state)
    except (RuntimeError, KeyError) as e:
        raise ValueError(f"{ckpt_path}: the checkpoint's weights do not fit this model "
                         f"(another size or benchmark?): {load_error(e)}") from None


def stale_path(ckpt_path: Path) -> Path:
    """Where a stale checkpoint is kept: <name>.stale.pt beside it."""
    return ckpt_path.with_name(f"{ckpt_path.stem}.stale.pt")


def _stale_reason(saved: dict | None, now: dict) -> str | None:
    """Why a checkpoint that recorded the inputs `saved` is stale for the inputs `now` (None: it
    is not). A run started without inputs records none: what it was trained on is unknown."""
    if saved is None:
        return "it records no inputs"
    changed = _differing(saved, now)[0]
    return f"input {', '.join(changed)} changed" if changed else None


def cost_path(ckpt_path: Path) -> Path:
    return ckpt_path.with_name(ckpt_path.stem + ".cost.json")


def read_cost(ckpt_path: str | Path) -> dict | None:
    """The training cost recorded beside a checkpoint ({"wall_s", "cpu_s", "steps", "threads"}),
    or None where none was recorded (a checkpoint from before costs were kept)."""
    path = cost_path(Path(ckpt_path))
    if not path.exists():
        return None
    cost = read_json(path)
    if not isinstance(cost, dict) or not {"wall_s", "cpu_s", "steps"} <= set(cost):
        raise ValueError(f"{path}: not a training cost record (expected keys wall_s, cpu_s, steps)")
    return cost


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
        stop_after: int | None = None, progress: bool = True, inputs: dict | None = None) -> dict:
    """Train `learner` on batches of `data` to learner.steps, resuming from `ckpt_path` if it
    exists (and returning at once if that run is finished); return the history.

    data: anything with `sample(batch_size, rng)` (a ChunkDataset).
    stop_after: return after this many steps of this call (used to test interruption).
    inputs: what the run consumes, as JSON-able values the caller chooses (e.g.
        {"dataset_sha256": ..., "il_checkpoint_sha256": {...}}), recorded in the checkpoint. If
        the checkpoint records other inputs, it is moved to <name>.stale.pt and the run starts
        afresh. None: not checked (a resumed checkpoint keeps what it recorded).
    """
    from tqdm.auto import tqdm

    ckpt_path = Path(ckpt_path)
    rng = np.random.default_rng(seed)
    noise_gen = torch.Generator().manual_seed(seed)
    check_precision(learner.precision)
    model_config = learner.model_config()
    history, step, running = {}, 0, {}  # running: logged scalars since the last history row
    state = load_checkpoint(ckpt_path) if ckpt_path.exists() else None
    if state is not None and inputs is not None:
        reason = _stale_reason(state.get("inputs"), inputs)
        if reason:
            # the old run was trained on something else: keep it aside (one atomic rename,
            # replacing an older .stale) and train afresh rather than resume or return it
            os.replace(ckpt_path, stale_path(ckpt_path))
            print(f"{ckpt_path}: stale ({reason}); moved to {stale_path(ckpt_path).name}, "
                  "training afresh")
            state = None
    missing = [] if state is None else [k for k in LOOP_KEYS if k not in state]
    if missing:
        raise ValueError(f"{ckpt_path}: no {', '.join(map(repr, missing))} key"
                         f"{'s' if len(missing) > 1 else ''} (not a checkpoint of trainer.fit?); "
                         "delete the checkpoint to train afresh")
    # "auto" resumes on the checkpoint's path: results depend on it
    resumed = None if state is None else state["settings"].get("precision")
    learner.precision = resolve_precision(learner.precision, resumed)
    settings = {**learner.settings(), "precision": learner.precision, "seed": seed}
    if state is not None:
        check_resumable(state["settings"], settings, ckpt_path)
        if state.get("weights_only") and state["step"] < learner.steps:
            raise ValueError(f"{ckpt_path}: a weights-only checkpoint (shipped.py) stopped at step "
                             f"{state['step']} of {learner.steps} cannot be resumed (it has no optimiser "
                             "state); delete it to train afresh")
        check_model_config(state["model_config"], model_config, ckpt_path)
        if inputs is None:
            inputs = state["inputs"]
        _load(learner, state, ckpt_path)
        rng.bit_generator.state = state["rng"]
        noise_gen.set_state(state["noise_rng"])
        history, step, running = state["history"], state["step"], state["running"]

    # the seconds behind the saved steps: those of earlier calls (zero for a fresh run) plus this
    # call's up to each save, so time lost to a kill after the last save is not counted
    spent = (read_cost(ckpt_path) if state is not None else None) or dict(wall_s=0.0, cpu_s=0.0)
    wall0, cpu0 = time.perf_counter(), time.process_time()

    def save():
        own = learner.state_dict()
        clash = sorted(set(own) & set(LOOP_KEYS))
        if clash:
            raise ValueError(f"{type(learner).__name__}.state_dict uses the loop's keys {clash}")
        save_checkpoint({**own, "rng": rng.bit_generator.state, "noise_rng": noise_gen.get_state(),
                         "history": history, "step": step, "running": running,
                         "settings": settings, "seed": seed, "model_config": model_config,
                         "inputs": inputs}, ckpt_path)
        write_json(cost_path(ckpt_path), dict(
            wall_s=round(spent["wall_s"] + time.perf_counter() - wall0, 2),
            cpu_s=round(spent["cpu_s"] + time.process_time() - cpu0, 2),
            steps=step, threads=torch.get_num_threads()))

    learner.train(True)
    end = learner.steps if stop_after is None else min(learner.steps, step + stop_after)
    if progress and step < end:
        print(f"{desc}: {describe_precision(learner.precision)}, "
              f"{torch.get_num_threads()} torch threads")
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
