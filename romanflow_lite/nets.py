"""Small transformer pieces shared by the flow, the critics and the student.

A pre-LN layer is x + Attn(LN x) followed by x + MLP(LN x). The stack takes an optional
boolean attention mask (True = may attend). For incremental decoding (the AR-NF inverse,
DESIGN.md section 4, notebook 06) it keeps a key-value cache: `Transformer.prefill` feeds the
first tokens, then `Transformer.step` one token at a time, each doing only its own token's
work and attending over everything cached so far. A step is written for a CPU at batch ~64,
width 128, where it costs about as much in per-op overhead and small matrix products as in
arithmetic: few tensor ops, and its products in feature-major form (`_columns`).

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


def _columns(linear: nn.Linear, x_t: Tensor) -> Tensor:
    """`linear` applied to the columns of x_t (in, B): W @ x_t + b, (out, B).

    The same product as linear(x_t.T).T, but with the weight as stored as the left operand
    and the small activation transposed, MKL runs it 10-15% faster than F.linear's x @ W^T
    at batch 64, width 128 (measured on the 2-core course machine; no copy of W is made)."""
    return torch.addmm(linear.bias[:, None], linear.weight, x_t)


class KVCache:
    """Queries, keys and values of every layer for the tokens seen so far, feature-major.

    One buffer per layer, (max_len, 3 * width, B): slot t is token t's qkv projection, all
    heads, transposed, i.e. what `_columns(attn.qkv, x.T)` returns for that token. A decoding
    step fills its slot with one product and the attention reduces over contiguous
    batch-length vectors. The query is kept with the key and value because the newest
    token's query is read back from its slot. The buffers are allocated once at `max_len`,
    so step t does not copy the t cached tokens (torch.cat would cost O(t) per step).
    """

    def __init__(self, n_layers: int, max_len: int):
        self.max_len = max_len
        self._qkv: list[Tensor | None] = [None] * n_layers
        self._len = [0] * n_layers

    def __len__(self) -> int:
        """Number of tokens cached (in the first layer; every layer advances together)."""
        return self._len[0]

    def reserve(self, layer: int, n: int, x: Tensor) -> Tensor:
        """The next n slots of `layer`, (n, 3 * width, B), for the caller to fill with the
        qkv of n new tokens; x (B, ..., width) gives the batch size, width, dtype, device."""
        start, stop = self._len[layer], self._len[layer] + n
        if stop > self.max_len:
            raise ValueError(f"KVCache: {stop} tokens exceed max_len={self.max_len}")
        if self._qkv[layer] is None:
            self._qkv[layer] = x.new_empty(self.max_len, 3 * x.shape[-1], x.shape[0])
        self._len[layer] = stop
        return self._qkv[layer][start:stop]

    def filled(self, layer: int) -> Tensor:
        """Every filled slot of `layer`, (len, 3 * width, B)."""
        return self._qkv[layer][: self._len[layer]]


class SelfAttention(nn.Module):
    """Multi-head self-attention with an optional boolean mask and key-value cache."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        if width % heads:
            raise ValueError(f"SelfAttention: width {width} is not divisible by heads {heads}")
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)

    def forward(self, x: Tensor, mask: Tensor | None = None, cache: KVCache | None = None,
                layer: int = 0) -> Tensor:
        """x (B, T, width) attending to itself. With a cache (a prefill), the tokens' q, k, v
        are also appended to it for the decoding steps that follow; the attention itself is
        the cache-free one either way, so it sees only these T tokens."""
        B, T, W = x.shape
        qkv = self.qkv(x)
        if cache is not None:
            cache.reserve(layer, T, x).copy_(qkv.permute(1, 2, 0))
        q, k, v = qkv.view(B, T, 3, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(y.transpose(1, 2).reshape(B, T, W))

    def append(self, x: Tensor, cache: KVCache, layer: int) -> None:
        """Put the qkv projection of one new token x (B, width) in the next cache slot."""
        slot = cache.reserve(layer, 1, x)[0]
        if torch.is_grad_enabled():  # out= is not differentiable: compute, then copy
            slot.copy_(_columns(self.qkv, x.t()))
        else:  # the same product, written in place
            torch.addmm(self.qkv.bias[:, None], self.qkv.weight, x.t(), out=slot)

    def attend(self, cache: KVCache, layer: int) -> Tensor:
        """The attention output (B, width) of the newest cached token over every cached one.

        One query over a handful of keys: plain products beat SDPA's per-call overhead on a
        CPU (about 60 vs 100 us at batch 64, width 128)."""
        qkv = cache.filled(layer)
        S, W3, B = qkv.shape
        q, k, v = qkv.view(S, 3, self.heads, W3 // (3 * self.heads), B).unbind(1)
        w = ((q[-1] * k).sum(2, keepdim=True) * q.shape[2] ** -0.5).softmax(dim=0)
        y = (w * v).sum(dim=0)  # w: (keys, heads, 1, B), y: (heads, head_dim, B)
        return _columns(self.proj, y.view(W3 // 3, B)).t()


class Layer(nn.Module):
    """One pre-LN transformer layer: x + Attn(LN x), then x + MLP(LN x)."""

    def __init__(self, width: int, heads: int, mlp_ratio: int = 4):
        super().__init__()
        self.ln1 = nn.LayerNorm(width)
        self.attn = SelfAttention(width, heads)
        self.ln2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, mlp_ratio * width), nn.GELU(),
                                 nn.Linear(mlp_ratio * width, width))

    def forward(self, x: Tensor, mask: Tensor | None = None, cache: KVCache | None = None,
                layer: int = 0) -> Tensor:
        x = x + self.attn(self.ln1(x), mask, cache, layer)
        return x + self.mlp(self.ln2(x))

    def step(self, x: Tensor, cache: KVCache, layer: int) -> Tensor:
        """`forward` for one new token x (B, width) that attends over the cache."""
        self.attn.append(self.ln1(x), cache, layer)
        return self.finish(x, cache, layer)

    def finish(self, x: Tensor, cache: KVCache, layer: int) -> Tensor:
        """The layer's output for the newest cached token, whose input (B, width) is x."""
        x = x + self.attn.attend(cache, layer)
        up, _, down = self.mlp  # nn.GELU() is F.gelu; the hidden layer stays feature-major
        return x + _columns(down, F.gelu(_columns(up, self.ln2(x).t()))).t()


class Transformer(nn.Module):
    """A stack of pre-LN layers with a final LayerNorm, over (B, T, width) tokens.

    `mask`: (T, T) bool, True = may attend (None: every token sees every token).
    Incremental decoding: `prefill` the first tokens into a cache from `new_cache`, then feed
    one token at a time with `step`; each token attends over every token cached before it.
    """

    def __init__(self, width: int, depth: int, heads: int, mlp_ratio: int = 4):
        super().__init__()
        if depth < 1:
            raise ValueError(f"Transformer: depth must be >= 1, got {depth}")
        self.layers = nn.ModuleList(Layer(width, heads, mlp_ratio) for _ in range(depth))
        self.ln_out = nn.LayerNorm(width)

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        for layer in self.layers:
            x = layer(x, mask)
        return self.ln_out(x)

    def new_cache(self, max_len: int) -> KVCache:
        return KVCache(len(self.layers), max_len)

    def prefill(self, x: Tensor, cache: KVCache, mask: Tensor | None = None) -> Tensor:
        """Feed the first tokens x (B, T, width) into an empty cache; return the output of the
        last one, (B, width), which `mask` (T, T) must let attend to every token.

        Only the last token's output is read, so the last layer projects every token (their
        keys and values go in the cache) but attends and runs the MLP for the last alone."""
        if len(cache):
            raise ValueError(f"Transformer.prefill: the cache must be empty, it holds "
                             f"{len(cache)} tokens")
        *first, last = self.layers
        for i, layer in enumerate(first):
            x = layer(x, mask, cache, i)
        qkv = last.attn.qkv(last.ln1(x))
        cache.reserve(len(first), x.shape[1], x).copy_(qkv.permute(1, 2, 0))
        return self.ln_out(last.finish(x[:, -1], cache, len(first)))

    def step(self, x: Tensor, cache: KVCache) -> Tensor:
        """The output (B, width) of one new token x (B, width) that attends over the cache
        and joins it."""
        for i, layer in enumerate(self.layers):
            x = layer.step(x, cache, i)
        return self.ln_out(x)
