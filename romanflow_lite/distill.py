"""Stage III of Algorithm 1: one-step distillation of the frozen AR-NF teacher F_theta* into
the student g_psi (student.py), as short pure functions and a learner for `trainer.fit`.

    data_trajectory   a~ = a + N(0, sigma^2 I), (z, h^0..h^{L-1}) = F_theta*(a~; C)       eq. 15
                      targets u^(r) <- h^(L-r), a-hat <- a (the clean chunk)
    prior_trajectory  z^p ~ N(0, T^2 I), (a^p, h^p,0..h^p,L-1) = F_theta*^{-1}(z^p; C)    eq. 16
                      targets u^(r) <- h^p,(L-r), a-hat <- a^p
    trajectory_loss   lambda_s / L sum_r ||u^(r) - h^(L-r)||^2 + lambda_a ||a-hat - a||^2  eq. 15
    distill_objective L = L_data + lambda_p L_prior                                       eq. 17
    deviation_error   with K latents per prior context (prior_latents), lambda_dev times the
                      error of each sample's deviation from its context's mean, student against
                      teacher, joins L_prior (not in the paper: it weighs the response to z)
    ema_update        psi_ema <- decay psi_ema + (1 - decay) psi, decay = ema_decay(steps, horizon)
    z_response        a diagnostic: how much of the teacher's dependence on z the student keeps

The student itself is eq. 14. ||.||^2 is the mean over the batch and the chunk's entries (the
paper's squared norm divided by H d), so lambda_s and lambda_a mean the same at every chunk
size. sigma is the teacher's own FlowConfig.train_noise (the forward pass adds it), so the data
branch sees latents of the same noised chunks the teacher was trained on; its last target is
the clean chunk, so the student also learns to denoise. The teacher's states are targets only:
they are computed without gradient, and the teacher (encoder and flow) stays frozen.
`denoise=False` (an ablation) makes a-hat's data target the teacher's h^0 = a~ instead, so the
last stage only copies u^(L): no learned denoising.

    load_teacher      the frozen AR-NF actor of a notebook 03 (NF-IQL) checkpoint
    build_student     a fresh g_psi sized for a teacher (seeded)
    load_student      a notebook 05 checkpoint as the deployable OneStepPolicy (EMA weights)
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from .config import DistillConfig, FlowConfig, ILConfig
from .il import build_policy, policy_config
from .student import OneStepPolicy, OneStepStudent, StudentOutput, make_student
from .base.files import load_checkpoint
from .trainer import Learner, check_model_config, gradient_step, load_error, lr_factor

if TYPE_CHECKING:
    from .prepare import TrainingData


@dataclass
class Trajectory:
    """A teacher trajectory as the student's input and targets."""

    z: Tensor             # (B, H, d) the latent the student starts from
    states: list[Tensor]  # [h^(L-1), ..., h^0]: states[r - 1] is the target of u^(r)
    actions: Tensor       # (B, H, d) the target of a-hat


def reverse_order(states: list[Tensor]) -> list[Tensor]:
    """The flow's [h^0, ..., h^{L-1}] as the student's targets [h^(L-1), ..., h^0]: the
    student runs the reverse way, from z towards the actions."""
    return list(reversed(states))


@torch.no_grad()
def data_trajectory(flow: nn.Module, actions: Tensor, context: Tensor,
                    generator: torch.Generator | None = None, denoise: bool = True) -> Trajectory:
    """Eq. 15's targets: the teacher's forward pass on the noised dataset chunk a~ (noise
    N(0, train_noise^2) from `generator`), with the clean chunk as a-hat's target
    (denoise=False: the noised chunk h^0 = a~ itself, the ablation without denoising)."""
    out = flow(actions, context, noise=True, generator=generator)
    return Trajectory(z=out.z, states=reverse_order(out.states),
                      actions=actions if denoise else out.states[0])


@torch.no_grad()
def prior_trajectory(flow: nn.Module, context: Tensor, temperature: float,
                     generator: torch.Generator | None = None, decode: str = "fast") -> Trajectory:
    """Eq. 16's targets: z^p ~ N(0, temperature^2 I) decoded by the teacher's inverse; a-hat's
    target is the teacher's sample a^p."""
    B = context.shape[0]
    H, d = flow.cfg.chunk, flow.cfg.action_dim
    z = temperature * torch.randn((B, H, d), generator=generator, dtype=context.dtype,
                                  device=context.device)
    out = flow.inverse(z, context, decode=decode)
    return Trajectory(z=z, states=reverse_order(out.states), actions=out.actions)


def _check_pair(name: str, pred: Tensor, target: Tensor) -> None:
    if pred.shape != target.shape:
        raise ValueError(f"{name}: the student's {tuple(pred.shape)} and the teacher's "
                         f"{tuple(target.shape)} differ in shape")


def alignment_errors(pred: list[Tensor], target: list[Tensor]) -> Tensor:
    """Per-stage ||u^(r) - h^(L-r)||^2 (mean over batch and entries), (L,), r = 1..L."""
    if len(pred) != len(target):
        raise ValueError(f"alignment_errors: {len(pred)} student states for {len(target)} "
                         "teacher states (the student needs one stage per teacher block)")
    for r, (u, h) in enumerate(zip(pred, target), start=1):
        _check_pair(f"state u^({r})", u, h)
    return torch.stack([(u - h).pow(2).mean() for u, h in zip(pred, target)])


def action_error(pred: Tensor, target: Tensor) -> Tensor:
    """||a-hat - a||^2 (mean over batch and entries)."""
    _check_pair("action chunk", pred, target)
    return (pred - target).pow(2).mean()


def trajectory_loss(out: StudentOutput, target: Trajectory, lambda_s: float,
                    lambda_a: float) -> tuple[Tensor, Tensor, Tensor]:
    """Eq. 15 (and L_prior, the same on a prior trajectory): (loss, per-stage errors (L,),
    action error). lambda_s / L sum_r is lambda_s times the mean over stages."""
    errors = alignment_errors(out.states, target.states)
    act = action_error(out.actions, target.actions)
    return lambda_s * errors.mean() + lambda_a * act, errors, act


def deviation_error(pred: Tensor, target: Tensor, latents: int) -> Tensor:
    """||(a_s - mean_K a_s) - (a_t - mean_K a_t)||^2 (mean over entries): rows come as
    `latents` consecutive samples per context, and each model's z-dependent part is its
    deviation from its own mean over them (as `z_response` measures it)."""
    _check_pair("action chunk", pred, target)
    if latents < 2 or pred.shape[0] % latents:
        raise ValueError(f"deviation_error: {pred.shape[0]} rows are not groups of {latents} >= 2 latents")
    shape = (-1, latents, *pred.shape[1:])
    dev_s, dev_t = (x.reshape(shape) - x.reshape(shape).mean(1, keepdim=True) for x in (pred, target))
    return (dev_s - dev_t).pow(2).mean()


def distill_objective(data_loss: Tensor, prior_loss: Tensor | float, lambda_p: float) -> Tensor:
    """Eq. 17: L_distill = L_data + lambda_p L_prior."""
    return data_loss + lambda_p * prior_loss


def z_response(teacher_actions: Tensor, student_actions: Tensor) -> dict[str, Tensor]:
    """How much of the teacher's dependence on z the student reproduces (a diagnostic, not a
    loss). Both (C, K, H, d): C contexts, each with the same K latents for both models. The
    z-dependent part of a model's actions is their deviation from its own mean over the K
    latents of a context. Per action dimension (d,):

        teacher_spread, student_spread   that part's standard deviation
        slope      <dev_s, dev_t> / <dev_t, dev_t>: 1 if the student moves with z as the teacher
                   does, 0 if it ignores z (acting like the teacher's mean over z at every z)
        explained  1 - ||dev_s - dev_t||^2 / ||dev_t||^2: the share of the teacher's
                   z-variation the student gets right (1 at best; <= 0 is no better than ignoring z)
    """
    if teacher_actions.shape != student_actions.shape or teacher_actions.ndim != 4:
        raise ValueError(f"z_response: expected two (contexts, latents, H, d) tensors of one shape, got "
                         f"{tuple(teacher_actions.shape)} and {tuple(student_actions.shape)}")
    if teacher_actions.shape[1] < 2:
        raise ValueError(f"z_response: needs at least 2 latents per context, got {teacher_actions.shape[1]}")
    dev_t = teacher_actions - teacher_actions.mean(1, keepdim=True)
    dev_s = student_actions - student_actions.mean(1, keepdim=True)
    dims = (0, 1, 2)
    scale = dev_t.pow(2).sum(dims)
    return {"teacher_spread": dev_t.pow(2).mean(dims).sqrt(), "student_spread": dev_s.pow(2).mean(dims).sqrt(),
            "slope": (dev_s * dev_t).sum(dims) / scale,
            "explained": 1 - (dev_s - dev_t).pow(2).sum(dims) / scale}


def ema_decay(steps: int, horizon: float) -> float:
    """The EMA decay whose averaging horizon 1 / (1 - decay) is `horizon` times the stage's
    steps: 1 - 1 / (horizon steps) (horizon 0.1: 1 - 10 / steps); 0 (no averaging) where that
    horizon is under one step."""
    if not (horizon > 0 and steps >= 1):
        raise ValueError(f"ema_decay: need horizon > 0 and steps >= 1, got {horizon}, {steps}")
    return max(0.0, 1.0 - 1.0 / (horizon * steps))


@torch.no_grad()
def ema_update(ema: nn.Module, online: nn.Module, decay: float) -> None:
    """psi_ema <- decay psi_ema + (1 - decay) psi, parameter by parameter (buffers copied)."""
    if not 0.0 <= decay <= 1.0:
        raise ValueError(f"ema_update: decay must lie in [0, 1], got {decay}")
    for e, p in zip(ema.parameters(), online.parameters()):
        e.lerp_(p, 1.0 - decay)
    for e, b in zip(ema.buffers(), online.buffers()):
        e.copy_(b)


def prior_count(batch_size: int, fraction: float) -> int:
    """How many of a batch's contexts get a prior sample (at least one)."""
    return max(1, round(fraction * batch_size))


class Distiller(Learner):
    """Stage III for `trainer.fit`: Adam on eq. 17 for the student, the teacher frozen.

        distiller = Distiller(teacher, OneStepStudent(teacher.flow_cfg, cfg), cfg)
        history = trainer.fit(distiller, data.train, ckpt_path, seed=seed)
        distiller.ema  # the averaged student, the one to deploy

    teacher: a FlowPolicy (`.encoder` gives the context tokens C, `.flow` the AR-NF); it is put
    in eval mode with requires_grad False, and no optimiser sees it. Each update: C from the
    encoder, the data trajectory of the batch's chunks, the prior trajectory of the first
    prior_count(B, prior_fraction) contexts (skipped if lambda_p is 0), one Adam step on eq. 17
    with gradient clipping (warm-up then cosine lr), then the EMA. The training noise and z^p
    both come from `fit`'s noise generator, so a resumed run is bit for bit an uninterrupted one.
    decode: how the teacher's inverse runs (ARFlow.inverse), "fast" by default.
    denoise: a-hat's data target is the clean chunk (True, the paper's) or the teacher's h^0 = a~
    (False: the ablation without learned denoising).

    Logged per step (history: means over each log interval): loss (the objective, eq. 17); data/loss,
    data/u1..data/uL (per-stage alignment errors, u^(r) against h^(L-r)), data/action; the
    same under prior/.
    """

    # the settings that shape the optimisation trajectory (checked on resume)
    RESUME_FIELDS = ("steps", "batch_size", "lr", "warmup", "lr_floor", "grad_clip", "lambda_s",
                     "lambda_a", "lambda_p", "prior_fraction", "prior_temperature", "ema_horizon")
    postfix = {"loss": "loss", "data": "data/loss", "prior": "prior/loss"}
    optimizer_keys = ("optimizer", "schedule")
    stand_ins = {"student": "ema"}  # the EMA is the student deployed (load_student)

    def __init__(self, teacher: nn.Module, student: OneStepStudent, cfg: DistillConfig,
                 decode: str = "fast", denoise: bool = True):
        if not isinstance(cfg, DistillConfig):
            raise TypeError(f"Distiller: cfg must be a DistillConfig, got {type(cfg).__name__}")
        t, s = teacher.flow.cfg, student.flow_cfg
        fields = ("n_blocks", "chunk", "action_dim", "n_context", "context_dim")
        diff = [f"{f} {getattr(s, f)} (teacher {getattr(t, f)})" for f in fields
                if getattr(s, f) != getattr(t, f)]
        if diff:
            raise ValueError(f"Distiller: the student was built for another teacher: {', '.join(diff)}")
        self.teacher = teacher.eval().requires_grad_(False)
        self.student, self.cfg, self.decode, self.denoise = student, cfg, decode, bool(denoise)
        self.ema = copy.deepcopy(student).requires_grad_(False).eval()
        self.ema_decay = ema_decay(cfg.steps, cfg.ema_horizon)
        self.steps, self.batch_size = cfg.steps, cfg.batch_size
        self.log_every, self.ckpt_every = cfg.log_every, cfg.ckpt_every
        # the student's passes; the teacher's targets (its forward pass and inverse) stay fp32
        self.precision = cfg.precision
        self.optimizer = torch.optim.Adam(student.parameters(), lr=cfg.lr)  # no weight decay
        self.schedule = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda n: lr_factor(n, cfg.warmup, cfg.steps, cfg.lr_floor))

    def settings(self) -> dict:
        # the multi-latent prior only where it is on, so runs made before it existed still resume
        extra = {k: getattr(self.cfg, k) for k in ("prior_latents", "lambda_dev")
                 if getattr(self.cfg, k) != getattr(DistillConfig, k)}
        return {**{k: getattr(self.cfg, k) for k in self.RESUME_FIELDS}, **extra, "decode": self.decode,
                "denoise": self.denoise}

    def model_config(self) -> dict:
        return student_config(self.teacher, self.cfg)

    def branch(self, name: str, target: Trajectory, context: Tensor, latents: int = 1) -> tuple[Tensor, dict]:
        """One branch's loss (eq. 15 form, plus lambda_dev times `deviation_error` where each
        context comes with `latents` > 1 samples) and its logged terms under `name`/."""
        with self.autocast():
            out = self.student(target.z, context)
        loss, errors, act = trajectory_loss(out, target, self.cfg.lambda_s, self.cfg.lambda_a)
        logged = {f"{name}/action": act.detach()}
        if latents > 1:
            dev = deviation_error(out.actions, target.actions, latents)
            loss = loss + self.cfg.lambda_dev * dev
            logged[f"{name}/deviation"] = dev.detach()
        logged[f"{name}/loss"] = loss.detach()
        logged.update({f"{name}/u{r}": e for r, e in enumerate(errors.detach(), start=1)})
        return loss, logged

    def update(self, batch: dict, step: int, noise_gen: torch.Generator) -> dict:
        """Eq. 15-17 on one batch, then the lr schedule and the EMA."""
        cfg = self.cfg
        with torch.no_grad():
            context = self.teacher.encoder(batch["obs"], batch["task"])
        data = data_trajectory(self.teacher.flow, batch["actions"], context, noise_gen,
                               self.denoise)
        data_loss, logged = self.branch("data", data, context)
        prior_loss = 0.0
        if cfg.lambda_p > 0:
            c = context[: prior_count(len(context), cfg.prior_fraction)]
            c = c.repeat_interleave(cfg.prior_latents, 0)  # K latents per context, side by side
            prior = prior_trajectory(self.teacher.flow, c, cfg.prior_temperature, noise_gen,
                                     self.decode)
            prior_loss, prior_logged = self.branch("prior", prior, c, cfg.prior_latents)
            logged.update(prior_logged)
        loss = distill_objective(data_loss, prior_loss, cfg.lambda_p)
        gradient_step(loss, self.optimizer, cfg.grad_clip, step, "the distillation loss")
        self.schedule.step()
        ema_update(self.ema, self.student, self.ema_decay)
        return {"loss": loss.detach(), **logged}

    def state_dict(self) -> dict:
        return {"student": self.student.state_dict(), "ema": self.ema.state_dict(),
                "optimizer": self.optimizer.state_dict(), "schedule": self.schedule.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.student.load_state_dict(state["student"])
        self.ema.load_state_dict(state["ema"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.schedule.load_state_dict(state["schedule"])

    def train(self, mode: bool = True) -> None:
        self.student.train(mode)
        self.teacher.eval()  # frozen whatever the loop asks


# ----------------------------------------------------------------------------- files

def student_config(teacher: nn.Module, cfg: DistillConfig) -> dict:
    """What shapes a student's weights: its teacher's policy_config and the student's sizes
    (recorded in a distillation checkpoint, checked by `load_student`)."""
    sizes = {k: getattr(cfg, k) for k in ("width", "depth", "heads")}
    if cfg.student != "one_step":  # recorded only for the other kinds: older checkpoints lack it
        sizes["student"] = cfg.student
    return {"teacher": policy_config(teacher), "DistillConfig": sizes}


def load_teacher(ckpt_path: str | Path, data: TrainingData, flow_cfg: FlowConfig, il_cfg: ILConfig,
                 actor: str = "flow") -> nn.Module:
    """The AR-NF actor of an NF-IQL checkpoint (notebook 03) as a FlowPolicy in eval mode with
    requires_grad False: the teacher of the distillation. A checkpoint made for another model
    is refused in one line naming the file and the setting."""
    model = build_policy("flow", data, flow_cfg, il_cfg)
    state = load_checkpoint(ckpt_path)
    if actor not in state.get("actors", {}):
        raise KeyError(f"{ckpt_path}: no actor {actor!r} (not an NF-IQL checkpoint?); it holds "
                       f"{sorted(state.get('actors', state))}")
    saved = state.get("model_config", {}).get("actors", {})
    if actor not in saved:
        raise KeyError(f"{ckpt_path}: no model_config record of the actor {actor!r} (not an NF-IQL "
                       f"checkpoint?); it holds {sorted(state)}")
    check_model_config(saved[actor], policy_config(model), ckpt_path)
    try:
        model.load_state_dict(state["actors"][actor])
    except RuntimeError as e:
        raise ValueError(f"{ckpt_path}: the actor {actor!r} does not fit a flow policy of these "
                         f"settings: {load_error(e)}") from None
    return model.eval().requires_grad_(False)


def build_student(teacher: nn.Module, cfg: DistillConfig, seed: int = 0) -> nn.Module:
    """A fresh student of kind `cfg.student` for `teacher`, initialised from `seed`."""
    torch.manual_seed(seed)
    return make_student(teacher.flow_cfg, cfg, cfg.student)


def load_student(ckpt_path: str | Path, teacher: nn.Module, cfg: DistillConfig,
                 weights: str = "ema") -> OneStepPolicy:
    """A distillation checkpoint as the deployable OneStepPolicy (the teacher's encoder, then
    the student) in eval mode. weights: "ema" (the averaged student, the one to deploy) or
    "student" (the online weights). Refuses a checkpoint made for another teacher or size."""
    if weights not in ("ema", "student"):
        raise ValueError(f"load_student: weights must be 'ema' or 'student', got {weights!r}")
    student = make_student(teacher.flow_cfg, cfg, cfg.student)
    state = load_checkpoint(ckpt_path)
    if weights not in state:
        raise KeyError(f"{ckpt_path}: no {weights!r} weights (not a distillation checkpoint?); "
                       f"it holds {sorted(state)}")
    if "model_config" not in state:
        raise KeyError(f"{ckpt_path}: no 'model_config' record (not a distillation checkpoint?); "
                       f"it holds {sorted(state)}")
    check_model_config(state["model_config"], student_config(teacher, cfg), ckpt_path)
    try:
        student.load_state_dict(state[weights])
    except RuntimeError as e:
        raise ValueError(f"{ckpt_path}: the weights do not fit a student of these settings: "
                         f"{load_error(e)}") from None
    return OneStepPolicy(teacher.encoder, student.requires_grad_(False)).eval()
