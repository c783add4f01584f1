"""The fast incremental decode of a `nets.Transformer`: `nets.KVCache`'s steps, tuned for a CPU.

`FastCache` has the interface of `nets.KVCache` (`prefill`, then `step` one token at a time)
and returns the same outputs (tests/test_flow.py checks both against the full masked pass, in
float64); it is what `ARFlow.inverse` and `ARFlow.sample` use by default (decode="fast").

Why a second copy: a decoding step here runs at batch ~64, width 128 on a 2-core CPU, where a
third of its time is per-op overhead (a step at batch 1 costs a third of one at batch 64), and
the reference's torch.cat of the cached keys and values costs O(t) at step t. So this one does
few tensor ops, keeps products in feature-major form (`_columns`), looks every weight, bias
column and cache view up once per decode (`_Bound`), not once per step, and writes each token
into buffers allocated once and kept from one decode to the next. A lite flow inverse at batch
64 takes the reference decode 1.2-1.25x as long as this one (2-core machine, 1 and 2 threads).
Gradients do not flow through it (the buffers are written in place): differentiate the full
masked pass, or decode="naive" or "reference".
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .nets import Layer, SelfAttention, Transformer


def _columns(weight: Tensor, bias_column: Tensor, x_t: Tensor) -> Tensor:
    """A linear layer applied to the columns of x_t (in, B): W @ x_t + b, (out, B).

    The same product as F.linear(x_t.T, W, b).T, but with the weight as stored as the left
    operand and the small activation transposed, MKL runs it 10-15% faster at batch 64, width
    128 (measured on the 2-core course machine; no copy of W is made)."""
    return torch.addmm(bias_column, weight, x_t)


def _ln_args(ln: nn.LayerNorm) -> tuple:
    """The arguments after the input of F.layer_norm that make it `ln` (no module call)."""
    return ln.normalized_shape, ln.weight, ln.bias, ln.eps


def _mix(attn: SelfAttention, qkv: Tensor, mask: Tensor | None) -> Tensor:
    """`attn`'s output (B, T, width) from the tokens' qkv projections (B, T, 3 width)."""
    B, T, W3 = qkv.shape
    q, k, v = qkv.view(B, T, 3, attn.heads, W3 // (3 * attn.heads)).permute(2, 0, 3, 1, 4)
    y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    return attn.proj(y.transpose(1, 2).reshape(B, T, W3 // 3))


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


def _attend_newest(x: Tensor, w: _Bound, qkv: tuple[Tensor, Tensor, Tensor], n: int) -> Tensor:
    """x + Attn for the newest of n cached tokens (slot n - 1), whose layer input is x (B, W),
    then x + MLP: the layer's output for that token, (B, W)."""
    q, k, v = qkv
    a = (q[n - 1] * k[:n]).sum(2, keepdim=True).mul_(w.scale).softmax(dim=0)  # (n, heads, 1, B)
    # one query over a handful of keys: plain products beat SDPA's per-call overhead here
    x = x + _columns(w.proj_w, w.proj_b, (a * v[:n]).sum(dim=0).view(-1, x.shape[0])).t()
    h = F.layer_norm(x, *w.ln2)
    return x + _columns(w.down_w, w.down_b, F.gelu(_columns(w.up_w, w.up_b, h.t()))).t()


class FastCache:
    """Queries, keys and values of every layer for the tokens fed so far, feature-major.

    One buffer per layer, (max_len, 3 * width, B): slot t is token t's qkv projection, all
    heads, transposed, i.e. what `_columns` returns for that token. A step fills its slot with
    one product and the attention reduces over contiguous batch-length vectors, through
    per-head views q, k, v (max_len, heads, head_dim, B) made with the buffers. The query is
    kept with the key and value because the newest token's query is read back from its slot.
    The buffers are allocated at `max_len`, so step t copies none of the t cached tokens, and
    kept for the next decode while they fit (the blocks of a flow inverse decode one after
    another in one cache): writing into fresh 0.7 MB buffers page-faults them in, which cost
    the prefill's first writes about twice their time (lite size, batch 64, 2-core machine).
    """

    def __init__(self, max_len: int):
        self.max_len = max_len
        self.length = 0
        self.bound: list[_Bound] = []                       # the layers being decoded
        self.ln_out: tuple | None = None
        self.slots: list[Tensor] = []                       # per layer (max_len, 3W, B)
        self.qkv: list[tuple[Tensor, Tensor, Tensor]] = []  # per layer q, k, v views

    def __len__(self) -> int:
        return self.length

    def prefill(self, net: Transformer, x: Tensor, mask: Tensor | None = None) -> Tensor:
        """Start a decode of `net` with its first tokens x (B, T, width); the output of the
        last one, (B, width), which `mask` (T, T) must let attend to every token.

        Only the last token's output is read, so the last layer projects every token (their
        keys and values go in the cache) but attends and runs the MLP for the last alone."""
        (B, T, W), heads = x.shape, net.layers[0].attn.heads
        if T > self.max_len:
            raise ValueError(f"FastCache: {T} tokens exceed max_len={self.max_len}")
        self.bound = [_Bound.of(layer) for layer in net.layers]
        self.ln_out = _ln_args(net.ln_out)
        shape = (self.max_len, 3 * W, B)
        if len(self.slots) != len(net.layers) or self.slots[0].shape != shape \
                or self.slots[0].dtype != x.dtype or self.slots[0].device != x.device:
            self.slots = [x.new_empty(shape) for _ in net.layers]
        self.qkv = []
        for buf in self.slots:
            split = buf.view(self.max_len, 3, heads, W // heads, B)
            self.qkv.append((split[:, 0], split[:, 1], split[:, 2]))
        self.length = T
        for i, (layer, slots) in enumerate(zip(net.layers, self.slots)):
            qkv = layer.attn.qkv(layer.ln1(x))
            slots[:T] = qkv.permute(1, 2, 0)
            if i + 1 < len(net.layers):
                x = x + _mix(layer.attn, qkv, mask)
                x = x + layer.mlp(layer.ln2(x))
        out = _attend_newest(x[:, -1], self.bound[-1], self.qkv[-1], T)
        return F.layer_norm(out, *self.ln_out)

    def step(self, x: Tensor) -> Tensor:
        """The output (B, width) of one new token x (B, width) that attends over the cache
        and joins it."""
        t = self.length
        if not self.bound:
            raise ValueError("FastCache.step: prefill first")
        if t == self.max_len:
            raise ValueError(f"FastCache: {t + 1} tokens exceed max_len={self.max_len}")
        self.length = t + 1
        for w, slots, qkv in zip(self.bound, self.slots, self.qkv):
            slots[t] = _columns(w.qkv_w, w.qkv_b, F.layer_norm(x, *w.ln1).t())
            x = _attend_newest(x, w, qkv, t + 1)
        return F.layer_norm(x, *self.ln_out)
