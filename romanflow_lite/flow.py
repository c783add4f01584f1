"""The conditional autoregressive normalizing flow (AR-NF) policy, paper section 3.2.

    h^0 = a,   h^l = f_l(h^{l-1}; C),   z = h^L                          (eq. 2, the blocks)
    (mu_j, s_j) = T_l(C, h^{l-1}_{<j})                                   (eq. 3, the parameters)
    h^l_j = (h^{l-1}_j - mu_j) * exp(-s_j)                               (eq. 4, the affine map)
    log pi(a | c) = log N(z; 0, I) - sum_{l, j, dims} s^l_j               (eq. 5, the likelihood)
    a = f_1^{-1}( ... f_L^{-1}(z; C) ... )                               (eq. 7, the inverse, sequential)

Each block is a small transformer over [context tokens ; action tokens] with the prefix-causal
mask of `nets.prefix_causal_mask`. Odd blocks (1, 3, ...) run over the time-reversed chunk, so
every position gets to depend on every other one somewhere in the stack. All tensors that
leave a block (outputs, log-scales, states) are in natural time order; the reversal is a
block-internal detail.

Context: every block receives the raw context tokens C (B, n_context, context_dim) and embeds
them with its own linear projection and position embedding. Sharing one projection across
blocks would save L-1 small matrices (context_dim x width each, ~1% of a block) but tie the
input layers of otherwise independent transformers; keeping them per block also means
`flow.blocks[l](h, context)` takes the same `context` as the flow itself.

Sampling (the inverse) runs each block's transformer one position at a time; `ARFlow.inverse`'s
`decode` picks how: a key-value cache tuned for the CPU (`decode.FastCache`, the default), the
few-line reference cache it is tested against (`nets.KVCache`), or the whole prefix again at
every position ("naive").

The module knows nothing about simulators, files or notebooks.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .config import FlowConfig
from .decode import FastCache
from .nets import KVCache, Transformer, fp32_linear, prefix_causal_mask
from .noise import standard_normal

DECODES = ("fast", "reference", "naive")  # how ARFlow.inverse runs each block's transformer


@dataclass
class FlowOutput:
    """What the forward pass a -> z returns."""

    z: Tensor                 # (B, H, d) the latent h^L
    log_prob: Tensor          # (B,) exact log pi(a | c), including -D/2 log(2 pi)
    states: list[Tensor]      # [h^0, ..., h^{L-1}], each (B, H, d); h^0 is the (noised) input
    log_scales: list[Tensor]  # [s^1, ..., s^L], each (B, H, d), natural time order


@dataclass
class InverseOutput:
    """What the inverse z -> a returns."""

    actions: Tensor           # (B, H, d) the action chunk h^0
    states: list[Tensor]      # [h^0, ..., h^{L-1}], each (B, H, d), as the forward pass has them


def standard_normal_log_prob(z: Tensor) -> Tensor:
    """log N(z; 0, I) summed over the chunk: (B, H, d) -> (B,)."""
    D = z.shape[1] * z.shape[2]
    return -0.5 * z.pow(2).sum(dim=(1, 2)) - 0.5 * D * math.log(2 * math.pi)


def diagonal_gaussian_log_prob(x: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
    """log N(x; mean, diag exp(log_std)^2) summed over the chunk: (B, H, d) -> (B,). The
    density of the Gaussian baselines (policy.GaussianBC, toy.GaussianMLP)."""
    z = (x - mean) * torch.exp(-log_std)
    return (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(dim=(1, 2))


def soft_clip(x: Tensor, bound: float) -> Tensor:
    """bound * tanh(x / bound): the identity near 0, smooth, and never beyond +-bound."""
    return bound * torch.tanh(x / bound)


class ARBlock(nn.Module):
    """One flow block f_l: h_out = (h_in - mu) * exp(-s), autoregressive in its own order.

    Shift right by one: action token k carries h_{k-1} (token 0 carries a learned start
    token), so the output at token k, which sees the context and tokens <= k, depends only on
    C and h_{<k}. Without the start token there would be nothing at position 0 to read
    (mu_0, s_0) from, and position 0 would pass through the block untouched; in a chunk of
    length 1 the whole flow would then ignore the context. With it, position 0 gets an affine
    transform that is a function of the context alone (a context-conditioned Gaussian base).
    """

    def __init__(self, cfg: FlowConfig, reverse: bool):
        super().__init__()
        W = cfg.width
        self.reverse = reverse
        self.chunk, self.action_dim, self.n_context = cfg.chunk, cfg.action_dim, cfg.n_context
        self.bound = cfg.log_scale_bound
        self.context_in = nn.Linear(cfg.context_dim, W)
        self.action_in = nn.Linear(cfg.action_dim, W)
        self.context_pos = nn.Parameter(0.02 * torch.randn(cfg.n_context, W))
        self.action_pos = nn.Parameter(0.02 * torch.randn(cfg.chunk, W))
        self.start = nn.Parameter(0.02 * torch.randn(W))
        self.transformer = Transformer(W, cfg.depth, cfg.heads)
        self.head = nn.Linear(W, 2 * cfg.action_dim)
        # zero output projection: mu = s = 0, so the block (and the flow) starts as the identity
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        self.register_buffer("mask", prefix_causal_mask(cfg.n_context, cfg.chunk),
                             persistent=False)

    # -- pieces -------------------------------------------------------------------------
    def _order(self, h: Tensor) -> Tensor:
        """Natural time order <-> this block's order (an involution)."""
        return h.flip(1) if self.reverse else h

    def _context_tokens(self, context: Tensor) -> Tensor:
        return self.context_in(context) + self.context_pos

    def _action_tokens(self, x: Tensor, n: int) -> Tensor:
        """Tokens 0..n-1 of [start, x_0, ..., x_{n-2}] (shifted right), x in block order."""
        B = x.shape[0]
        start = self.start.expand(B, 1, -1)
        return torch.cat([start, self.action_in(x[:, : n - 1])], dim=1) + self.action_pos[:n]

    def _affine(self, out: Tensor) -> tuple[Tensor, Tensor]:
        # in float32 under bf16 autocast: s enters the log-determinant, mu and s the map
        mu, s = fp32_linear(self.head, out).chunk(2, dim=-1)
        return mu, soft_clip(s, self.bound)

    # -- forward: all positions in parallel ---------------------------------------------
    def affine_params(self, h_in: Tensor, context: Tensor) -> tuple[Tensor, Tensor]:
        """(mu, s) for every position in one masked pass (eq. 3), (B, H, d) each, natural order."""
        x = self._order(h_in)
        seq = torch.cat([self._context_tokens(context), self._action_tokens(x, self.chunk)], 1)
        out = self.transformer(seq, self.mask)[:, self.n_context:]
        mu, s = self._affine(out)
        return self._order(mu), self._order(s)

    def forward(self, h_in: Tensor, context: Tensor) -> tuple[Tensor, Tensor]:
        """h_out = (h_in - mu) * exp(-s) (eq. 4) and the log-scales s, both (B, H, d)."""
        mu, s = self.affine_params(h_in, context)
        return (h_in - mu) * torch.exp(-s), s

    # -- inverse: position by position ----------------------------------------------------
    def inverse(self, h_out: Tensor, context: Tensor,
                cache: KVCache | FastCache | None = None) -> Tensor:
        """h_in from h_out: the affine map (eq. 4) solved for h_in, one position at a time in
        this block's order,

            h_in_j = h_out_j * exp(s_j) + mu_j,   (mu_j, s_j) from C and h_in_{<j}.

        cache=None: the transformer recomputes the whole prefix [context ; tokens 0..j] for
        position j. With a cache (`nets.KVCache`, or its tuned twin `decode.FastCache`), the
        context and the start token go through it once, then each position feeds one token.
        """
        y = self._order(h_out)
        ctx = self._context_tokens(context)
        xs: list[Tensor] = []
        for j, y_j in enumerate(y.unbind(1)):
            mu, s = self._affine(self._output_at(j, ctx, xs, cache))
            xs.append(y_j * torch.exp(s) + mu)
        return self._order(torch.stack(xs, 1))

    def _output_at(self, j: int, ctx: Tensor, xs: list[Tensor],
                   cache: KVCache | FastCache | None) -> Tensor:
        """The transformer's output (B, W) at action token j, which reads ctx and xs[:j]."""
        if cache is None:
            n = self.n_context + j + 1
            known = torch.stack(xs, 1) if xs else ctx.new_empty(ctx.shape[0], 0, self.action_dim)
            seq = torch.cat([ctx, self._action_tokens(known, j + 1)], 1)
            return self.transformer(seq, self.mask[:n, :n])[:, -1]
        if j == 0:
            # the start token depends on nothing recovered, so it goes in with the context
            # (which never sees it: the mask keeps this exact): one step less
            n = self.n_context + 1
            start = (self.start + self.action_pos[0]).expand(ctx.shape[0], 1, -1)
            return cache.prefill(self.transformer, torch.cat([ctx, start], 1), self.mask[:n, :n])
        return cache.step(self.action_in(xs[-1]) + self.action_pos[j])


class ARFlow(nn.Module):
    """The conditional AR-NF F_theta = f_L o ... o f_1 over action chunks (B, H, d)."""

    def __init__(self, cfg: FlowConfig):
        super().__init__()
        if not isinstance(cfg, FlowConfig):
            raise TypeError(f"ARFlow: cfg must be a FlowConfig, got {type(cfg).__name__}")
        self.cfg = cfg  # sizes and bounds were checked when the FlowConfig was made
        # alternate identity / time reversal between blocks
        self.blocks = nn.ModuleList(ARBlock(cfg, reverse=l % 2 == 1) for l in range(cfg.n_blocks))

    # -- input checks -----------------------------------------------------------------------
    def _param(self) -> Tensor:
        return self.blocks[0].start

    def _check(self, name: str, x, tail: tuple[int, int], labels: str,
               batch: int | None = None) -> Tensor:
        """x as a (batch, *tail) tensor of the flow's dtype, finite, or a ValueError saying why."""
        p = self._param()
        x = torch.as_tensor(x, dtype=p.dtype, device=p.device)
        if x.ndim != 3 or tuple(x.shape[1:]) != tail or (batch is not None and x.shape[0] != batch):
            B = "B" if batch is None else batch
            raise ValueError(f"{name}: expected shape ({B}, {tail[0]}, {tail[1]}) = (batch, "
                             f"{labels}), got {tuple(x.shape)}")
        if not torch.isfinite(x).all():
            raise ValueError(f"{name}: NaN or Inf in {int((~torch.isfinite(x)).sum())} of "
                             f"{x.numel()} entries")
        return x

    def _check_chunk(self, name: str, x, batch: int | None = None) -> Tensor:
        return self._check(name, x, (self.cfg.chunk, self.cfg.action_dim),
                           "chunk H, action_dim d", batch)

    def _check_context(self, context, batch: int | None = None) -> Tensor:
        return self._check("context", context, (self.cfg.n_context, self.cfg.context_dim),
                           "n_context, context_dim", batch)

    # -- density ------------------------------------------------------------------------------
    def forward(self, actions: Tensor, context: Tensor, noise: bool = False,
                generator: torch.Generator | None = None) -> FlowOutput:
        """a -> z in one parallel pass per block (eq. 2), with the exact log-likelihood (eq. 5).

        noise=True adds N(0, cfg.train_noise^2) to the actions first (likelihood training on
        dataset actions: it keeps the density from collapsing onto repeated actions).
        """
        actions = self._check_chunk("actions", actions)
        context = self._check_context(context, actions.shape[0])
        h = actions
        if noise:
            h = h + self.cfg.train_noise * torch.randn(h.shape, generator=generator,
                                                       dtype=h.dtype, device=h.device)
        states, log_scales = [], []
        for block in self.blocks:
            states.append(h)
            h, s = block(h, context)
            log_scales.append(s)
        sum_s = sum(s.sum(dim=(1, 2)) for s in log_scales)  # log|det dz/da| = -sum_s
        return FlowOutput(z=h, log_prob=standard_normal_log_prob(h) - sum_s,
                          states=states, log_scales=log_scales)

    def log_prob(self, actions: Tensor, context: Tensor) -> Tensor:
        """log pi(a | c) (eq. 5), (B,)."""
        return self.forward(actions, context).log_prob

    # -- generation ---------------------------------------------------------------------------
    def inverse(self, z: Tensor, context: Tensor, decode: str = "fast") -> InverseOutput:
        """z -> a through f_1^{-1} o ... o f_L^{-1} (eq. 7), with the states [h^0, ..., h^{L-1}].

        The states are the ones the forward pass would produce for the returned actions
        (h^0 = actions), which is what the one-step distillation trains on.
        decode: how each block runs its transformer, position by position (`DECODES`):
        "fast" (`decode.FastCache`, the default), "reference" (`nets.KVCache`, the same
        numbers up to rounding) or "naive" (the whole prefix again at every position).
        Gradient tracking is left to the caller (wrap in torch.no_grad() for sampling); to
        differentiate through the inverse use "naive" or "reference" (the fast cache is
        written in place).
        """
        if decode not in DECODES:
            raise ValueError(f"decode must be one of {DECODES}, got {decode!r}")
        z = self._check_chunk("z", z)
        context = self._check_context(context, z.shape[0])
        # one cache serves all blocks: each block's prefill starts its decode afresh
        cache = (FastCache(self.cfg.n_context + self.cfg.chunk) if decode == "fast"
                 else KVCache() if decode == "reference" else None)
        h, states = z, []
        for block in reversed(self.blocks):
            h = block.inverse(h, context, cache)
            states.append(h)
        states.reverse()
        return InverseOutput(actions=h, states=states)

    def sample(self, context: Tensor, temperature: float = 1.0,
               generator: torch.Generator | None = None, decode: str = "fast") -> Tensor:
        """Actions (B, H, d): the inverse (eq. 7) of z ~ N(0, temperature^2 I); temperature 0 gives z = 0."""
        if not temperature >= 0:
            raise ValueError(f"temperature must be >= 0, got {temperature}")
        context = self._check_context(context)
        p = self._param()
        shape = (context.shape[0], self.cfg.chunk, self.cfg.action_dim)
        z = temperature * standard_normal(shape, generator, p.dtype, p.device)
        return self.inverse(z, context, decode).actions
