"""Small transformer pieces shared by the flow, the critics and the student.

A pre-LN layer is x + Attn(LN x) followed by x + MLP(LN x). The stack takes an optional
boolean attention mask (True = may attend) and an optional key-value cache. With the cache,
a sequence can be fed a few tokens at a time: each call only does the work of its new tokens
and attends over everything cached so far. The AR-NF inverse uses this to stay at one token
of work per step (DESIGN.md section 4, notebook 06): `Transformer.prefill` feeds the first
tokens, then `Transformer.step` one token at a time, with as few tensor ops as possible (on a
CPU at small sizes a decoding step costs about as much in per-op overhead as in arithmetic).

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


class KVCache:
    """Keys and values of every layer for the tokens seen so far.

    One buffer per layer, (B, max_len, 2 * width): token t's keys then values, all heads, in
    row t, the layout the qkv projection produces them in. Adding a token is then one copy
    into its row, with no permute (a decoding step is dominated by small ops like these), and
    the buffers are allocated once at `max_len`, so step t does not copy the t cached tokens
    (torch.cat would make step t cost O(t) memory traffic).
    """

    def __init__(self, n_layers: int, max_len: int):
        self.max_len = max_len
        self._kv: list[Tensor | None] = [None] * n_layers
        self._len = [0] * n_layers

    def __len__(self) -> int:
        """Number of tokens cached (in the first layer; every layer advances together)."""
        return self._len[0]

    def extend(self, layer: int, kv: Tensor) -> Tensor:
        """Append the keys and values (B, t, 2 * width) of `layer`'s new tokens; return all
        cached so far, (B, len, 2 * width)."""
        start, stop = self._len[layer], self._len[layer] + kv.shape[1]
        if stop > self.max_len:
            raise ValueError(f"KVCache: {stop} tokens exceed max_len={self.max_len}")
        if self._kv[layer] is None:
            self._kv[layer] = kv.new_empty(kv.shape[0], self.max_len, kv.shape[2])
        self._kv[layer][:, start:stop] = kv
        self._len[layer] = stop
        return self._kv[layer][:, :stop]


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
        B, T, W = x.shape
        qkv = self.qkv(x)
        if cache is None:
            q, k, v = qkv.view(B, T, 3, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        else:
            # the new queries attend to every cached key plus their own (mask: T x total)
            kv = cache.extend(layer, qkv[..., W:])
            q = qkv[..., :W].view(B, T, self.heads, W // self.heads).transpose(1, 2)
            k, v = kv.view(B, kv.shape[1], 2, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(y.transpose(1, 2).reshape(B, T, W))

    def step(self, x: Tensor, cache: KVCache, layer: int) -> Tensor:
        """One new token x (B, width): cache its keys and values, attend over all cached."""
        B, W = x.shape
        q, kv = F.linear(x, self.qkv.weight, self.qkv.bias).split([W, 2 * W], dim=1)
        kv = cache.extend(layer, kv[:, None])
        k, v = kv.view(B, kv.shape[1], 2, self.heads, W // self.heads).unbind(2)
        # one query over a handful of keys: plain products beat SDPA's per-call overhead on a
        # CPU (about 60 vs 100 us at batch 64, width 128); weights (B, keys, heads)
        q = q.view(B, 1, self.heads, W // self.heads)
        w = ((q * k).sum(-1) * q.shape[-1] ** -0.5).softmax(dim=1)
        y = (w[..., None] * v).sum(dim=1)
        return F.linear(y.view(B, W), self.proj.weight, self.proj.bias)

    def cache_keys_values(self, x: Tensor, cache: KVCache, layer: int) -> None:
        """Only append x's keys and values to the cache (no queries, no output)."""
        W = x.shape[-1]
        cache.extend(layer, F.linear(x, self.qkv.weight[W:], self.qkv.bias[W:]))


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
        x = x + self.attn.step(self.ln1(x), cache, layer)
        return x + self.mlp(self.ln2(x))


class Transformer(nn.Module):
    """A stack of pre-LN layers with a final LayerNorm, over (B, T, width) tokens.

    `mask`: (T, T_total) bool, True = may attend (None: every token sees every token).
    `cache`: a KVCache from `new_cache`; the call then appends its T tokens to the cache and
    they attend over all cached tokens, so T_total = len(cache) after the call.
    """

    def __init__(self, width: int, depth: int, heads: int, mlp_ratio: int = 4):
        super().__init__()
        if depth < 1:
            raise ValueError(f"Transformer: depth must be >= 1, got {depth}")
        self.layers = nn.ModuleList(Layer(width, heads, mlp_ratio) for _ in range(depth))
        self.ln_out = nn.LayerNorm(width)

    def forward(self, x: Tensor, mask: Tensor | None = None,
                cache: KVCache | None = None) -> Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x, mask, cache, i)
        return self.ln_out(x)

    def new_cache(self, max_len: int) -> KVCache:
        return KVCache(len(self.layers), max_len)

    def prefill(self, x: Tensor, cache: KVCache, mask: Tensor | None = None) -> Tensor:
        """Feed the first tokens x (B, T, width) into an empty cache; return the output of the
        last one, (B, width). `mask` (T, T) must let the last token attend to every token.

        Only the last token's output is read, so the last layer computes keys and values for
        the others but attention, MLP and final norm for the last token alone."""
        *first, last = self.layers
        for i, layer in enumerate(first):
            x = layer(x, mask, cache, i)
        last.attn.cache_keys_values(last.ln1(x[:, :-1]), cache, len(first))
        return self.ln_out(last.step(x[:, -1], cache, len(first)))

    def step(self, x: Tensor, cache: KVCache) -> Tensor:
        """The output (B, width) of one new token x (B, width) that attends over the cache
        and joins it: `forward(x[:, None], cache=cache)[:, 0]` in fewer tensor ops."""
        for i, layer in enumerate(self.layers):
            x = layer.step(x, cache, i)
        return self.ln_out(x)
