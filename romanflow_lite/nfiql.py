"""The NF-IQL objectives of the paper (eq. 8-13), as short pure functions.

Shapes: B windows, H positions (action prefixes j = 0..H-1), M critics.

    prefix_targets     y_j = sum_{i<=j} gamma^i r_{t+i} + gamma^{j+1} prod_{i<=j}(1 - d_{t+i}) sg[V(c_{t+j+1})]   (eq. 8)
    critic_loss        1/(M H) sum_m sum_j (Q_m^(j) - y_j)^2, averaged over the batch                    (eq. 9)
    chunk_q            Q-bar = 1/(M H) sum_m sum_j Q-target_m^(j)                                         (eq. 10)
    expectile_loss     rho_tau(u) = |tau - 1[u < 0]| u^2 with u = sg[Q-bar] - V(c)                          (eq. 11)
    advantage_weights  w = min(exp(beta A), clip), A = Q-bar - V                                           (eq. 12)
    weighted_nll       - mean(sg[w] log pi(a | c))                                                         (eq. 13)

The paper writes eq. 8 without the done factor; a terminal inside the chunk (a success ends
the episode) must cut the bootstrap, and the product of (1 - d) does that. Rewards after a
terminal are dropped by the same product, so padded positions of D_H keep the terminal's
target (an absorbing state).

Diagnostics of the weights: `effective_sample_size`, and `at_clip` / `clipped_fraction` (the one
"at the clip" test, shared by the training log and the weight widget), and `weight_summary`
(eq. 12's weights of a sample of chunks and where their mass goes per data operator: the one summary
behind the weight widget, tools/widgets.py, and HUBL's critic_quality).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor


def prefix_targets(rewards: Tensor, dones: Tensor, next_values: Tensor, gamma: float) -> Tensor:
    """Eq. 8 for every prefix j: (B, H) rewards, done flags and V(c_{t+j+1}) -> targets (B, H)."""
    if not (rewards.shape == dones.shape == next_values.shape) or rewards.ndim != 2:
        raise ValueError(f"prefix_targets: rewards, dones and next_values must share one (B, H) "
                         f"shape, got {tuple(rewards.shape)}, {tuple(dones.shape)}, "
                         f"{tuple(next_values.shape)}")
    H = rewards.shape[1]
    discount = gamma ** torch.arange(H + 1, dtype=rewards.dtype, device=rewards.device)
    alive_after = torch.cumprod(1 - dones, dim=1)                  # prod_{i<=j} (1 - d_i)
    alive_before = torch.cat([torch.ones_like(alive_after[:, :1]), alive_after[:, :-1]], dim=1)
    reward_sum = torch.cumsum(discount[:H] * alive_before * rewards, dim=1)
    return reward_sum + discount[1:] * alive_after * next_values.detach()


def critic_loss(q: Tensor, targets: Tensor) -> Tensor:
    """Eq. 9: squared error averaged over critics (M), prefixes (H) and the batch; q is (M, B, H)."""
    if q.ndim != 3 or q.shape[1:] != targets.shape:
        raise ValueError(f"critic_loss: q must be (M, B, H) and targets (B, H), got "
                         f"{tuple(q.shape)} and {tuple(targets.shape)}")
    return (q - targets.detach()).pow(2).mean()


def chunk_q(q_target: Tensor) -> Tensor:
    """Eq. 10: the mean over target critics and prefixes, (M, B, H) -> (B,)."""
    return q_target.mean(dim=(0, 2))


def expectile_loss(u: Tensor, tau: float) -> Tensor:
    """Eq. 11: mean of |tau - 1[u < 0]| u^2 over the batch, u = sg[Q-bar] - V."""
    if not 0.0 < tau < 1.0:
        raise ValueError(f"expectile_loss: tau must lie in (0, 1), got {tau}")
    weight = torch.where(u < 0, 1.0 - tau, tau)
    return (weight * u.pow(2)).mean()


def advantage_weights(advantages: Tensor, beta: float, clip: float) -> Tensor:
    """Eq. 12 with the weight clipped from above: min(exp(beta A), clip), no gradient.

    exp is taken of min(beta A, ln clip), which is the same number and cannot overflow.
    The weight saturates for A >= ln(clip) / beta.
    """
    if beta < 0 or clip <= 0:
        raise ValueError(f"advantage_weights: need beta >= 0 and clip > 0, got beta={beta}, clip={clip}")
    advantages = torch.as_tensor(advantages)
    return torch.exp((beta * advantages.detach()).clamp(max=math.log(clip)))


# exp(ln clip) can miss clip by a rounding step of the weights' dtype (float32: about 1e-7).
AT_CLIP_RTOL = 1e-6


def at_clip(weights, clip: float):
    """Which eq. 12 weights sit at the clip (within AT_CLIP_RTOL, as exp(ln clip) rounds)."""
    return weights >= clip * (1 - AT_CLIP_RTOL)


def clipped_fraction(weights: Tensor, clip: float) -> float:
    """The share of the weights at the clip, computed in the weights' dtype."""
    weights = torch.as_tensor(weights)
    return float(at_clip(weights, clip).to(weights.dtype).mean())


def saturation_point(beta: float, clip: float) -> float:
    """The advantage above which the weight is clipped: ln(clip) / beta."""
    return math.log(clip) / beta if beta > 0 else math.inf


def effective_sample_size(weights: Tensor) -> float:
    """(sum w)^2 / sum w^2: how many equally weighted samples the weights are worth."""
    weights = torch.as_tensor(weights, dtype=torch.float64)
    total = weights.sum()
    return float(total * total / weights.pow(2).sum()) if weights.numel() else 0.0


def weight_summary(advantages, beta: float, clip: float, operator) -> dict:
    """Eq. 12 weights of one selection of samples and where their mass goes.

    advantages: (N,) advantages of the selected samples (on the scale beta reads on); operator:
    (N,) their operator names. Returns weights (N,), n, fraction_clipped (share of samples whose
    weight is at the clip), saturation_point (ln(clip) / beta, in the units of the advantages),
    ess and ess_fraction (ESS / n), and `operators`: {name: {n, sample_share, mass_share,
    mean_weight}} in order of first appearance, where mass_share = sum of w over the operator /
    sum of all w (NaN, and ess 0, where every weight underflows to 0).
    """
    adv = np.asarray(advantages, dtype=np.float64)
    ops = np.asarray(operator)
    if adv.ndim != 1:
        raise ValueError(f"weight_summary: advantages must be 1-D (N,), got shape {adv.shape}")
    if ops.shape != adv.shape:
        raise ValueError(f"weight_summary: operator must have the advantages' length {adv.shape[0]}, "
                         f"got shape {ops.shape}")
    if adv.size == 0:
        raise ValueError("weight_summary: advantages is empty (no sample selected)")
    if not np.all(np.isfinite(adv)):
        raise ValueError("weight_summary: advantages contains non-finite values")
    if not beta >= 0:
        raise ValueError(f"weight_summary: beta must be >= 0, got {beta}")
    if not clip > 0:
        raise ValueError(f"weight_summary: clip must be > 0, got {clip}")

    weights_t = advantage_weights(torch.from_numpy(adv), beta, clip)
    weights = weights_t.numpy()
    mass = weight_mass(weights, ops)
    return {
        "beta": float(beta),
        "clip": float(clip),
        "weights": weights,
        "n": mass["n"],
        "fraction_clipped": clipped_fraction(weights_t, clip),
        "saturation_point": saturation_point(beta, clip),
        "ess": mass["ess"],
        "ess_fraction": mass["ess_fraction"],
        "operators": mass["operators"],
    }


def weight_mass(weights: np.ndarray, operator: np.ndarray) -> dict:
    """Where weights w >= 0 of N samples put their mass: n, ess and ess_fraction (ESS / n; 0
    where every weight is 0), and `operators`: {name: {n, sample_share, mass_share, mean_weight}}
    in order of first appearance (mass_share NaN where every weight is 0). Any weighting: the
    advantage weights of eq. 12, or filtered BC's 0/1 per episode."""
    n = weights.size
    total = float(weights.sum())
    ess = effective_sample_size(torch.from_numpy(np.asarray(weights))) if total > 0 else 0.0
    per_operator = {}
    for name in dict.fromkeys(operator.tolist()):
        w = weights[operator == name]
        per_operator[name] = {
            "n": int(w.size),
            "sample_share": w.size / n,
            # All weights can underflow to 0 for a huge beta; the shares are undefined then.
            "mass_share": float(w.sum()) / total if total > 0 else math.nan,
            "mean_weight": float(w.mean()),
        }
    return {"n": int(n), "ess": ess, "ess_fraction": ess / n, "operators": per_operator}


def weighted_nll(log_prob: Tensor, weights: Tensor, dims: int = 1) -> Tensor:
    """Eq. 13: -mean(sg[w] log pi(a | c)), divided by `dims` to read in nats per action dim."""
    if log_prob.shape != weights.shape:
        raise ValueError(f"weighted_nll: log_prob {tuple(log_prob.shape)} and weights "
                         f"{tuple(weights.shape)} must have one shape")
    return -(weights.detach() * log_prob).mean() / dims


@torch.no_grad()
def polyak_update(target: torch.nn.Module, online: torch.nn.Module, rate: float) -> None:
    """target <- (1 - rate) target + rate online, parameter by parameter (buffers copied)."""
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"polyak_update: rate must lie in [0, 1], got {rate}")
    for t, o in zip(target.parameters(), online.parameters()):
        t.lerp_(o, rate)
    for t, o in zip(target.buffers(), online.buffers()):
        t.copy_(o)
