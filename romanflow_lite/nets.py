"""Small transformer pieces shared by the flow, the critics and the student.

A pre-LN layer is x + Attn(LN x) followed by x + MLP(LN x). The stack takes an optional
boolean attention mask (True = may attend) and an optional key-value cache. With the cache,
a sequence can be fed a few tokens at a time: each call only does the work of its new tokens
and attends over everything cached so far. The AR-NF inverse uses this to stay at one token
of work per step (DESIGN.md section 4, notebook 06).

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

    The buffers are allocated once at `max_len`, so adding a token writes one slot instead of
    copying the whole cache (torch.cat would make step t cost O(t) memory traffic).
    """

    def __init__(self, n_layers: int, max_len: int):
        self.max_len = max_len
        self._k: list[Tensor | None] = [None] * n_layers
        self._v: list[Tensor | None] = [None] * n_layers
        self._len = [0] * n_layers

    def __len__(self) -> int:
        """Number of tokens cached (in the first layer; every layer advances together)."""
        return self._len[0]

    def extend(self, layer: int, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        """Append new keys and values (B, heads, t, head_dim) of `layer`; return all so far."""
        start, stop = self._len[layer], self._len[layer] + k.shape[2]
        if stop > self.max_len:
            raise ValueError(f"KVCache: {stop} tokens exceed max_len={self.max_len}")
        if self._k[layer] is None:
            shape = (*k.shape[:2], self.max_len, k.shape[3])
            self._k[layer] = k.new_empty(shape)
            self._v[layer] = v.new_empty(shape)
        self._k[layer][:, :, start:stop] = k
        self._v[layer][:, :, start:stop] = v
        self._len[layer] = stop
        return self._k[layer][:, :, :stop], self._v[layer][:, :, :stop]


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
        q, k, v = self.qkv(x).view(B, T, 3, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        if cache is not None:
            # the new queries attend to every cached key plus their own (mask: T x total)
            k, v = cache.extend(layer, k, v)
        if T == 1 and mask is None:
            # one query (a cached decoding step): plain products beat SDPA's per-call
            # overhead on a CPU (about 60 vs 100 us at batch 64, width 128)
            w = ((q * k).sum(-1, keepdim=True) * q.shape[-1] ** -0.5).softmax(dim=2)
            y = (w * v).sum(dim=2, keepdim=True)
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(y.transpose(1, 2).reshape(B, T, W))

    def cache_keys_values(self, x: Tensor, cache: KVCache, layer: int) -> None:
        """Only append x's keys and values to the cache (no queries, no output)."""
        B, T, W = x.shape
        _, k, v = self.qkv(x).view(B, T, 3, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        cache.extend(layer, k, v)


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

    def prefill(self, x: Tensor, cache: KVCache) -> None:
        """Put the keys and values of prefix tokens x (they attend to each other freely) in
        every layer of the cache. Their outputs are never read, so the last layer only
        computes keys and values: no attention, MLP or final norm for the prefix."""
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers[:-1]):
            x = layer(x, None, cache, i)
        self.layers[last].attn.cache_keys_values(self.layers[last].ln1(x), cache, last)
