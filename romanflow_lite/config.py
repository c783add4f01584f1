"""One small dataclass per stage, each with `smoke`, `lite` and `full` presets.

`smoke` only proves that every code path runs (CI, minutes); `lite` is the default
reproduction on a 2-core CPU (hours); `full` is as close to the paper as a CPU allows.
Get a preset with `FlowConfig.at("lite")`, changing a few fields with `FlowConfig.at("lite", n_blocks=2)`.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

SCALES = ("smoke", "lite", "full")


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


@dataclass(frozen=True)
class FlowConfig(_Preset):
    """Sizes of the conditional AR-NF (paper eq. 2-5, DESIGN.md section 4)."""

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


@dataclass(frozen=True)
class EvalConfig(_Preset):
    """Evaluation protocol (evaluate.py): held-out goal variations, success at any step.

    Every episode of a task gets its own held-out layout (MetaWorld ids 40, 41, ...: see
    envs.eval_goal_ids; robosuite placements 40 + k), so episode counts are distinct episodes.
    """

    episodes_per_task: int = 20             # MetaWorld episodes per task
    robosuite_episodes_per_task: int = 20   # robosuite episodes per task (500 steps each)
    seeds: tuple = (0, 1, 2)                # evaluation seeds (policy sampling noise)
    max_envs: int = 50                      # envs stepped together in one batched loop
    video_episodes: int = 1                 # episodes per task recorded as mp4 (notebook 07)

    PRESETS: ClassVar[dict[str, dict]] = {
        "smoke": dict(episodes_per_task=2, robosuite_episodes_per_task=1, seeds=(0,)),
        "lite": dict(episodes_per_task=20, robosuite_episodes_per_task=20, seeds=(0, 1, 2)),
        "full": dict(episodes_per_task=50, robosuite_episodes_per_task=50, seeds=(0, 1, 2)),
    }


@dataclass(frozen=True)
class CollectConfig(_Preset):
    """Offline data generation (collect.py, notebook 00): episodes, calibration, workers.

    The operator mix and the perturbation strengths at multiplier 1 live in collect.py; the
    calibration finds one multiplier per task by `cal_iters` bisection probes of `cal_episodes`
    episodes each (0 probes: multiplier 1, uncalibrated).
    """

    tasks: tuple = ()                        # MetaWorld tasks; () means all 50 of MT50
    episodes_per_task: int = 50              # MetaWorld episodes per task
    robosuite_tasks: tuple = ("lift", "can", "square")
    robosuite_episodes: int = 60             # robosuite episodes per task (500 steps at most)
    target_success: float = 0.5              # per-task success the calibration aims at
    cal_episodes: int = 10                   # MetaWorld episodes per bisection probe
    cal_iters: int = 4                       # MetaWorld bisection probes
    robosuite_cal_episodes: int = 6
    robosuite_cal_iters: int = 3
    workers: int = 2                         # generation processes
    seed: int = 0

    PRESETS: ClassVar[dict[str, dict]] = {
        "smoke": dict(tasks=("reach", "drawer-open", "pick-place"), episodes_per_task=3,
                      robosuite_tasks=("lift",), robosuite_episodes=2, cal_episodes=4, cal_iters=2,
                      robosuite_cal_iters=0),
        "lite": dict(),
        "full": dict(episodes_per_task=100, robosuite_episodes=200, cal_episodes=20, cal_iters=5,
                     robosuite_cal_episodes=10, robosuite_cal_iters=4),
    }


@dataclass(frozen=True)
class ILConfig(_Preset):
    """Stage I, likelihood training of a chunk policy (paper eq. 6; train.py, il.py)."""

    steps: int = 8000            # MetaWorld MT50: one multitask network
    robosuite_steps: int = 1000  # robosuite: one network per task, ~30x less data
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

    PRESETS: ClassVar[dict[str, dict]] = {
        "smoke": dict(steps=30, robosuite_steps=20, batch_size=64, warmup=5, val_every=10,
                      val_batches=2, ckpt_every=10, encoder_hidden=64),
        "lite": dict(steps=8000, robosuite_steps=1000, val_every=500, ckpt_every=1000),
        "full": dict(steps=50000, robosuite_steps=20000, warmup=2000, ckpt_every=5000),
    }


@dataclass(frozen=True)
class NFIQLConfig(_Preset):
    """Stage II, NF-IQL post-training (paper eq. 7-12, Algorithm 1; offline_rl.py, notebook 03).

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
    gamma: float = 0.995
    robosuite_gamma: float = 0.997
    tau: float = 0.75            # expectile of V
    beta: float = 0.5            # advantage temperature (on the normalised scale if adv_norm)
    clip: float = 5.0            # weights clipped from above at this value
    robosuite_clip: float = 20.0
    adv_norm: bool = True        # divide A by a running std before exp(beta A)
    adv_norm_decay: float = 0.99  # EMA decay of that std
    reward_scale: float = 1.0    # r <- reward_scale * r (sparse 0/1 success reward)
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
    robosuite_warmup_steps: int = 500
    robosuite_steps: int = 500
    batch_size: int = 128        # the paper's MT50 batch
    grad_clip: float = 1.0
    log_every: int = 100
    ckpt_every: int = 500

    PRESETS: ClassVar[dict[str, dict]] = {
        "smoke": dict(critic_width=32, critic_depth=1, critic_heads=2, value_hidden=64,
                      warmup_steps=10, steps=10, robosuite_warmup_steps=5, robosuite_steps=5,
                      actor_warmup=2, batch_size=32, log_every=5, ckpt_every=5),
        "lite": dict(),
        "full": dict(warmup_steps=5000, steps=30000, robosuite_warmup_steps=5000, polyak=0.005,
                     robosuite_steps=20000, critic_lr=1e-4, actor_lr=2e-5, actor_warmup=1000,
                     ckpt_every=2000, log_every=200),
    }
