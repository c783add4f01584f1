"""The Jacobi decoder (romanflow_lite.jacobi) against the flow's sequential inverse (eq. 7),
in float64 on flows whose zero-initialised heads are randomised, so no block is the identity."""
import numpy as np
import pytest
import torch

from romanflow_lite.config import FlowConfig
from romanflow_lite.flow import ARFlow
from romanflow_lite.il import policy_fn
from romanflow_lite.jacobi import (JacobiPolicy, jacobi_block_inverse, jacobi_inverse,
                                   jacobi_sample)
from romanflow_lite.policy import FlowPolicy

D64 = torch.float64
pytestmark = pytest.mark.usefixtures("one_thread")

SIZES = {  # three blocks (both orders, the last one not reversed), lite, lite at robosuite's H, d
    "tiny": FlowConfig.at("smoke", chunk=4, action_dim=2, context_dim=5, n_blocks=3),
    "lite": FlowConfig.at("lite"),
    "lite_robosuite": FlowConfig.at("lite", chunk=10, action_dim=7),
}


def perturb(flow: ARFlow, seed: int = 0, scale: float = 0.5) -> ARFlow:
    """Random output heads instead of the zero init: log-scales and shifts of about `scale`
    (the heads read a LayerNorm'd stream, so the std is scale / sqrt(width))."""
    g = torch.Generator().manual_seed(seed)
    std = scale / flow.cfg.width ** 0.5
    with torch.no_grad():
        for block in flow.blocks:
            for p in (block.head.weight, block.head.bias):
                p.copy_(std * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return flow


def make_flow(cfg: FlowConfig, seed: int = 0) -> ARFlow:
    torch.manual_seed(seed)
    return perturb(ARFlow(cfg).double(), seed)


def inputs(cfg: FlowConfig, B: int = 3, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, cfg.chunk, cfg.action_dim, generator=g, dtype=D64),
            torch.randn(B, cfg.n_context, cfg.context_dim, generator=g, dtype=D64))


def max_diff(x, y) -> float:
    return (x - y).abs().max().item()


@pytest.mark.parametrize("size", SIZES)
def test_h_sweeps_equal_the_sequential_inverse(size):
    cfg = SIZES[size]
    flow = make_flow(cfg)
    z, c = inputs(cfg)
    with torch.no_grad():
        assert max_diff(flow(z, c).z, z) > 0.1  # far from the identity
        seq = flow.inverse(z, c)
        jac = jacobi_inverse(flow, z, c)  # sweeps=None: H
        assert max_diff(jac.actions, jacobi_inverse(flow, z, c, cfg.chunk).actions) == 0
        assert max_diff(jac.actions, seq.actions) < 1e-10
        assert len(jac.states) == cfg.n_blocks and jac.states[0] is jac.actions
        for h_j, h_s in zip(jac.states, seq.states):
            assert max_diff(h_j, h_s) < 1e-10
        # more sweeps leave the fixed point where it is; fewer do not reach it
        assert max_diff(jacobi_inverse(flow, z, c, cfg.chunk + 2).actions, seq.actions) < 1e-10
        assert max_diff(jacobi_inverse(flow, z, c, cfg.chunk - 1).actions, seq.actions) > 1e-6


@pytest.mark.parametrize("size", ["tiny", "lite_robosuite"])
def test_k_sweeps_are_exact_on_the_first_k_positions_of_each_blocks_order(size):
    cfg = SIZES[size]
    flow = make_flow(cfg)
    h_in, c = inputs(cfg, seed=2)
    H = cfg.chunk
    assert {b.reverse for b in flow.blocks} == {False, True}
    with torch.no_grad():
        for block in flow.blocks:
            h_out, _ = block(h_in, c)
            order = list(range(H))[::-1] if block.reverse else list(range(H))
            for k in range(1, H):
                x = jacobi_block_inverse(block, h_out, c, k)
                err = (x - h_in).abs().amax(dim=(0, 2))  # per time step
                exact, rest = order[:k], order[k:]
                assert err[exact].max() < 1e-10, (block.reverse, k)
                # the next position and the last of the order are not yet solved
                assert err[rest[0]] > 1e-6 and err[rest[-1]] > 1e-6, (block.reverse, k)
            assert max_diff(jacobi_block_inverse(block, h_out, c, H), h_in) < 1e-10
            # the start is x^(0) = h_out: one sweep is h_out exp(s) + mu with (mu, s) of h_out,
            # read off the block's forward pass out = (h_out - mu) exp(-s)
            out, s = block(h_out, c)
            one = h_out * torch.exp(s) + (h_out - out * torch.exp(s))
            assert max_diff(jacobi_block_inverse(block, h_out, c, 1), one) < 1e-10


def test_k_sweeps_cost_k_full_masked_passes_per_block():
    cfg = SIZES["tiny"]
    flow = make_flow(cfg)
    z, c = inputs(cfg)
    calls = []

    def record(block):
        def hook(module, args):
            seq, mask = args
            calls.append((block, seq.shape[1], mask is block.mask))
        return hook

    handles = [b.transformer.register_forward_pre_hook(record(b)) for b in flow.blocks]
    try:
        for k in (1, 2, cfg.chunk):
            calls.clear()
            with torch.no_grad():
                jacobi_inverse(flow, z, c, k)
            assert len(calls) == cfg.n_blocks * k, k
            # all over the whole chunk with the block's own prefix-causal mask, last block first
            assert all(n == cfg.n_context + cfg.chunk and full for _, n, full in calls)
            assert [b for b, _, _ in calls] == [b for b in reversed(flow.blocks) for _ in range(k)]
    finally:
        for h in handles:
            h.remove()


def make_teacher(cfg: FlowConfig, obs_dim: int = 6, n_tasks: int = 3) -> FlowPolicy:
    torch.manual_seed(0)
    teacher = FlowPolicy(obs_dim, n_tasks, cfg, hidden=32).double().eval()
    perturb(teacher.flow)
    return teacher


@pytest.mark.parametrize("size", ["tiny", "lite"])
def test_policy_with_h_sweeps_acts_as_the_teacher(size):
    cfg = SIZES[size]
    teacher = make_teacher(cfg)
    rng = np.random.default_rng(0)
    obs, task = rng.normal(size=(5, 6)), np.array([0, 1, 2, 1, 0])
    policy = JacobiPolicy(teacher)
    assert policy.sweeps == cfg.chunk
    a0 = teacher.act(obs, task, temperature=0.0)
    assert np.abs(a0).max() > 0.05 and (np.abs(a0) < 1).mean() > 0.5  # not all clamped away
    np.testing.assert_allclose(policy.act(obs, task, temperature=0.0), a0, rtol=0, atol=1e-10)
    # at a temperature, one generator seed gives both the same z, hence the same chunks
    teacher_fn, jacobi_fn = policy_fn(teacher, 0.5, seed=7), policy_fn(policy, 0.5, seed=7)
    for _ in range(2):
        np.testing.assert_allclose(jacobi_fn(obs, task), teacher_fn(obs, task), rtol=0, atol=1e-10)
    # fewer sweeps change the chunk
    assert np.abs(JacobiPolicy(teacher, 1).act(obs, task, 0.0) - a0).max() > 1e-6


def test_sample_draws_z_as_the_flow_does():
    cfg = SIZES["tiny"]
    flow = make_flow(cfg)
    _, c = inputs(cfg)
    with torch.no_grad():
        a = jacobi_sample(flow, c, None, 0.7, torch.Generator().manual_seed(3))
        b = flow.sample(c, 0.7, torch.Generator().manual_seed(3))
        assert max_diff(a, b) < 1e-10
        assert max_diff(jacobi_sample(flow, c, None, 0.0), flow.inverse(torch.zeros_like(a), c).actions) < 1e-10


def test_bad_inputs_raise_clear_errors():
    cfg = SIZES["tiny"]
    flow = make_flow(cfg)
    z, c = inputs(cfg)
    for bad in (0, -1, 1.5, True, "4"):
        with pytest.raises(ValueError, match="sweeps must be an integer >= 1"):
            jacobi_inverse(flow, z, c, bad)
    with pytest.raises(ValueError, match=r"z: expected shape \(B, 4, 2\)"):
        jacobi_inverse(flow, z[:, :2], c)
    with pytest.raises(ValueError, match=r"context: expected shape \(3, 2, 5\)"):
        jacobi_inverse(flow, z, c[:2])
    with pytest.raises(TypeError, match="flow must be an ARFlow"):
        jacobi_inverse(flow.blocks[0], z, c)
    with pytest.raises(ValueError, match="temperature must be >= 0"):
        jacobi_sample(flow, c, temperature=-1.0)
    with pytest.raises(TypeError, match="teacher must be a FlowPolicy"):
        JacobiPolicy(flow)
