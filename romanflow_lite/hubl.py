"""HUBL reward relabeling (the paper's appendix on reward relabeling, eq. 18-21), as short pure functions.

Trajectory n has T_n steps, rewards r_t and terminal flags d_t; N trajectories in the training split.

    gamma_t              gamma_t = gamma (1 - d_t)                         terminal-aware discount
    mc_returns           G_t = r_t + gamma_t G_{t+1},  G_{T_n} = 0         Monte Carlo return
    next_returns         G_{t+1} per step, 0 after the last step
    trajectory_scores    s_n = 1/T_n sum_t G_{n,t}                         mean MC return
    rank_lambdas         lambda_n = alpha #{m : s_m <= s_n} / N             in (0, alpha]
    relabel              r~_t = r_t + gamma_t lambda_n G_{t+1},  gamma~_t = gamma_t (1 - lambda_n)
    hubl_prefix_targets  y_k = sum_{j<=k} (prod_{i<j} gamma~_i) r~_j + (prod_{i<=k} gamma~_i) sg[V(c_{t+k+1})]
    step_fields          G_t, G_{t+1} and lambda_n / alpha at every step of N trajectories: what
                         the chunk dataset D_H (chunks.ChunkDataset) carries per window position

lambda interpolates between bootstrapping (lambda 0: y_k is eq. 8's prefix target) and the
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
per window position, from `step_fields`; NF-IQL multiplies by its own alpha, so the strength
lives in one place.

    critic_quality       how well a trained critic ranks dataset chunks (notebook 04): correlation
                         of Q-bar with G, advantages and eq. 12's weight mass per operator, ESS
                         (the weights' part is nfiql.weight_summary, as the weight widget's)
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .nfiql import weight_summary

__all__ = ["mc_returns", "next_returns", "trajectory_scores", "rank_lambdas", "relabel",
           "hubl_prefix_targets", "step_fields", "critic_quality"]


def mc_returns(rewards, dones, gamma: float) -> np.ndarray:
    """Monte Carlo returns of one episode (eq. 18): G_t = r_t + gamma (1 - d_t) G_{t+1}, G_T = 0.

    After a time-limit end nothing is bootstrapped (G_T = 0): the return is truncated there.
    """
    r = np.asarray(rewards, dtype=np.float64)
    d = np.asarray(dones, dtype=np.float64)
    if r.ndim != 1 or r.shape != d.shape:
        raise ValueError(f"mc_returns: rewards {r.shape} and dones {d.shape} must be equal 1-D shapes")
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"mc_returns: gamma must be in (0, 1], got {gamma}")
    bad = np.flatnonzero(~np.isfinite(r) | ~np.isfinite(d))
    if len(bad):  # one NaN reward would make every earlier return NaN
        raise ValueError(f"mc_returns: rewards or dones are not finite at step(s) {bad[:5].tolist()} "
                         f"(reward {r[bad[0]]}, done {d[bad[0]]})")
    G = np.zeros_like(r)
    g = 0.0
    for t in range(len(r) - 1, -1, -1):
        g = r[t] + gamma * (1.0 - d[t]) * g
        G[t] = g
    return G.astype(np.float32)


def next_returns(returns) -> np.ndarray:
    """G_{t+1} for every step t of one trajectory, (T,) -> (T,): 0 after the last step."""
    G = np.asarray(returns, dtype=np.float32)
    if G.ndim != 1:
        raise ValueError(f"next_returns: returns must be one trajectory's (T,) array, got shape {G.shape}")
    return np.append(G[1:], np.float32(0.0))


def trajectory_scores(returns: list) -> np.ndarray:
    """s_n = mean of G over trajectory n's steps (eq. 19): a list of N (T_n,) return arrays -> (N,)."""
    if not returns:
        raise ValueError("trajectory_scores: no trajectories")
    for n, G in enumerate(returns):
        if np.ndim(G) != 1 or len(G) == 0:
            raise ValueError(f"trajectory_scores: trajectory {n} has returns of shape {np.shape(G)}, "
                             "expected a non-empty (T,) array")
    return np.array([np.mean(np.asarray(G, dtype=np.float64)) for G in returns])


def rank_lambdas(scores, alpha: float) -> np.ndarray:
    """lambda_n = alpha #{m : s_m <= s_n} / N (eq. 20), (N,) scores -> (N,) in (0, alpha]; ties included."""
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 1 or len(s) == 0:
        raise ValueError(f"rank_lambdas: scores must be a non-empty (N,) array, got shape {s.shape}")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"rank_lambdas: alpha must lie in [0, 1], got {alpha}")
    if not np.all(np.isfinite(s)):  # a NaN sorts last and would get the top lambda, alpha
        bad = np.flatnonzero(~np.isfinite(s))
        raise ValueError(f"rank_lambdas: scores of trajectories {bad[:5].tolist()} are not finite "
                         f"({s[bad[0]]}); their rewards hold a NaN or infinity")
    # side="right" counts every m with s_m <= s_n, the ties included
    at_or_below = np.searchsorted(np.sort(s), s, side="right")
    return alpha * at_or_below / len(s)


def step_fields(rewards: list, dones: list, gamma: float) -> dict[str, np.ndarray]:
    """HUBL's per-step arrays of N trajectories, concatenated in trajectory order (sum T_n,) float32:

        returns         G_t (mc_returns with this gamma, the critic's)
        mc_return_next  G_{t+1} (next_returns: 0 after a trajectory's last step)
        hubl_rank       lambda_n / alpha of the step's trajectory: rank_lambdas(trajectory_scores,
                        alpha 1), the rank itself; the learner scales it by its own alpha

    rewards, dones: N per-trajectory (T_n,) arrays. The ranks are among these N trajectories.
    """
    if len(rewards) != len(dones):
        raise ValueError(f"step_fields: {len(rewards)} reward arrays but {len(dones)} done arrays")
    returns = [mc_returns(r, d, gamma) for r, d in zip(rewards, dones)]
    lengths = [len(G) for G in returns]
    return {"returns": np.concatenate(returns),
            "mc_return_next": np.concatenate([next_returns(G) for G in returns]),
            "hubl_rank": np.repeat(rank_lambdas(trajectory_scores(returns), 1.0), lengths).astype(np.float32)}


def relabel(rewards, dones, next_returns, lam, gamma: float):
    """Relabeled rewards and discounts (r~, gamma~) (eq. 21): r + gamma_t lam G_{t+1} and gamma_t (1 - lam).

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
    """Eq. 8 with per-step discounts, for every prefix k: (B, H) r~, gamma~ and V(c_{t+k+1}) -> (B, H).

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


def _corr(x: np.ndarray, y: np.ndarray) -> float:
    """Pearson correlation; NaN when either side is constant (no ranking to measure)."""
    if len(x) < 2 or np.std(x) == 0 or np.std(y) == 0:
        return float("nan")
    return float(np.corrcoef(x, y)[0, 1])


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..N with ties given their mean rank (as Spearman's correlation needs)."""
    order = np.argsort(x, kind="stable")
    sorted_x = x[order]
    first = np.r_[True, sorted_x[1:] != sorted_x[:-1]]  # start of each run of equal values
    group = np.cumsum(first) - 1
    starts = np.flatnonzero(first)
    ends = np.r_[starts[1:], len(x)]
    mean_rank = (starts + ends + 1) / 2.0  # mean of ranks starts+1 .. ends
    out = np.empty(len(x))
    out[order] = mean_rank[group]
    return out


def critic_quality(q_bar, v, returns, operator, succeeded, beta: float, clip: float,
                   adv_scale: float | None = None, reference: str = "clean") -> dict:
    """How well a trained critic ranks N dataset chunks, from its outputs on their windows.

    q_bar, v, returns: (N,) Q-bar (eq. 10), V(c_t) and the Monte Carlo return G_t of each window's
    first step; operator (N,) the episode's operator; succeeded (N,) whether the episode succeeded.
    adv_scale: the std that divided A before the weights in training (NFIQL's running std);
    None: the std of A here. Returns

        corr_q_return, rank_corr_q_return   Pearson and Spearman correlation of Q-bar with G
        adv_std                             std(A), A = Q-bar - V (reward units)
        fraction_positive                   share of chunks with A > 0
        reference_gap                       mean A/s of `reference`'s chunks minus the others'
        success_gap                         mean A/s of successful episodes' chunks minus failed
        ess_fraction, fraction_clipped      of w = min(exp(beta A/s), clip) (eq. 12)
        operators                           {name: n, sample_share, mean_adv (A/s), mean_weight,
                                             mass_share (sum of w over the operator / sum of w)}

    Correlations and gaps are NaN where undefined (a constant side, an empty group).
    """
    q, val, G = (np.asarray(x, dtype=np.float64) for x in (q_bar, v, returns))
    ops, ok = np.asarray(operator), np.asarray(succeeded, dtype=bool)
    if q.ndim != 1 or len(q) == 0:
        raise ValueError(f"critic_quality: q_bar must be a non-empty (N,) array, got shape {q.shape}")
    for label, x in (("v", val), ("returns", G), ("operator", ops), ("succeeded", ok)):
        if x.shape != q.shape:
            raise ValueError(f"critic_quality: {label} must have q_bar's shape {q.shape}, got {x.shape}")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(val))):
        raise ValueError("critic_quality: q_bar or v contains non-finite values")
    if not beta >= 0 or not clip > 0:
        raise ValueError(f"critic_quality: need beta >= 0 and clip > 0, got beta {beta}, clip {clip}")
    adv = q - val
    scale = float(np.std(adv)) if adv_scale is None else float(adv_scale)
    a = adv / (scale + 1e-12)  # the scale beta reads on (NFIQLConfig.adv_norm)
    weights = weight_summary(a, beta, clip, ops)  # eq. 12, as NF-IQL weighs
    mean_of = lambda x, m: float(x[m].mean()) if m.any() else float("nan")  # noqa: E731
    ref = ops == reference
    per_op = {}
    for name in sorted(weights["operators"]):
        s = weights["operators"][name]
        per_op[name] = {"n": s["n"], "sample_share": s["sample_share"], "mean_adv": mean_of(a, ops == name),
                        "mean_weight": s["mean_weight"], "mass_share": s["mass_share"]}
    return {
        "n": int(len(q)),
        "corr_q_return": _corr(q, G),
        "rank_corr_q_return": _corr(_ranks(q), _ranks(G)),
        "adv_std": float(np.std(adv)),
        "fraction_positive": float((adv > 0).mean()),
        "reference": reference,
        "reference_gap": (mean_of(a, ref) - mean_of(a, ~ref)) if ref.any() and (~ref).any() else float("nan"),
        "success_gap": (mean_of(a, ok) - mean_of(a, ~ok)) if ok.any() and (~ok).any() else float("nan"),
        "ess_fraction": weights["ess_fraction"],
        "fraction_clipped": weights["fraction_clipped"],
        "operators": per_op,
    }
