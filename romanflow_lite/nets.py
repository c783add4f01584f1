"""Small transformer pieces shared by the flow, the critics and the student.

A pre-LN layer is x + Attn(LN x) followed by x + MLP(LN x). The stack takes an optional
boolean attention mask (True = may attend). For incremental decoding (the AR-NF inverse,
DESIGN.md section 4, notebook 06) it keeps a key-value cache: `Transformer.prefill` feeds the
first tokens, then `Transformer.step` one token at a time, each doing only its own token's
work and attending over everything cached so far.

A decoding step is written for a CPU at batch ~64, width 128, where a third of its time is
per-op overhead (a step at batch 1 costs a third of one at batch 64): few tensor ops, products
in feature-major form (`_columns`), and every weight, bias column and cache view looked up
once per cache (`KVCache`), not once per step. Gradients do not flow through a decode (the
cache is written in place): differentiate the full masked pass instead.

Nothing here knows about flows, critics, simulators or files.
"""
from __future__ import annotations

from typing import NamedTuple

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


def _columns(weight: Tensor, bias_column: Tensor, x_t: Tensor) -> Tensor:
    """A linear layer applied to the columns of x_t (in, B): W @ x_t + b, (out, B).

    The same product as F.linear(x_t.T, W, b).T, but with the weight as stored as the left
    operand and the small activation transposed, MKL runs it 10-15% faster at batch 64, width
    128 (measured on the 2-core course machine; no copy of W is made)."""
    return torch.addmm(bias_column, weight, x_t)


class SelfAttention(nn.Module):
    """Multi-head self-attention with an optional boolean mask."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        if width % heads:
            raise ValueError(f"SelfAttention: width {width} is not divisible by heads {heads}")
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        """x (B, T, width) attending to itself."""
        return self.mix(self.qkv(x), mask)

    def mix(self, qkv: Tensor, mask: Tensor | None = None) -> Tensor:
        """The attention output (B, T, width) from the tokens' qkv projections (B, T, 3 width)."""
        B, T, W3 = qkv.shape
        q, k, v = qkv.view(B, T, 3, self.heads, W3 // (3 * self.heads)).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(y.transpose(1, 2).reshape(B, T, W3 // 3))


class Layer(nn.Module):
    """One pre-LN transformer layer: x + Attn(LN x), then x + MLP(LN x)."""

    def __init__(self, width: int, heads: int, mlp_ratio: int = 4):
        super().__init__()
        self.ln1 = nn.LayerNorm(width)
        self.attn = SelfAttention(width, heads)
        self.ln2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, mlp_ratio * width), nn.GELU(),
                                 nn.Linear(mlp_ratio * width, width))

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        x = x + self.attn(self.ln1(x), mask)
        return x + self.mlp(self.ln2(x))


def _ln_args(ln: nn.LayerNorm) -> tuple:
    """The arguments after the input of F.layer_norm that make it `ln` (no module call)."""
    return ln.normalized_shape, ln.weight, ln.bias, ln.eps


class _Bound(NamedTuple):
    """One layer's parameters as plain tensors, biases as columns, for feature-major steps."""

    ln1: tuple   # (normalized_shape, weight, bias, eps), the arguments of F.layer_norm
    qkv_w: Tensor
    qkv_b: Tensor
    proj_w: Tensor
    proj_b: Tensor
    ln2: tuple
    up_w: Tensor
    up_b: Tensor
    down_w: Tensor
    down_b: Tensor
    scale: float  # 1 / sqrt(head_dim)

    @classmethod
    def of(cls, layer: Layer) -> _Bound:
        (up, _, down), attn = layer.mlp, layer.attn  # nn.GELU() is F.gelu
        return cls(_ln_args(layer.ln1), attn.qkv.weight, attn.qkv.bias[:, None],
                   attn.proj.weight, attn.proj.bias[:, None], _ln_args(layer.ln2),
                   up.weight, up.bias[:, None],
                   down.weight, down.bias[:, None],
                   (attn.qkv.out_features // (3 * attn.heads)) ** -0.5)


class KVCache:
    """Queries, keys and values of every layer for the tokens seen so far, feature-major.

    One buffer per layer, (max_len, 3 * width, B): slot t is token t's qkv projection, all
    heads, transposed, i.e. what `_columns` returns for that token. A decoding step fills its
    slot with one product and the attention reduces over contiguous batch-length vectors,
    through per-head views q, k, v (max_len, heads, head_dim, B) made once. The query is
    kept with the key and value because the newest token's query is read back from its slot.
    The buffers are allocated once at `max_len`, so step t does not copy the t cached tokens
    (torch.cat would cost O(t) per step). The cache also holds the network's layers bound as
    plain tensors (`_Bound`), which is what the steps read.
    """

    def __init__(self, net: Transformer, max_len: int, share: KVCache | None = None):
        """share: another cache, of a network of the same depth and max_len, whose buffers this
        one reuses (decodes that run one after another, like the blocks of a flow inverse).
        Fresh 0.7 MB buffers per block cost ~10% of a lite inverse at batch 64 in allocator
        work (glibc hands them back to the OS between blocks and page-faults them in again)."""
        self.max_len = max_len
        self.length = 0
        self.bound = [_Bound.of(layer) for layer in net.layers]
        self.ln_out = _ln_args(net.ln_out)
        self.heads = net.layers[0].attn.heads
        if share is None:
            self.slots: list[Tensor] = []                       # per layer (max_len, 3W, B)
            self.qkv: list[tuple[Tensor, Tensor, Tensor]] = []  # per layer q, k, v views
        elif share.max_len != max_len or len(share.bound) != len(self.bound):
            raise ValueError(f"KVCache: cannot share buffers of max_len={share.max_len}, depth "
                             f"{len(share.bound)} with max_len={max_len}, depth {len(self.bound)}")
        else:  # the same lists: whichever cache allocates first fills them for both
            self.slots, self.qkv = share.slots, share.qkv

    def __len__(self) -> int:
        return self.length

    def grow(self, n: int, x: Tensor) -> int:
        """Make room for n new tokens and return the first new slot's index; x (B, ..., W)
        gives the batch size, width, dtype and device of the buffers (made on first use)."""
        start = self.length
        if start + n > self.max_len:
            raise ValueError(f"KVCache: {start + n} tokens exceed max_len={self.max_len}")
        B, W = x.shape[0], x.shape[-1]
        shape = (self.max_len, 3 * W, B)
        if not self.slots or self.slots[0].shape != shape or self.slots[0].dtype != x.dtype \
                or self.slots[0].device != x.device:
            self.slots.clear()
            self.qkv.clear()
            for _ in self.bound:
                buf = x.new_empty(shape)
                split = buf.view(self.max_len, 3, self.heads, W // self.heads, B)
                self.slots.append(buf)
                self.qkv.append((split[:, 0], split[:, 1], split[:, 2]))
        self.length = start + n
        return start


def _attend_newest(x: Tensor, w: _Bound, qkv: tuple[Tensor, Tensor, Tensor], n: int) -> Tensor:
    """x + Attn for the newest of n cached tokens (slot n - 1), whose layer input is x (B, W),
    then x + MLP: the layer's output for that token, (B, W)."""
    q, k, v = qkv
    a = (q[n - 1] * k[:n]).sum(2, keepdim=True).mul_(w.scale).softmax(dim=0)  # (n, heads, 1, B)
    # one query over a handful of keys: plain products beat SDPA's per-call overhead here
    x = x + _columns(w.proj_w, w.proj_b, (a * v[:n]).sum(dim=0).view(-1, x.shape[0])).t()
    h = F.layer_norm(x, *w.ln2)
    return x + _columns(w.down_w, w.down_b, F.gelu(_columns(w.up_w, w.up_b, h.t()))).t()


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

    def new_cache(self, max_len: int, share: KVCache | None = None) -> KVCache:
        return KVCache(self, max_len, share)

    def prefill(self, x: Tensor, cache: KVCache, mask: Tensor | None = None) -> Tensor:
        """Feed the first tokens x (B, T, width) into an empty cache; return the output of the
        last one, (B, width), which `mask` (T, T) must let attend to every token.

        Only the last token's output is read, so the last layer projects every token (their
        keys and values go in the cache) but attends and runs the MLP for the last alone."""
        if len(cache):
            raise ValueError(f"Transformer.prefill: the cache must be empty, it holds "
                             f"{len(cache)} tokens")
        T = x.shape[1]
        cache.grow(T, x)
        for i, (layer, slots) in enumerate(zip(self.layers, cache.slots)):
            qkv = layer.attn.qkv(layer.ln1(x))
            slots[:T] = qkv.permute(1, 2, 0)
            if i + 1 < len(self.layers):
                x = x + layer.attn.mix(qkv, mask)
                x = x + layer.mlp(layer.ln2(x))
        out = _attend_newest(x[:, -1], cache.bound[-1], cache.qkv[-1], T)
        return F.layer_norm(out, *cache.ln_out)

    def step(self, x: Tensor, cache: KVCache) -> Tensor:
        """The output (B, width) of one new token x (B, width) that attends over the cache
        and joins it."""
        t = cache.grow(1, x)
        for w, slots, qkv in zip(cache.bound, cache.slots, cache.qkv):
            slots[t] = _columns(w.qkv_w, w.qkv_b, F.layer_norm(x, *w.ln1).t())
            x = _attend_newest(x, w, qkv, t + 1)
        return F.layer_norm(x, *cache.ln_out)
