"""Prefix chunk critics Q^(j)(c, a_{0:j}) and the state value V(c) of NF-IQL (paper section 3.3).

    PrefixCritic:   [context tokens ; a_0 + p_0, ..., a_{H-1} + p_{H-1}] -> causal transformer
                    -> one Q value per action position. With the prefix-causal mask, action
                    token j sees the context and a_0..a_j only, so its output is Q^(j)(c, a_{0:j}):
                    all H prefix values in one masked pass.
    CriticEnsemble: M independent critics, stacked to (M, B, H).
    ValueNet:       V(c) from the same kind of context encoder, an MLP to one number.

Each network has its own ContextEncoder (state standardisation saved with the weights): the
critics never share features with the policy, so training them cannot move the actor.
Nothing here knows about simulators, files or the training loop.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from .nets import Transformer, fp32_linear, prefix_causal_mask
from .policy import ContextEncoder


def zero_init(layer: nn.Linear) -> nn.Linear:
    """Start the output at 0 ("no reward known yet"): a random output offset of a few tenths
    would otherwise take thousands of bootstrapped updates to wash out of Q and V."""
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


class PrefixCritic(nn.Module):
    """Q^(j)(c, a_{0:j}) for j = 0..H-1 in one causally masked pass, (B, H)."""

    def __init__(self, obs_dim: int, n_tasks: int, chunk: int, action_dim: int, n_context: int = 2,
                 width: int = 128, depth: int = 2, heads: int = 4, hidden: int = 256):
        super().__init__()
        self.chunk, self.action_dim, self.n_context = chunk, action_dim, n_context
        self.encoder = ContextEncoder(obs_dim, n_tasks, n_context, width, hidden)
        self.action_in = nn.Linear(action_dim, width)
        self.position = nn.Parameter(0.02 * torch.randn(chunk, width))
        self.body = Transformer(width, depth, heads)
        self.head = zero_init(nn.Linear(width, 1))
        self.register_buffer("mask", prefix_causal_mask(n_context, chunk), persistent=False)

    def forward(self, obs: Tensor, task: Tensor, actions: Tensor) -> Tensor:
        if actions.ndim != 3 or actions.shape[1:] != (self.chunk, self.action_dim):
            raise ValueError(f"PrefixCritic: actions must be (B, {self.chunk}, {self.action_dim}), "
                             f"got {tuple(actions.shape)}")
        tokens = torch.cat([self.encoder(obs, task), self.action_in(actions) + self.position], dim=1)
        out = self.body(tokens, self.mask)
        # Q in float32 under bf16 autocast: targets and advantages are differences of Q values
        return fp32_linear(self.head, out[:, self.n_context:]).squeeze(-1)


class CriticEnsemble(nn.Module):
    """M prefix critics with independent initialisations; forward gives (M, B, H)."""

    def __init__(self, n_critics: int, **critic_kwargs):
        super().__init__()
        if n_critics < 1:
            raise ValueError(f"CriticEnsemble: n_critics must be >= 1, got {n_critics}")
        self.members = nn.ModuleList(PrefixCritic(**critic_kwargs) for _ in range(n_critics))

    def forward(self, obs: Tensor, task: Tensor, actions: Tensor) -> Tensor:
        return torch.stack([q(obs, task, actions) for q in self.members])

    def set_normalization(self, mean, std) -> None:
        for q in self.members:
            q.encoder.set_normalization(mean, std)


class ValueNet(nn.Module):
    """V(c): context tokens flattened, then an MLP to a scalar, (B,); or to `outputs` values
    (B, outputs), one per expectile, for the tau slider of notebook 03."""

    def __init__(self, obs_dim: int, n_tasks: int, n_context: int = 2, context_dim: int = 64,
                 hidden: int = 256, outputs: int = 1):
        super().__init__()
        self.encoder = ContextEncoder(obs_dim, n_tasks, n_context, context_dim, hidden)
        self.head = nn.Sequential(nn.Linear(n_context * context_dim, hidden), nn.GELU(),
                                  zero_init(nn.Linear(hidden, outputs)))
        self.outputs = outputs

    def forward(self, obs: Tensor, task: Tensor) -> Tensor:
        hidden = self.head[:-1](self.encoder(obs, task).flatten(1))
        v = fp32_linear(self.head[-1], hidden)  # in float32 under bf16 autocast, as Q is
        return v.squeeze(-1) if self.outputs == 1 else v

    def set_normalization(self, mean, std) -> None:
        self.encoder.set_normalization(mean, std)
