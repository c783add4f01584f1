"""Policies over action chunks: the AR-NF policy pi_theta(a | c) and a Gaussian-MLP BC baseline.

Both see the same context c_t = (state, task id) through the same kind of encoder, so the
comparison in notebook 02 isolates what the density model buys:

    ContextEncoder: normalised state -> (n_context - 1) tokens, task id -> 1 embedding token
    FlowPolicy:     log pi(a | c) exactly through ARFlow (eq. 5), actions by the inverse (eq. 7)
    GaussianBC:     a ~ N(mu(c), diag sigma(c)^2) over the whole chunk: one mode per context,
                    so where operators disagree it averages them

The paper encodes images and language with a pretrained VLM; on state observations a small MLP
plays that role. Nothing here knows about simulators or files: `act` maps arrays to arrays.
"""
from __future__ import annotations


import numpy as np
import torch
from torch import Tensor, nn

from .config import FlowConfig
from .flow import ARFlow, diagonal_gaussian_log_prob
from .nets import fp32_linear
from .noise import standard_normal


class ContextEncoder(nn.Module):
    """(state, task id) -> context tokens (B, n_context, context_dim).

    The state is standardised with dataset statistics held as buffers (saved with the weights,
    so a checkpoint carries its own normalisation). One token is the learned task embedding;
    the others come from an MLP over the standardised state.
    """

    def __init__(self, obs_dim: int, n_tasks: int, n_context: int, context_dim: int,
                 hidden: int = 256):
        super().__init__()
        if n_context < 2:
            raise ValueError(f"ContextEncoder: n_context must be >= 2 (state + task), got {n_context}")
        self.obs_dim, self.n_tasks = obs_dim, n_tasks
        self.n_context, self.context_dim, self.hidden = n_context, context_dim, hidden
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        self.state_mlp = nn.Sequential(
            nn.Linear(obs_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
            nn.Linear(hidden, (n_context - 1) * context_dim))
        self.task_embedding = nn.Embedding(n_tasks, context_dim)

    def set_normalization(self, mean, std, min_std: float = 1e-3) -> None:
        mean = torch.as_tensor(np.asarray(mean), dtype=self.obs_mean.dtype)
        std = torch.as_tensor(np.asarray(std), dtype=self.obs_std.dtype).clamp_min(min_std)
        if mean.shape != (self.obs_dim,) or std.shape != (self.obs_dim,):
            raise ValueError(f"set_normalization: expected mean/std of shape ({self.obs_dim},), "
                             f"got {tuple(mean.shape)} and {tuple(std.shape)}")
        self.obs_mean.copy_(mean)
        self.obs_std.copy_(std)

    def forward(self, obs: Tensor, task: Tensor) -> Tensor:
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"obs: expected shape (B, {self.obs_dim}), got {tuple(obs.shape)}")
        if task.shape != obs.shape[:1]:
            raise ValueError(f"task: expected shape ({obs.shape[0]},), got {tuple(task.shape)}")
        if task.numel() and (int(task.min()) < 0 or int(task.max()) >= self.n_tasks):
            raise ValueError(f"task: ids must lie in [0, {self.n_tasks}), got "
                             f"[{int(task.min())}, {int(task.max())}]")
        x = (obs - self.obs_mean) / self.obs_std
        state_tokens = self.state_mlp(x).view(-1, self.n_context - 1, self.context_dim)
        return torch.cat([self.task_embedding(task)[:, None], state_tokens], dim=1)


def _as_tensors(module: nn.Module, obs, task) -> tuple[Tensor, Tensor]:
    p = next(module.parameters())
    obs = torch.as_tensor(np.asarray(obs), dtype=p.dtype, device=p.device)
    task = torch.as_tensor(np.asarray(task), dtype=torch.long, device=p.device)
    return obs, task


class FlowPolicy(nn.Module):
    """pi_theta(a | c): ContextEncoder + ARFlow."""

    def __init__(self, obs_dim: int, n_tasks: int, flow_cfg: FlowConfig, hidden: int = 256):
        super().__init__()
        self.flow_cfg = flow_cfg
        self.encoder = ContextEncoder(obs_dim, n_tasks, flow_cfg.n_context, flow_cfg.context_dim,
                                      hidden)
        self.flow = ARFlow(flow_cfg)

    def log_prob(self, obs: Tensor, task: Tensor, actions: Tensor, noise: bool = False,
                 generator: torch.Generator | None = None) -> Tensor:
        """log pi(a | c), (B,); noise=True adds the flow's training noise to the actions."""
        return self.flow(actions, self.encoder(obs, task), noise=noise, generator=generator).log_prob

    @torch.no_grad()
    def act(self, obs, task, temperature: float = 0.5, generator: torch.Generator | None = None,
            decode: str = "fast") -> np.ndarray:
        """Action chunks (B, H, d) in [-1, 1] for observations (B, obs_dim) and task ids (B,);
        `decode` as in ARFlow.inverse."""
        obs, task = _as_tensors(self, obs, task)
        a = self.flow.sample(self.encoder(obs, task), temperature, generator, decode)
        return a.clamp(-1, 1).cpu().numpy()


class GaussianBC(nn.Module):
    """The classic behaviour-cloning baseline: a diagonal Gaussian over the whole chunk.

    log pi(a | c) = sum_{j,k} log N(a_jk; mu_jk(c), sigma_jk(c)^2), with log sigma clamped to
    [-5, 2] so the likelihood cannot blow up on repeated actions.
    """

    def __init__(self, obs_dim: int, n_tasks: int, chunk: int, action_dim: int,
                 n_context: int = 2, context_dim: int = 64, hidden: int = 256):
        super().__init__()
        self.chunk, self.action_dim = chunk, action_dim
        self.encoder = ContextEncoder(obs_dim, n_tasks, n_context, context_dim, hidden)
        self.head = nn.Sequential(
            nn.Linear(n_context * context_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden),
            nn.GELU(), nn.Linear(hidden, 2 * chunk * action_dim))

    def mean_log_std(self, obs: Tensor, task: Tensor) -> tuple[Tensor, Tensor]:
        hidden = self.head[:-1](self.encoder(obs, task).flatten(1))
        # mu and log sigma are read out in fp32 even under bf16 autocast (nets.fp32_linear)
        out = fp32_linear(self.head[-1], hidden)
        mu, log_std = out.view(-1, self.chunk, 2 * self.action_dim).chunk(2, dim=-1)
        return mu, log_std.clamp(-5.0, 2.0)

    def log_prob(self, obs: Tensor, task: Tensor, actions: Tensor, noise: bool = False,
                 generator: torch.Generator | None = None) -> Tensor:
        """log pi(a | c), (B,). `noise` is accepted for a common interface and ignored: the
        Gaussian's learned sigma cannot collapse below exp(-5)."""
        mu, log_std = self.mean_log_std(obs, task)
        if actions.shape != mu.shape:
            raise ValueError(f"actions: expected shape {tuple(mu.shape)}, got {tuple(actions.shape)}")
        return diagonal_gaussian_log_prob(actions, mu, log_std)

    @torch.no_grad()
    def act(self, obs, task, temperature: float = 0.0, generator: torch.Generator | None = None,
            decode: str = "fast") -> np.ndarray:
        """The mean chunk at temperature 0 (the usual BC deployment), else a scaled sample.
        `decode` is accepted for a common interface with FlowPolicy and ignored."""
        obs, task = _as_tensors(self, obs, task)
        mu, log_std = self.mean_log_std(obs, task)
        eps = standard_normal(mu.shape, generator, mu.dtype, mu.device)
        return (mu + temperature * torch.exp(log_std) * eps).clamp(-1, 1).cpu().numpy()
