"""HUBL reward relabeling (the paper's appendix on reward relabeling), as short pure functions.

Trajectory n has T_n steps, rewards r_t and terminal flags d_t; N trajectories in the training split.

    gamma_t              gamma_t = gamma (1 - d_t)                         terminal-aware discount
    mc_returns           G_t = r_t + gamma_t G_{t+1},  G_{T_n} = 0         Monte Carlo return
    next_returns         G_{t+1} per step, 0 after the last step
    trajectory_scores    s_n = 1/T_n sum_t G_{n,t}                         mean MC return
    rank_lambdas         lambda_n = alpha #{m : s_m <= s_n} / N             in (0, alpha]
    relabel              r~_t = r_t + gamma_t lambda_n G_{t+1},  gamma~_t = gamma_t (1 - lambda_n)
    hubl_prefix_targets  y_k = sum_{j<=k} (prod_{i<j} gamma~_i) r~_j + (prod_{i<=k} gamma~_i) sg[V(c_{t+k+1})]

lambda interpolates between bootstrapping (lambda 0: y_k is eq. 7's prefix target) and the
observed return (lambda 1: y_k = G_t for every prefix, no bootstrap); higher-scoring
trajectories lean more on what they actually achieved.

A time-limit end. Our data marks it with done 0 (the value after it is unknown, not zero), so
the return after the last stored step is unknown. For this Monte Carlo heuristic it is taken as
0: G of a time-limit episode counts only the rewards seen (mc_returns' G_{T_n} = 0). The
heuristic needs a number there and has no critic to ask; a failed episode's seen rewards are 0
anyway, so its G is 0 throughout, its score the lowest, and its lambda the smallest. At the last
step of such an episode relabel gives r~ = r and gamma~ = gamma (1 - lambda): the bootstrap
there is shrunk by lambda, not replaced.

Ties count in the rank (<=), so every failure shares one lambda and the best trajectory gets
alpha. `ChunkDataset` carries G_{t+1} (`mc_return_next`) and lambda_n / alpha (`hubl_rank`)
per window position; NF-IQL multiplies by its own alpha, so the strength lives in one place.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .data import mc_returns  # one definition of G_t, shared with ChunkDataset's returns

__all__ = ["mc_returns", "next_returns", "trajectory_scores", "rank_lambdas", "relabel",
           "hubl_prefix_targets"]


def next_returns(returns) -> np.ndarray:
    """G_{t+1} for every step t of one trajectory, (T,) -> (T,): 0 after the last step."""
    G = np.asarray(returns, dtype=np.float32)
    if G.ndim != 1:
        raise ValueError(f"next_returns: returns must be one trajectory's (T,) array, got shape {G.shape}")
    return np.append(G[1:], np.float32(0.0))


def trajectory_scores(returns: list) -> np.ndarray:
    """s_n = mean of G over trajectory n's steps: a list of N (T_n,) return arrays -> (N,)."""
    if not returns:
        raise ValueError("trajectory_scores: no trajectories")
    for n, G in enumerate(returns):
        if np.ndim(G) != 1 or len(G) == 0:
            raise ValueError(f"trajectory_scores: trajectory {n} has returns of shape {np.shape(G)}, "
                             "expected a non-empty (T,) array")
    return np.array([np.mean(np.asarray(G, dtype=np.float64)) for G in returns])


def rank_lambdas(scores, alpha: float) -> np.ndarray:
    """lambda_n = alpha #{m : s_m <= s_n} / N, (N,) scores -> (N,) in (0, alpha]; ties included."""
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 1 or len(s) == 0:
        raise ValueError(f"rank_lambdas: scores must be a non-empty (N,) array, got shape {s.shape}")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"rank_lambdas: alpha must lie in [0, 1], got {alpha}")
    # side="right" counts every m with s_m <= s_n, the ties included
    at_or_below = np.searchsorted(np.sort(s), s, side="right")
    return alpha * at_or_below / len(s)


def relabel(rewards, dones, next_returns, lam, gamma: float):
    """Relabeled rewards and discounts (r~, gamma~): r + gamma_t lam G_{t+1} and gamma_t (1 - lam).

    rewards, dones, next_returns (G_{t+1}) share one shape; lam broadcasts against them (one
    lambda per trajectory, repeated over its steps). numpy arrays or torch tensors.
    """
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"relabel: gamma must be in (0, 1], got {gamma}")
    if not (rewards.shape == dones.shape == next_returns.shape):
        raise ValueError(f"relabel: rewards, dones and next_returns must share one shape, got "
                         f"{tuple(rewards.shape)}, {tuple(dones.shape)}, {tuple(next_returns.shape)}")
    discount = gamma * (1 - dones)  # gamma_t: 0 at a terminal, so nothing after it counts
    return rewards + discount * lam * next_returns, discount * (1 - lam)


def hubl_prefix_targets(rewards: Tensor, discounts: Tensor, next_values: Tensor) -> Tensor:
    """Eq. 7 with per-step discounts, for every prefix k: (B, H) r~, gamma~ and V(c_{t+k+1}) -> (B, H).

    y_k = sum_{j<=k} (prod_{i<j} gamma~_i) r~_j + (prod_{i<=k} gamma~_i) sg[V(c_{t+k+1})].
    With gamma~_i = gamma (1 - d_i) and r~ = r it is nfiql.prefix_targets.
    """
    if not (rewards.shape == discounts.shape == next_values.shape) or rewards.ndim != 2:
        raise ValueError(f"hubl_prefix_targets: rewards, discounts and next_values must share one "
                         f"(B, H) shape, got {tuple(rewards.shape)}, {tuple(discounts.shape)}, "
                         f"{tuple(next_values.shape)}")
    after = torch.cumprod(discounts, dim=1)                                 # prod_{i<=k} gamma~_i
    before = torch.cat([torch.ones_like(after[:, :1]), after[:, :-1]], dim=1)  # prod_{i<j} gamma~_i
    return torch.cumsum(before * rewards, dim=1) + after * next_values.detach()
