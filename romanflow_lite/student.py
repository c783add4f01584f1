"""The one-step student g_psi of the distillation stage, paper section 3.4.

    (u^(1), ..., u^(L), a-hat) = g_psi(z; C)                                 (eq. 14)
    u^(r) ~ h^(L-r):  u^(1) ~ h^(L-1), ..., u^(L) ~ h^0 (the perturbed input chunk)

The teacher's inverse z -> a runs L blocks one after another, and each block one position
after another (H L sequential steps). The student is one bidirectional transformer (no mask:
every token sees every token) over [context tokens ; H latent tokens], so the whole chunk comes
out of one parallel pass. It has L + 1 stages of `DistillConfig.depth` layers each, with a
projection head after every stage: stage r reads out u^(r), the teacher's state after r of its
inverse blocks, and the last stage reads out the clean action chunk a-hat. Reading the states
out at successive depths (rather than all from the top) asks the student to walk the teacher's
reverse trajectory layer by layer, which is what the alignment term of eq. 15 supervises.

Context: the student takes the context tokens C (B, n_context, context_dim) that the frozen
teacher's encoder produces, so it has no encoder of its own. That is the simplest choice and
what a one-step deployment runs anyway (`OneStepPolicy`: the teacher's encoder, then the
student); the parameter counts below report the encoder once, beside both models.

The module knows nothing about simulators, files or notebooks.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import DistillConfig, FlowConfig
from .flow import soft_clip
from .nets import Layer, SelfAttention, Transformer, fp32_linear
from .noise import standard_normal


@dataclass
class StudentOutput:
    """What g_psi(z; C) returns (eq. 14)."""

    states: list[Tensor]  # [u^(1), ..., u^(L)], each (B, H, d); u^(r) predicts h^(L-r)
    actions: Tensor       # (B, H, d) a-hat, the clean action chunk


def sample_latent(student: nn.Module, context: Tensor, temperature: float,
                  generator: torch.Generator | None = None) -> Tensor:
    """z ~ N(0, temperature^2 I) of shape (B, H, d) for a student's `generate`, in its dtype and
    device (those of its `latent_pos`); temperature 0 gives z = 0."""
    if not temperature >= 0:
        raise ValueError(f"temperature must be >= 0, got {temperature}")
    p = student.latent_pos
    shape = (context.shape[0], student.flow_cfg.chunk, student.flow_cfg.action_dim)
    return temperature * standard_normal(shape, generator, p.dtype, p.device)


class OneStepStudent(nn.Module):
    """g_psi: (z (B, H, d), context C (B, n_context, context_dim)) -> StudentOutput.

    The chunk and context sizes and L come from the teacher's FlowConfig; width, depth (layers
    per stage) and heads from the DistillConfig.
    """

    def __init__(self, flow_cfg: FlowConfig, cfg: DistillConfig):
        super().__init__()
        if not isinstance(flow_cfg, FlowConfig) or not isinstance(cfg, DistillConfig):
            raise TypeError(f"OneStepStudent(flow_cfg: FlowConfig, cfg: DistillConfig), got "
                            f"{type(flow_cfg).__name__}, {type(cfg).__name__}")
        W = cfg.width
        self.flow_cfg, self.cfg = flow_cfg, cfg
        self.n_stages = flow_cfg.n_blocks  # L: one state per teacher block
        self.context_in = nn.Linear(flow_cfg.context_dim, W)
        self.latent_in = nn.Linear(flow_cfg.action_dim, W)
        self.context_pos = nn.Parameter(0.02 * torch.randn(flow_cfg.n_context, W))
        self.latent_pos = nn.Parameter(0.02 * torch.randn(flow_cfg.chunk, W))
        # L + 1 stages: L states, then the action chunk
        self.stages = nn.ModuleList(
            nn.ModuleList(Layer(W, cfg.heads) for _ in range(cfg.depth))
            for _ in range(self.n_stages + 1))
        # pre-LN layers leave the residual stream unnormalised: each head normalises its read-out
        self.heads = nn.ModuleList(nn.Sequential(nn.LayerNorm(W), nn.Linear(W, flow_cfg.action_dim))
                                   for _ in range(self.n_stages + 1))

    def _check(self, name: str, x: Tensor, tail: tuple[int, int], labels: str,
               batch: int | None = None) -> Tensor:
        if not isinstance(x, Tensor):
            raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
        if x.ndim != 3 or tuple(x.shape[1:]) != tail or (batch is not None and x.shape[0] != batch):
            B = "B" if batch is None else batch
            raise ValueError(f"student {name}: expected shape ({B}, {tail[0]}, {tail[1]}) = "
                             f"(batch, {labels}), got {tuple(x.shape)}")
        return x

    def _inputs(self, z: Tensor, context: Tensor) -> Tensor:
        """The checked inputs as tokens [context ; latents], (B, n_context + H, width)."""
        c = self.flow_cfg
        z = self._check("z", z, (c.chunk, c.action_dim), "chunk H, action_dim d")
        context = self._check("context", context, (c.n_context, c.context_dim),
                              "n_context, context_dim", z.shape[0])
        return torch.cat([self.context_in(context) + self.context_pos,
                          self.latent_in(z) + self.latent_pos], dim=1)

    def forward(self, z: Tensor, context: Tensor) -> StudentOutput:
        """One parallel pass: every stage's read-out of the latent tokens (eq. 14)."""
        c = self.flow_cfg
        x = self._inputs(z, context)
        outs = []
        for stage, head in zip(self.stages, self.heads):
            for layer in stage:
                x = layer(x)  # mask None: bidirectional
            outs.append(head(x[:, c.n_context:]))
        return StudentOutput(states=outs[:-1], actions=outs[-1])

    def generate(self, context: Tensor, temperature: float = 0.0,
                 generator: torch.Generator | None = None) -> Tensor:
        """Actions (B, H, d) from z ~ N(0, temperature^2 I) in one pass; temperature 0 (the
        default) gives z = 0, the chunk the student is evaluated with."""
        return self.actions(sample_latent(self, context, temperature, generator), context)

    def actions(self, z: Tensor, context: Tensor) -> Tensor:
        """a-hat (B, H, d) alone: `forward(z, context).actions`, bit for bit, by the same
        operations in the same order (tests/test_distill.py), done the way a deployment needs.

        Acting needs no state read-outs, so the L state heads are skipped, and each layer runs
        as plain functional calls on its parameters (`_layer`) instead of nine nested module
        calls. At batch 1 a pass is mostly per-call overhead (7 tokens of width 96), so these
        two cut a lite student's pass by 18-22% (H = 5 and 10, 1 thread, interleaved, on the
        2-core course machine shared with other jobs), and by 6-8% at batch 50, where the
        arithmetic counts. (`decode.FastCache` does the same for the teacher's steps.)"""
        x = self._inputs(z, context)
        for stage in self.stages:
            for layer in stage:
                x = _layer(layer, x)
        norm, out = self.heads[-1]
        h = F.layer_norm(x[:, self.flow_cfg.n_context:], norm.normalized_shape, norm.weight,
                         norm.bias, norm.eps)
        return F.linear(h, out.weight, out.bias)


def _layer_norm(ln: nn.LayerNorm, x: Tensor) -> Tensor:
    return F.layer_norm(x, ln.normalized_shape, ln.weight, ln.bias, ln.eps)


def _attention(attn: SelfAttention, x: Tensor) -> Tensor:
    """`nets.SelfAttention.forward(x)` without a mask or cache, as functional calls."""
    B, T, W = x.shape
    qkv = F.linear(x, attn.qkv.weight, attn.qkv.bias)
    q, k, v = qkv.view(B, T, 3, attn.heads, W // attn.heads).permute(2, 0, 3, 1, 4)
    y = F.scaled_dot_product_attention(q, k, v)
    return F.linear(y.transpose(1, 2).reshape(B, T, W), attn.proj.weight, attn.proj.bias)


def _layer(layer: Layer, x: Tensor) -> Tensor:
    """`nets.Layer.forward(x)` (no mask: bidirectional) as functional calls on its parameters:
    x + Attn(LN x), then x + MLP(LN x), the same operations in the same order."""
    x = x + _attention(layer.attn, _layer_norm(layer.ln1, x))
    up, _, down = layer.mlp  # nn.GELU() is F.gelu
    return x + F.linear(F.gelu(F.linear(_layer_norm(layer.ln2, x), up.weight, up.bias)),
                        down.weight, down.bias)


class OneStepPolicy(nn.Module):
    """The deployed one-step policy: the (teacher's) context encoder, then the student."""

    def __init__(self, encoder: nn.Module, student: OneStepStudent):
        super().__init__()
        self.encoder, self.student = encoder, student

    @torch.no_grad()
    def act(self, obs, task, temperature: float = 0.0, generator: torch.Generator | None = None,
            decode: str | None = None) -> np.ndarray:
        """Action chunks (B, H, d) in [-1, 1], as FlowPolicy.act; `decode` is accepted for a
        common interface and ignored (there is no sequential decode)."""
        p = self.student.latent_pos
        obs = torch.as_tensor(np.asarray(obs), dtype=p.dtype, device=p.device)
        task = torch.as_tensor(np.asarray(task), dtype=torch.long, device=p.device)
        a = self.student.generate(self.encoder(obs, task), temperature, generator)
        return a.clamp(-1, 1).cpu().numpy()


def count_parameters(module: nn.Module) -> int:
    """Number of parameter entries of a module (trainable or not; buffers excluded)."""
    return sum(p.numel() for p in module.parameters())


def parameter_counts(teacher: nn.Module, student: OneStepStudent) -> dict:
    """The student's size beside the teacher's (a FlowPolicy: `.encoder` and `.flow`).

    encoder: shared by both deployments; teacher = encoder + flow, one_step = encoder + student;
    ratio = student / flow (the part the distillation replaces)."""
    encoder, flow, stu = (count_parameters(m) for m in (teacher.encoder, teacher.flow, student))
    return {"encoder": encoder, "flow": flow, "student": stu, "teacher": encoder + flow,
            "one_step": encoder + stu, "ratio": stu / flow}


# ----------------------------------------------------------------------------- affine student

class AffineStage(nn.Module):
    """One stage of `AffineStudent`: u_r = u_{r-1} * exp(s_r) + mu_r (the form of the teacher's
    block inverse), with (mu_r, s_r) read out by a bidirectional transformer over [context
    tokens ; u_{r-1} tokens]. Its own input projections and position embeddings, as each teacher
    block has; the log-scale soft clipped at the teacher's log_scale_bound. The read-out head is
    zero-initialised: mu = s = 0, so a fresh stage is the identity map, exactly."""

    def __init__(self, flow_cfg: FlowConfig, cfg: DistillConfig):
        super().__init__()
        W = cfg.width
        self.n_context, self.bound = flow_cfg.n_context, flow_cfg.log_scale_bound
        self.context_in = nn.Linear(flow_cfg.context_dim, W)
        self.latent_in = nn.Linear(flow_cfg.action_dim, W)
        self.context_pos = nn.Parameter(0.02 * torch.randn(flow_cfg.n_context, W))
        self.latent_pos = nn.Parameter(0.02 * torch.randn(flow_cfg.chunk, W))
        self.transformer = Transformer(W, cfg.depth, cfg.heads)
        self.head = nn.Linear(W, 2 * flow_cfg.action_dim)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def _tokens(self, u: Tensor, context: Tensor) -> Tensor:
        return torch.cat([self.context_in(context) + self.context_pos,
                          self.latent_in(u) + self.latent_pos], dim=1)

    def _update(self, u: Tensor, out: Tensor) -> Tensor:
        # mu and s in float32 under bf16 autocast: s goes through exp, and u stays float32
        mu, s = fp32_linear(self.head, out).chunk(2, dim=-1)
        return u * torch.exp(soft_clip(s, self.bound)) + mu

    def forward(self, u: Tensor, context: Tensor) -> Tensor:
        out = self.transformer(self._tokens(u, context))  # mask None: bidirectional
        return self._update(u, out[:, self.n_context:])

    def fast(self, u: Tensor, context: Tensor) -> Tensor:
        """`forward`, bit for bit in float32 and float64, as plain functional calls (`_layer`):
        the deployment path (`AffineStudent.actions`). Under bf16 autocast use `forward`."""
        x = self._tokens(u, context)
        for layer in self.transformer.layers:
            x = _layer(layer, x)
        out = _layer_norm(self.transformer.ln_out, x[:, self.n_context:])
        mu, s = F.linear(out, self.head.weight, self.head.bias).chunk(2, dim=-1)
        return u * torch.exp(soft_clip(s, self.bound)) + mu


class AffineStudent(nn.Module):
    """g_psi (eq. 14) as an affine chain that starts from z and updates it, u^(0) = z,

        u^(r) = u^(r-1) * exp(s_r) + mu_r,   (mu_r, s_r) = stage_r(C, u^(r-1)),   r = 1..L

    u^(r) predicts the teacher's h^(L-r) (eq. 15), so u^(L) predicts h^0, the noised chunk.
    With `denoise_stage` (the default) one more stage of the same form maps u^(L) to a-hat, the
    clean chunk: L + 1 stages, as OneStepStudent and the paper's student have, and the two
    data-branch targets h^0 = a~ and a never pull on one read-out. Without it a-hat = u^(L)
    (L stages, the match of Distiller(denoise=False), whose a-hat target is h^0).

    Where OneStepStudent embeds z once and must carry it through its residual stream, here z
    is the running estimate itself: a stage whose transformer has learnt nothing passes u on
    unchanged, and to forget z a stage must learn to cancel it, shrinking u (s_r is soft
    clipped at -log_scale_bound, a factor e^-5 per stage) or subtracting mu_r = -u exp(s_r)
    + f(C). Keeping z is the default, not something to learn; it is not a hard guarantee. At
    initialisation every head is zero, every stage the identity: the student returns z exactly
    and d a-hat / dz = I. The read-out ends as the teacher's and OneStepStudent's do: no bound
    in the pass (the teacher's inverse returns h^0 unbounded too), the clamp to [-1, 1] in
    `OneStepPolicy.act`, which takes this student as it takes a OneStepStudent.

    Returns the StudentOutput of OneStepStudent (states [u^(1), ..., u^(L)], actions), so
    distill.Distiller trains it unchanged. Sizes as OneStepStudent: chunk, context and L from
    the teacher's FlowConfig, width, depth (layers per stage) and heads from the DistillConfig.
    """

    def __init__(self, flow_cfg: FlowConfig, cfg: DistillConfig, denoise_stage: bool = True):
        super().__init__()
        if not isinstance(flow_cfg, FlowConfig) or not isinstance(cfg, DistillConfig):
            raise TypeError(f"AffineStudent(flow_cfg: FlowConfig, cfg: DistillConfig), got "
                            f"{type(flow_cfg).__name__}, {type(cfg).__name__}")
        self.flow_cfg, self.cfg = flow_cfg, cfg
        self.n_stages = flow_cfg.n_blocks  # L: one state per teacher block
        self.denoise_stage = bool(denoise_stage)
        self.stages = nn.ModuleList(AffineStage(flow_cfg, cfg)
                                    for _ in range(self.n_stages + self.denoise_stage))

    @property
    def latent_pos(self) -> Tensor:
        """The first stage's latent position embedding: where OneStepPolicy.act and `generate`
        read the student's dtype and device, as they do on a OneStepStudent."""
        return self.stages[0].latent_pos

    def _inputs(self, z: Tensor, context: Tensor) -> tuple[Tensor, Tensor]:
        c = self.flow_cfg  # OneStepStudent's checks, so the errors read the same
        z = OneStepStudent._check(self, "z", z, (c.chunk, c.action_dim), "chunk H, action_dim d")
        context = OneStepStudent._check(self, "context", context, (c.n_context, c.context_dim),
                                        "n_context, context_dim", z.shape[0])
        return z, context

    def forward(self, z: Tensor, context: Tensor) -> StudentOutput:
        """g_psi(z; C) in one parallel pass through the affine chain: every u^(r) and a-hat (eq. 14)."""
        u, context = self._inputs(z, context)
        outs = []
        for stage in self.stages:
            u = stage(u, context)
            outs.append(u)
        return StudentOutput(states=outs[: self.n_stages], actions=outs[-1])

    def actions(self, z: Tensor, context: Tensor) -> Tensor:
        """a-hat (B, H, d) alone: `forward(z, context).actions`, bit for bit, each stage as
        functional calls (`AffineStage.fast`); the states are on the way, so nothing is skipped."""
        u, context = self._inputs(z, context)
        for stage in self.stages:
            u = stage.fast(u, context)
        return u

    def generate(self, context: Tensor, temperature: float = 0.0,
                 generator: torch.Generator | None = None) -> Tensor:
        """Actions (B, H, d) from z ~ N(0, temperature^2 I), drawn as OneStepStudent.generate
        draws it; temperature 0 (the default) gives z = 0."""
        return self.actions(sample_latent(self, context, temperature, generator), context)


STUDENTS = ("one_step", "affine")  # the students `make_student` builds


def make_student(flow_cfg: FlowConfig, cfg: DistillConfig, kind: str = "one_step") -> nn.Module:
    """A fresh student for a teacher of `flow_cfg` (seed torch first for reproducible weights):
    "one_step" OneStepStudent, "affine" AffineStudent (with its denoising stage)."""
    if kind == "one_step":
        return OneStepStudent(flow_cfg, cfg)
    if kind == "affine":
        return AffineStudent(flow_cfg, cfg)
    raise ValueError(f"unknown student kind {kind!r}: choose one of {', '.join(STUDENTS)}")
