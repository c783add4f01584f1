"""One small dataclass per stage, each with `smoke`, `lite` and `full` presets.

`smoke` only proves that every code path runs (CI, minutes); `lite` is the default
reproduction on a 2-core CPU (hours); `full` is as close to the paper as a CPU allows.
Get a preset with `FlowConfig.at("lite")`, changing a few fields with `FlowConfig.at("lite", n_blocks=2)`.

What differs between benchmarks (chunk length, action size, steps, discount, clip, episode
counts) is not here: each benchmark record in `sim/benchmarks.py` holds its overrides, and
`benchmark.config(ILConfig, "lite")` applies them. The presets here are the values every
benchmark shares, and the dataclass defaults are MetaWorld MT50's at `lite`.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import ClassVar

SCALES = ("smoke", "lite", "full")
# how a stage's training passes compute (trainer.autocast): "auto" picks bf16 autocast where the
# CPU has bf16 matrix units (trainer.cpu_bf16_units), else fp32; inverses and evaluation are fp32
PRECISIONS = ("auto", "bf16", "fp32")


def check_scale(scale: str) -> str:
    """Return `scale` if it is known, else raise a ValueError that lists the valid ones."""
    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}: choose one of {', '.join(SCALES)}")
    return scale


class _Preset:
    """Mixin: `PRESETS[scale]` holds the overrides of the dataclass defaults at that scale."""

    PRESETS: ClassVar[dict[str, dict]] = {}

    @classmethod
    def at(cls, scale: str, **overrides):
        check_scale(scale)
        fields = {f.name for f in dataclasses.fields(cls)}
        values = {**cls.PRESETS.get(scale, {}), **overrides}
        unknown = sorted(set(values) - fields)
        if unknown:
            raise TypeError(f"{cls.__name__} has no field(s) {unknown}; fields are {sorted(fields)}")
        return cls(**values)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def _require_precision(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"{type(self).__name__}.precision must be one of "
                             f"{', '.join(PRECISIONS)}, got {self.precision!r}")

    def _require_finite(self) -> None:
        """No NaN or infinity in a number field: NaN fails every comparison, so a range check
        alone would let it through into the losses."""
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, numbers.Real) and not math.isfinite(v):
                raise ValueError(f"{type(self).__name__}.{f.name} must be finite, got {v!r}")

    def _require_sizes(self, *names: str) -> None:
        """Each of `names` an integer >= 1, and `heads` dividing `width` (the attention split)."""
        for name in names:
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{type(self).__name__}.{name} must be an integer >= 1, got {value!r}")
        if hasattr(self, "width") and self.width % self.heads:
            raise ValueError(f"{type(self).__name__}.width {self.width} is not divisible by "
                             f"{type(self).__name__}.heads {self.heads}")


@dataclass(frozen=True)
class FlowConfig(_Preset):
    """Sizes of the conditional AR-NF (paper eq. 2-5; `flow.py`). Checked when built."""

    action_dim: int = 4          # d: MetaWorld 4, robosuite 7
    chunk: int = 5               # H: MetaWorld 5, robosuite 10
    context_dim: int = 64        # width of each incoming context token
    n_context: int = 2           # number of context tokens
    n_blocks: int = 4            # L flow blocks
    width: int = 128             # transformer width inside a block
    depth: int = 2               # transformer layers per block
    heads: int = 4
    log_scale_bound: float = 5.0  # |s| <= bound (tanh soft clip)
    train_noise: float = 0.05    # Gaussian noise added to dataset actions during NLL training

    PRESETS: ClassVar[dict[str, dict]] = {
        "smoke": dict(n_blocks=2, width=32, depth=1, heads=2),
        "lite": dict(n_blocks=4, width=128, depth=2, heads=4),
        "full": dict(n_blocks=6, width=256, depth=2, heads=8),
    }

    def __post_init__(self):
        self._require_sizes("action_dim", "chunk", "context_dim", "n_context", "n_blocks", "width",
                            "depth", "heads")
        if not self.log_scale_bound > 0:
            raise ValueError(f"FlowConfig.log_scale_bound must be > 0, got {self.log_scale_bound}")
        if not self.train_noise >= 0:
            raise ValueError(f"FlowConfig.train_noise must be >= 0, got {self.train_noise}")


@dataclass(frozen=True)
class EvalConfig(_Preset):
    """Evaluation protocol (`sim/rollout.py`): held-out layouts, success at any step.

    Every episode of a task gets its own held-out layout (the benchmark record's `eval_ids`),
    so episode counts are distinct episodes. `seeds` are the stage seeds: each seeds a stage's
    training run (IL, BC, NF-IQL of seed s from IL of seed s, the baselines, the students) and
    its evaluation (policy sampling noise), so two rows evaluated under one seed form a pair.
    """

    episodes_per_task: int = 20             # evaluation episodes per task
    seeds: tuple = (0, 1, 2)                # stage seeds (see above)
    max_envs: int = 50                      # envs stepped together in one batched loop
    max_steps: int | None = None            # episodes end (failed) after this many steps; None: horizon
    video_episodes: int = 1                 # episodes per task recorded as mp4 (notebook 07)

    PRESETS: ClassVar[dict[str, dict]] = {
        # smoke only proves the code runs: short episodes keep every notebook within its minutes
        # (a 500-step robosuite episode of a sampling flow took about 30 s on a loaded machine)
        "smoke": dict(seeds=(0,), max_steps=60),
        "lite": dict(seeds=(0, 1, 2)),
        "full": dict(seeds=(0, 1, 2)),
    }


@dataclass(frozen=True)
class CollectConfig(_Preset):
    """Offline data generation (`sim/collect.py`, notebook 00): episodes, calibration, workers.

    The operator mix and the perturbation strengths at multiplier 1 live in collect.py; the
    calibration finds one multiplier per task by `cal_iters` bisection probes of `cal_episodes`
    episodes each (0 probes: multiplier 1, uncalibrated).
    """

    tasks: tuple = ()                        # the benchmark's tasks to generate; (): all of them
    episodes_per_task: int = 50
    target_success: float = 0.5              # per-task success the calibration aims at
    cal_episodes: int = 10                   # episodes per bisection probe
    cal_iters: int = 4                       # bisection probes
    workers: int = 2                         # generation processes
    seed: int = 0


@dataclass(frozen=True)
class ILConfig(_Preset):
    """Stage I, likelihood training of a chunk policy (paper eq. 6; trainer.py, il.py)."""

    steps: int = 8000            # gradient steps (per network: robosuite trains one per task)
    batch_size: int = 256
    lr: float = 3e-4
    warmup: int = 500            # linear warm-up steps, then cosine decay to lr_floor * lr
    lr_floor: float = 0.05
    grad_clip: float = 1.0
    val_fraction: float = 0.1    # episodes held out for validation NLL
    val_every: int = 1000
    val_batches: int = 8
    ckpt_every: int = 2000
    encoder_hidden: int = 256
    temperature: float = 0.5     # sampling temperature of the AR-NF at evaluation (z = T * eps)
    precision: str = "auto"      # training passes: "auto" | "bf16" | "fp32" (PRECISIONS)

    PRESETS: ClassVar[dict[str, dict]] = {
        "smoke": dict(batch_size=64, warmup=5, val_every=10, val_batches=2, ckpt_every=10,
                      encoder_hidden=64),
        "lite": dict(val_every=500, ckpt_every=1000),
        "full": dict(warmup=2000, ckpt_every=5000),
    }

    def __post_init__(self):
        self._require_precision()


@dataclass(frozen=True)
class NFIQLConfig(_Preset):
    """Stage II, NF-IQL post-training (paper eq. 8-13, Algorithm 1; offline_rl.py, notebook 03).

    Paper values for MT50 (appendix table): tau 0.75, beta 45, clip 5, gamma 0.995, critic
    warm-up 5k, critic lr 5e-5, actor lr 5e-6, batch 128. At lite scale the stage is about 20x
    shorter, so the learning rates are larger. The weight's sharpness is set by beta * std(A),
    not by beta alone (the std of A depends on the reward scale and on how far the critic has
    converged): with `adv_norm` the advantage is divided by a running std of A before the
    weight, so `beta` reads on that normalised scale and means the same at every scale and
    reward. beta 0.5 weights a chunk one std above V 1.65 times one at V and one std below
    0.61 times (ESS about 0.8 of the batch for Gaussian-shaped A); notebook 03 shows the choice.
    """

    n_critics: int = 2           # M
    critic_width: int = 128
    critic_depth: int = 2
    critic_heads: int = 4
    value_hidden: int = 256
    value_width: int = 64        # width of each context token of V's encoder
    gamma: float = 0.995         # the paper's appendix table: MT50 0.995, RoboMimic 0.997
    tau: float = 0.75            # expectile of V
    beta: float = 0.5            # advantage temperature (on the normalised scale if adv_norm)
    clip: float = 5.0            # weights clipped from above (paper: MT50 5, RoboMimic 20)
    adv_norm: bool = True        # divide A by a running std before exp(beta A)
    adv_norm_decay: float = 0.99  # EMA decay of that std
    reward_scale: float = 1.0    # r <- reward_scale * r (sparse 0/1 success reward)
    hubl_alpha: float = 0.0      # HUBL relabeling strength alpha (hubl.py); 0: eq. 8's targets
    # target critics: w_bar <- (1 - polyak) w_bar + polyak w. Each Q -> V round moves value H
    # steps back from a success and waits ~1/polyak steps for the targets, so 0.005 left V at
    # a fifth of its level after 2500 warm-up steps on MT50 lite; 0.05 had settled by 2000
    # (notebook 03, section 4)
    polyak: float = 0.05
    critic_lr: float = 3e-4
    actor_lr: float = 5e-5
    actor_warmup: int = 100      # linear actor lr warm-up after the critic warm-up
    warmup_steps: int = 2000     # critics and V only, actor frozen
    steps: int = 2000            # joint updates after the warm-up
    batch_size: int = 128        # the paper's MT50 batch
    grad_clip: float = 1.0
    log_every: int = 100
    ckpt_every: int = 500
    precision: str = "auto"      # training passes: "auto" | "bf16" | "fp32" (PRECISIONS)

    PRESETS: ClassVar[dict[str, dict]] = {
        "smoke": dict(critic_width=32, critic_depth=1, critic_heads=2, value_hidden=64,
                      actor_warmup=2, batch_size=32, log_every=5, ckpt_every=5),
        "lite": dict(),
        "full": dict(polyak=0.005, critic_lr=1e-4, actor_lr=2e-5, actor_warmup=1000,
                     ckpt_every=2000, log_every=200),
    }

    def __post_init__(self):
        self._require_precision()
        self._require_finite()
        self._require_sizes("n_critics", "critic_width", "critic_depth", "critic_heads",
                            "value_hidden", "value_width", "batch_size", "log_every", "ckpt_every")
        # (low, high, closed at low, closed at high): the ranges the equations need
        ranges = {"gamma": (0, 1, False, True), "tau": (0, 1, False, False),
                  "hubl_alpha": (0, 1, True, True), "polyak": (0, 1, False, True),
                  "adv_norm_decay": (0, 1, True, False), "beta": (0, None, True, None),
                  "clip": (0, None, False, None), "reward_scale": (0, None, False, None),
                  "critic_lr": (0, None, False, None), "actor_lr": (0, None, True, None),
                  "grad_clip": (0, None, False, None), "actor_warmup": (0, None, True, None),
                  "warmup_steps": (0, None, True, None), "steps": (0, None, True, None)}
        for name, (low, high, low_in, high_in) in ranges.items():
            v = getattr(self, name)
            ok = (v >= low if low_in else v > low) and (
                high is None or (v <= high if high_in else v < high))
            if not ok:
                where = (("[" if low_in else "(") + f"{low}, " + (f"{high}" if high is not None else "inf")
                         + ("]" if high_in else ")"))
                raise ValueError(f"NFIQLConfig.{name} must lie in {where}, got {v!r}")

@dataclass(frozen=True)
class DistillConfig(_Preset):
    """Stage III, one-step distillation (paper eq. 14-17; student.py, distill.py).

    Paper defaults (appendix table): 20k steps, batch 64, student lr 1e-4, Adam without weight
    decay, gradient clip 1, prior-loss weight lambda_p 1, prior-sample fraction 1, prior
    temperature 0.5, EMA decay 0.9999. The student has one stage per teacher block plus one for
    the action chunk (the paper's 7 student blocks against 6 flow blocks); `depth` is the
    transformer layers of each stage, so it is L + 1 stages of `depth` layers at `width`,
    narrower than the teacher's L blocks of FlowConfig.depth layers at FlowConfig.width.

    EMA: the paper's 0.9999 averages over 1 / (1 - 0.9999) = 10k steps, half of its 20k-step
    run, so the initial weights would still hold e^-2 = 14% of the average at the end. Here
    the horizon is a fraction of the stage's steps: decay = 1 - 1 / (ema_horizon * steps),
    with ema_horizon 0.1 giving decay = 1 - 10 / steps (0.9995 at 20k steps, 0.9975 at lite's
    4k), where the initial weights are down to e^-10 by the end. A horizon under one step
    (a smoke run) gives decay 0: the EMA is the student.
    """

    width: int = 96              # student transformer width (the teacher's lite width is 128)
    depth: int = 1               # transformer layers per stage (L + 1 stages)
    heads: int = 4
    steps: int = 4000
    batch_size: int = 64         # the paper's
    lr: float = 3e-4             # 4k steps instead of 20k: larger than the paper's 1e-4
    warmup: int = 200            # linear warm-up steps, then cosine decay to lr_floor * lr
    lr_floor: float = 0.1
    grad_clip: float = 1.0
    lambda_s: float = 1.0        # weight of the intermediate-state alignment (eq. 15)
    lambda_a: float = 1.0        # weight of the action-chunk reconstruction (eq. 15)
    lambda_p: float = 1.0        # weight of the prior branch (eq. 17)
    prior_fraction: float = 1.0  # share of the batch's contexts that also get a prior sample
    prior_temperature: float = 0.5  # z^p ~ N(0, T^2 I) (eq. 16)
    ema_horizon: float = 0.1     # EMA averaging horizon as a fraction of `steps` (see above)
    log_every: int = 200
    ckpt_every: int = 1000
    # the student's training passes (PRECISIONS). fp32: at lite sizes (width 96, batch 64) a
    # bf16 step measured no faster (147 against 146 ms of CPU time): the teacher's fp32 targets
    # and the small student's per-op costs dominate, so bf16 would change results for nothing
    precision: str = "fp32"
    # which student (student.STUDENTS): "one_step", eq. 14's transformer over [C; z]; "affine",
    # one stage per teacher block updating its estimate as u * exp(s) + mu from u_0 = z, which
    # starts as the identity of z (student.AffineStudent)
    student: str = "one_step"
    # the prior branch with K latents per context (the contexts are repeated K times), and a
    # term on each sample's deviation from its context's mean over the K, student against
    # teacher: the z-dependent part of the actions, which a mean-squared loss on whole chunks
    # barely weighs where the context explains most of the action (distill.deviation_error)
    prior_latents: int = 1
    lambda_dev: float = 0.0

    PRESETS: ClassVar[dict[str, dict]] = {
        "smoke": dict(width=16, depth=1, heads=2, steps=20, batch_size=16, warmup=2,
                      log_every=5, ckpt_every=10),
        "lite": dict(),
        "full": dict(width=192, depth=1, heads=8, steps=20000, lr=1e-4, warmup=1000,
                     log_every=500, ckpt_every=5000),
    }

    def __post_init__(self):
        self._require_sizes("width", "depth", "heads", "steps", "batch_size", "log_every", "ckpt_every")
        self._require_precision()
        if not (isinstance(self.prior_latents, int) and self.prior_latents >= 1):
            raise ValueError(f"DistillConfig.prior_latents must be an integer >= 1, got {self.prior_latents!r}")
        if self.lambda_dev > 0 and self.prior_latents < 2:
            raise ValueError("DistillConfig.lambda_dev > 0 needs prior_latents >= 2 (a deviation from the "
                             "mean over one latent is zero)")
        for name in ("lambda_s", "lambda_a", "lambda_p", "prior_temperature", "warmup", "lambda_dev"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"DistillConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.prior_fraction <= 1:
            raise ValueError(f"DistillConfig.prior_fraction must lie in (0, 1], got "
                             f"{self.prior_fraction}")
        if not self.ema_horizon > 0:
            raise ValueError(f"DistillConfig.ema_horizon must be > 0, got {self.ema_horizon}")
