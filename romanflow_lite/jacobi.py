"""A training-free parallel decoder of the AR-NF teacher: each block's inverse (eq. 7) by
Jacobi sweeps instead of position after position.

A block's sequential inverse solves h_in_j = h_out_j * exp(s_j) + mu_j one position at a time,
because (mu_j, s_j) read the context and the positions already recovered, h_in_{<j} (eq. 3).
A Jacobi sweep updates every position at once from the previous estimate x^(n):

    x^(0) = h_out,   x^(n+1) = h_out * exp(s(x^(n))) + mu(x^(n)),

where (mu, s)(x) is the block's own parallel pass (`ARBlock.affine_params`: the prefix-causal
transformer over [context ; start, x shifted right by one] in the block's order, log-scales soft
clipped), the pass its likelihood uses. So a sweep costs one full masked pass. Position j of the
block's order reads only x^(n)_{<j}, and position 0 the context alone, so by induction positions
0..k-1 are exact after k sweeps and the whole block after H: H sweeps give the sequential inverse
(up to rounding), fewer an approximation exact on the first k positions of each block's order
(the last k time steps of a time-reversed block). The estimate is started from h_out, the
block's output side, which is also the answer of an identity block.

    jacobi_block_inverse   one block, k sweeps
    jacobi_inverse         the flow, f_1^{-1} o ... o f_L^{-1}, k sweeps per block
    jacobi_sample          z ~ N(0, T^2 I) drawn as ARFlow.sample draws it, then jacobi_inverse
    JacobiPolicy           a FlowPolicy's encoder with the Jacobi decode, `act` as FlowPolicy.act

Everything here is differentiable (no in-place writes); gradient tracking is left to the caller.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from .flow import ARBlock, ARFlow, InverseOutput
from .noise import standard_normal

# the sweeps notebook 05 evaluates (those below H) and the latency harness times
SWEEPS = (1, 2, 4)


def check_sweeps(sweeps, chunk: int) -> int:
    """`sweeps` as an integer >= 1 (None: the chunk length H, the exact decode)."""
    if sweeps is None:
        return chunk
    if isinstance(sweeps, bool) or not isinstance(sweeps, (int, np.integer)) or sweeps < 1:
        raise ValueError(f"sweeps must be an integer >= 1 (or None for H = {chunk}), got {sweeps!r}")
    return int(sweeps)


def jacobi_block_inverse(block: ARBlock, h_out: Tensor, context: Tensor, sweeps: int) -> Tensor:
    """h_in (B, H, d) of one block from h_out (B, H, d), natural time order, by `sweeps` Jacobi
    sweeps; exact on the first `sweeps` positions of the block's order. `affine_params` takes
    and returns natural order (the reversal is inside it), so the sweep needs no flips."""
    x = h_out
    for _ in range(sweeps):
        mu, s = block.affine_params(x, context)
        x = h_out * torch.exp(s) + mu
    return x


def jacobi_inverse(flow: ARFlow, z: Tensor, context: Tensor,
                   sweeps: int | None = None) -> InverseOutput:
    """z -> a through f_1^{-1} o ... o f_L^{-1} (eq. 7), each block inverted by `sweeps` Jacobi
    sweeps (None: H, equal to `ARFlow.inverse` up to rounding), L * sweeps masked passes in all.
    The states [h^0, ..., h^{L-1}] are the blocks' decoded inputs, as ARFlow.inverse returns them."""
    if not isinstance(flow, ARFlow):
        raise TypeError(f"jacobi_inverse: flow must be an ARFlow, got {type(flow).__name__}")
    sweeps = check_sweeps(sweeps, flow.cfg.chunk)
    z = flow._check_chunk("z", z)  # the flow's own checks, so errors read as ARFlow.inverse's
    context = flow._check_context(context, z.shape[0])
    h, states = z, []
    for block in reversed(flow.blocks):
        h = jacobi_block_inverse(block, h, context, sweeps)
        states.append(h)
    states.reverse()
    return InverseOutput(actions=h, states=states)


def jacobi_sample(flow: ARFlow, context: Tensor, sweeps: int | None = None,
                  temperature: float = 1.0, generator: torch.Generator | None = None) -> Tensor:
    """Actions (B, H, d): the Jacobi inverse of z ~ N(0, temperature^2 I), z drawn as
    `ARFlow.sample` draws it (same shape, dtype and generator calls), so one generator state
    gives both decoders the same z; temperature 0 gives z = 0."""
    if not temperature >= 0:
        raise ValueError(f"temperature must be >= 0, got {temperature}")
    context = flow._check_context(context)
    p = flow.blocks[0].start
    shape = (context.shape[0], flow.cfg.chunk, flow.cfg.action_dim)
    z = temperature * standard_normal(shape, generator, p.dtype, p.device)
    return jacobi_inverse(flow, z, context, sweeps).actions


class JacobiPolicy(nn.Module):
    """A FlowPolicy (`.encoder`, `.flow`) acting through the Jacobi decode with `sweeps` sweeps
    per block (None: H, the teacher's own actions). `act` has FlowPolicy.act's interface, so
    il.policy_fn and the rollout harness take it as they take the teacher."""

    def __init__(self, teacher: nn.Module, sweeps: int | None = None):
        super().__init__()
        if not isinstance(getattr(teacher, "flow", None), ARFlow):
            raise TypeError(f"JacobiPolicy: teacher must be a FlowPolicy (an ARFlow as .flow), "
                            f"got {type(teacher).__name__}")
        self.encoder, self.flow = teacher.encoder, teacher.flow
        self.sweeps = check_sweeps(sweeps, self.flow.cfg.chunk)

    @torch.no_grad()
    def act(self, obs, task, temperature: float = 0.5, generator: torch.Generator | None = None,
            decode: str | None = None) -> np.ndarray:
        """Action chunks (B, H, d) in [-1, 1] for observations (B, obs_dim) and task ids (B,),
        clamped as FlowPolicy.act clamps; `decode` is accepted for a common interface and
        ignored (the sweeps are the decode)."""
        p = self.flow.blocks[0].start
        obs = torch.as_tensor(np.asarray(obs), dtype=p.dtype, device=p.device)
        task = torch.as_tensor(np.asarray(task), dtype=torch.long, device=p.device)
        a = jacobi_sample(self.flow, self.encoder(obs, task), self.sweeps, temperature, generator)
        return a.clamp(-1, 1).cpu().numpy()
