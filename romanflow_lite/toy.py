"""Toy problems for notebook 01: a conditional two-mode path task and a Gaussian-MLP baseline.

The task: a point travels left to right through H waypoints in the plane and must pass a round
obstacle centred at (0, o). It goes over it or under it; which one depends on the context o
(an obstacle shifted up is usually passed below) but near o = 0 both happen about equally
often. The action chunk is the H x 2 array of waypoints. A unimodal Gaussian policy averages the
two modes and drives through the obstacle; an autoregressive flow can put mass on both.

Nothing here knows about files, simulators or notebooks; the flow itself lives in `flow.py`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, NamedTuple

import torch
from torch import nn
from tqdm.auto import tqdm

from .flow import diagonal_gaussian_log_prob


@dataclass(frozen=True)
class ObstacleTask:
    """Geometry and noise of the pass-the-obstacle task (all lengths in task units, |a| < 1)."""

    chunk: int = 8                 # H waypoints per chunk
    x_span: float = 0.8            # waypoints run from x = -x_span to x = +x_span
    radius: float = 0.15           # obstacle radius
    clearance: float = 0.10        # how far the demonstrator stays off the obstacle's edge
    offset_range: float = 0.25     # obstacle centre o ~ U(-offset_range, offset_range)
    side_temperature: float = 0.08  # p(pass above | o) = sigmoid(-o / side_temperature)
    bump_width: float = 0.35       # the path bends around the obstacle over this x-scale
    noise: float = 0.02            # per-coordinate Gaussian jitter of every waypoint

    def __post_init__(self):
        if self.chunk < 2:
            raise ValueError(f"ObstacleTask.chunk must be >= 2, got {self.chunk}")
        for name in ("x_span", "radius", "offset_range", "side_temperature", "bump_width"):
            if getattr(self, name) <= 0:
                raise ValueError(f"ObstacleTask.{name} must be > 0, got {getattr(self, name)}")
        if self.offset_range + self.radius + self.clearance + 4 * self.noise >= 1:
            raise ValueError("ObstacleTask: paths would leave (-1, 1); shrink offset_range, "
                             "radius, clearance or noise")


class ToyBatch(NamedTuple):
    context: torch.Tensor   # (B, 1, 1): the obstacle offset scaled to [-1, 1], one context token
    actions: torch.Tensor   # (B, H, 2): waypoints (x_j, y_j)
    offset: torch.Tensor    # (B,): obstacle centre y in task units
    above: torch.Tensor     # (B,) bool: the demonstrator passed above the obstacle


def waypoint_x(task: ObstacleTask) -> torch.Tensor:
    """The H x-coordinates the demonstrator visits, evenly spaced."""
    return torch.linspace(-task.x_span, task.x_span, task.chunk)


def mode_paths(offset: torch.Tensor, above: torch.Tensor, task: ObstacleTask) -> torch.Tensor:
    """Noise-free demonstrator paths (B, H, 2) for offsets o and sides (above / below).

    y(x) = (o +- (radius + clearance)) * exp(-x^2 / (2 w^2)): a bump that reaches its extreme
    right above or below the obstacle and flattens to y ~ 0 at both ends.
    """
    offset = torch.as_tensor(offset, dtype=torch.float32).reshape(-1)
    above = torch.as_tensor(above, dtype=torch.bool).reshape(-1)
    if offset.shape != above.shape:
        raise ValueError(f"mode_paths: offset shape {tuple(offset.shape)} != above shape "
                         f"{tuple(above.shape)}")
    x = waypoint_x(task)
    side = torch.where(above, 1.0, -1.0)
    peak = offset + side * (task.radius + task.clearance)
    y = peak[:, None] * torch.exp(-x**2 / (2 * task.bump_width**2))
    return torch.stack([x.expand_as(y), y], dim=-1)


def p_above(offset: torch.Tensor, task: ObstacleTask) -> torch.Tensor:
    """Probability that the demonstrator passes above an obstacle centred at y = offset."""
    return torch.sigmoid(-torch.as_tensor(offset) / task.side_temperature)


def context_of(offset: torch.Tensor, task: ObstacleTask) -> torch.Tensor:
    """The policy's context: one token holding the offset scaled to [-1, 1], shape (B, 1, 1)."""
    return (torch.as_tensor(offset, dtype=torch.float32) / task.offset_range).reshape(-1, 1, 1)


def sample_obstacle_paths(n: int, task: ObstacleTask = ObstacleTask(),
                          generator: torch.Generator | None = None) -> ToyBatch:
    """Draw n demonstrations: o ~ U(-R, R), side ~ Bernoulli(p_above(o)), path = mode + noise."""
    if n < 1:
        raise ValueError(f"sample_obstacle_paths: n must be >= 1, got {n}")
    offset = (2 * torch.rand(n, generator=generator) - 1) * task.offset_range
    above = torch.rand(n, generator=generator) < p_above(offset, task)
    clean = mode_paths(offset, above, task)
    actions = clean + task.noise * torch.randn(clean.shape, generator=generator)
    return ToyBatch(context_of(offset, task), actions, offset, above)


def path_clearance(actions: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Smallest distance (B,) from the polyline through the waypoints to the obstacle centre.

    The path is the chain of straight segments between consecutive waypoints; for each segment
    the closest point to the centre p is a + t (b - a) with t clamped to [0, 1].
    """
    if actions.ndim != 3 or actions.shape[-1] != 2:
        raise ValueError(f"path_clearance: actions must be (B, H, 2), got {tuple(actions.shape)}")
    offset = torch.as_tensor(offset, dtype=actions.dtype).reshape(-1)
    if offset.shape[0] != actions.shape[0]:
        raise ValueError(f"path_clearance: {offset.shape[0]} offsets for {actions.shape[0]} paths")
    centre = torch.stack([torch.zeros_like(offset), offset], dim=-1)[:, None, :]  # (B, 1, 2)
    a, b = actions[:, :-1], actions[:, 1:]
    ab = b - a
    t = (((centre - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)).clamp(0, 1)
    closest = a + t[..., None] * ab
    return (closest - centre).norm(dim=-1).amin(dim=1)


def hits_obstacle(actions: torch.Tensor, offset: torch.Tensor, task: ObstacleTask) -> torch.Tensor:
    """True (B,) where the path enters the obstacle disc."""
    return path_clearance(actions, offset) < task.radius


class GaussianMLP(nn.Module):
    """The unimodal baseline: pi(a | c) = N(a; m(c), diag sigma(c)^2) over the whole chunk.

    An MLP maps the flattened context to a mean and a log standard deviation for each of the
    H x d action numbers. Maximum likelihood puts the mean between the modes when the data
    has two of them, which is the failure the flow fixes.
    """

    def __init__(self, context_numel: int, chunk: int, action_dim: int, width: int = 64,
                 depth: int = 2, min_log_std: float = -7.0, max_log_std: float = 2.0):
        super().__init__()
        if min(context_numel, chunk, action_dim, width, depth) < 1:
            raise ValueError("GaussianMLP: context_numel, chunk, action_dim, width and depth "
                             "must all be >= 1")
        self.context_numel, self.chunk, self.action_dim = context_numel, chunk, action_dim
        self.min_log_std, self.max_log_std = min_log_std, max_log_std
        layers, d_in = [], context_numel
        for _ in range(depth):
            layers += [nn.Linear(d_in, width), nn.SiLU()]
            d_in = width
        layers.append(nn.Linear(d_in, 2 * chunk * action_dim))
        self.net = nn.Sequential(*layers)

    def forward(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return (mean, log_std), each (B, H, d)."""
        if context.ndim < 2 or context[0].numel() != self.context_numel:
            raise ValueError(f"GaussianMLP: context must be (B, ...) with {self.context_numel} "
                             f"numbers per example, got shape {tuple(context.shape)}")
        out = self.net(context.reshape(context.shape[0], -1))
        mean, log_std = out.reshape(-1, 2, self.chunk, self.action_dim).unbind(1)
        # Bound the log-std so a collapsed dimension cannot send the NLL to -infinity.
        return mean, log_std.clamp(self.min_log_std, self.max_log_std)

    def log_prob(self, actions: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """Exact log density (B,) of the chunk, summed over positions and dimensions."""
        want = (self.chunk, self.action_dim)
        if actions.ndim != 3 or tuple(actions.shape[1:]) != want:
            raise ValueError(f"GaussianMLP.log_prob: actions must be (B, {want[0]}, {want[1]}), "
                             f"got {tuple(actions.shape)}")
        mean, log_std = self(context)
        return diagonal_gaussian_log_prob(actions, mean, log_std)

    @torch.no_grad()
    def sample(self, context: torch.Tensor, temperature: float = 1.0,
               generator: torch.Generator | None = None) -> torch.Tensor:
        mean, log_std = self(context)
        eps = torch.randn(mean.shape, generator=generator)
        return mean + temperature * torch.exp(log_std) * eps


def nats_per_dim(log_prob: torch.Tensor, dims: int) -> float:
    """Mean negative log-likelihood per action number: -mean(log p) / (H d)."""
    return float(-log_prob.mean() / dims)


def fit(loss_fn: Callable[[int], torch.Tensor], parameters: Iterable[torch.nn.Parameter],
        steps: int, lr: float = 1e-3, clip: float = 1.0, desc: str = "train",
        evaluate: Callable[[], float] | None = None,
        eval_every: int = 100) -> tuple[list[float], list[tuple[int, float]]]:
    """Adam on `loss_fn(step)` for `steps` steps with gradient clipping and cosine decay.

    Returns the training losses and, when `evaluate` is given, (step, evaluate()) pairs taken
    before step 0, every `eval_every` steps and after the last step.
    """
    if steps < 0 or eval_every < 1:
        raise ValueError(f"fit: need steps >= 0 and eval_every >= 1, got {steps}, {eval_every}")
    parameters = list(parameters)
    opt = torch.optim.Adam(parameters, lr=lr)
    # Cosine decay: the last steps polish the fit instead of bouncing around the optimum.
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(steps, 1))
    losses, evals = [], []
    bar = tqdm(range(steps), desc=desc, mininterval=1.0)
    for step in bar:
        if evaluate is not None and step % eval_every == 0:
            evals.append((step, float(evaluate())))
        loss = loss_fn(step)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"fit({desc}): loss became {loss.item()} at step {step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(parameters, clip)
        opt.step()
        sched.step()
        losses.append(loss.item())
        if step % 50 == 0:
            bar.set_postfix(loss=f"{loss.item():.3f}")
    if evaluate is not None:
        evals.append((steps, float(evaluate())))
    return losses, evals
