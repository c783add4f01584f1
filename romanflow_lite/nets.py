"""Small transformer pieces shared by the flow, the critics and the student.

A pre-LN layer is x + Attn(LN x) followed by x + MLP(LN x). The stack takes an optional
boolean attention mask (True = may attend).

Under bf16 autocast (trainer.autocast) the matrix products run in bfloat16 while the weights
stay float32. Two pieces here are for that path: `fp32_linear`, the read-out layer whose
outputs enter a density, a loss or a target, and `written_out_attention`, which replaces
torch's fused attention for bfloat16 inputs. In float32 both leave the computation as it was.

Incremental decoding (the AR-NF's sequential inverse, `flow.ARBlock.inverse`):
`KVCache` keeps, per layer, the keys and values of the tokens fed so far; a new token's keys
and values are appended and it attends over all of them, so each token's work is done once.
This is the reference: `decode.FastCache` does the same steps, tuned for a small CPU, and is
tested equal to it (tests/test_flow.py).

Nothing here knows about flows, critics, simulators or files.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def prefix_causal_mask(n_prefix: int, n_tokens: int, device=None) -> Tensor:
    """The (n_prefix + n_tokens)^2 mask of [prefix ; tokens], True where a query may attend.

    Prefix (context) tokens attend to each other freely and never to the tokens; token j
    attends to every prefix token and to tokens 0..j. Rows are queries, columns are keys.
    """
    if n_prefix < 0 or n_tokens < 0:
        raise ValueError(f"prefix_causal_mask: sizes must be >= 0, got n_prefix={n_prefix}, "
                         f"n_tokens={n_tokens}")
    n = n_prefix + n_tokens
    mask = torch.ones(n, n, dtype=torch.bool, device=device).tril()
    mask[:n_prefix, :n_prefix] = True
    return mask


def fp32_linear(layer: nn.Linear, x: Tensor) -> Tensor:
    """layer(x) at the weights' precision even inside an autocast region.

    For the read-outs that become numbers with meaning (a flow's mu and s, a critic's Q, V):
    bfloat16 keeps about 3 significant digits, so a bf16 log-scale would put rounding into the
    log-determinant, and A = Q-bar - V, a difference of close numbers, would be mostly rounding.
    These layers are a few hundred multiply-adds per row; the transformer before them is where
    bfloat16 pays. Outside autocast this is layer(x), bit for bit."""
    if not torch.is_autocast_enabled(x.device.type):
        return layer(x)
    with torch.autocast(x.device.type, enabled=False):
        return layer(x.to(layer.weight.dtype))


def written_out_attention(q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None) -> Tensor:
    """softmax(q k^T / sqrt(head_dim), masked) v as three plain operations, the softmax in
    float32. The bfloat16 path of torch's fused CPU attention took about twice the time of
    this at the flow's 7 tokens (fused: 20 ms, written out: 10 ms, forward and backward of
    a lite layer at batch 256, 1 thread); in float32 the fused kernel is the faster one and
    is kept (`SelfAttention`)."""
    scores = (q @ k.transpose(-2, -1)) * q.shape[-1] ** -0.5
    if mask is not None:
        scores = scores.masked_fill(~mask, float("-inf"))
    return scores.softmax(-1, dtype=torch.float32).to(v.dtype) @ v


class SelfAttention(nn.Module):
    """Multi-head self-attention with an optional boolean mask."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        if width % heads:
            raise ValueError(f"SelfAttention: width {width} is not divisible by heads {heads}")
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)

    def forward(self, x: Tensor, mask: Tensor | None = None, kv: list | None = None) -> Tensor:
        """x (B, T, width) attending to itself.

        kv: this layer's entry of a `KVCache`, [] or [keys, values] (B, heads, T0, head_dim)
        of T0 earlier tokens: x then also attends to those (mask, if any, is (T, T0 + T)) and
        its own keys and values are appended to them."""
        B, T, W = x.shape
        q, k, v = self.qkv(x).view(B, T, 3, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        if kv is not None:
            if kv:
                k, v = torch.cat([kv[0], k], 2), torch.cat([kv[1], v], 2)
            kv[:] = k, v
        if q.dtype == torch.bfloat16:
            y = written_out_attention(q, k, v, mask)
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(y.transpose(1, 2).reshape(B, T, W))


class Layer(nn.Module):
    """One pre-LN transformer layer: x + Attn(LN x), then x + MLP(LN x)."""

    def __init__(self, width: int, heads: int, mlp_ratio: int = 4):
        super().__init__()
        self.ln1 = nn.LayerNorm(width)
        self.attn = SelfAttention(width, heads)
        self.ln2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, mlp_ratio * width), nn.GELU(),
                                 nn.Linear(mlp_ratio * width, width))

    def forward(self, x: Tensor, mask: Tensor | None = None, kv: list | None = None) -> Tensor:
        x = x + self.attn(self.ln1(x), mask, kv)
        return x + self.mlp(self.ln2(x))


class Transformer(nn.Module):
    """A stack of pre-LN layers with a final LayerNorm, over (B, T, width) tokens.

    `mask`: (T, T) bool, True = may attend (None: every token sees every token).
    `kv`: a per-layer list of keys and values (`KVCache.layers`) to attend over and extend.
    """

    def __init__(self, width: int, depth: int, heads: int, mlp_ratio: int = 4):
        super().__init__()
        if depth < 1:
            raise ValueError(f"Transformer: depth must be >= 1, got {depth}")
        self.layers = nn.ModuleList(Layer(width, heads, mlp_ratio) for _ in range(depth))
        self.ln_out = nn.LayerNorm(width)

    def forward(self, x: Tensor, mask: Tensor | None = None,
                kv: list[list] | None = None) -> Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x, mask, None if kv is None else kv[i])
        return self.ln_out(x)


class KVCache:
    """The reference incremental decode of a `Transformer`, token by token.

    `prefill` feeds the first tokens (through the masked pass, keeping every layer's keys and
    values), then each `step` feeds one token, which attends over every token fed before it
    and itself: the outputs are those of the full masked pass with a causal mask over the
    stepped tokens. One cache serves decodes one after another: `prefill` starts afresh.
    """

    def __init__(self):
        self.net: Transformer | None = None
        self.layers: list[list] = []  # per layer [keys, values], (B, heads, T, head_dim)

    def __len__(self) -> int:
        return self.layers[0][0].shape[2] if self.layers else 0

    def prefill(self, net: Transformer, x: Tensor, mask: Tensor | None = None) -> Tensor:
        """Start a decode of `net` with its first tokens x (B, T, width); the output of the
        last one, (B, width), which `mask` (T, T) must let attend to every token."""
        self.net, self.layers = net, [[] for _ in net.layers]
        return net(x, mask, self.layers)[:, -1]

    def step(self, x: Tensor) -> Tensor:
        """The output (B, width) of one new token x (B, width) that attends over the cache
        and joins it."""
        if self.net is None:
            raise ValueError("KVCache.step: prefill first")
        return self.net(x[:, None], None, self.layers)[:, 0]
