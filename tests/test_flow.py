"""The AR-NF core (romanflow_lite.flow, romanflow_lite.nets) against independent computations:
autograd Jacobians, brute-force masks, numerical quadrature, and the forward/inverse pair.

Exactness is asserted in float64 on tiny flows so the whole file runs in seconds.
"""
import math

import numpy as np
import pytest
import torch
from scipy.integrate import trapezoid

from romanflow_lite.config import FlowConfig
from romanflow_lite.decode import FastCache
from romanflow_lite.flow import DECODES, ARFlow, FlowOutput, InverseOutput
import torch.nn.functional as F

from romanflow_lite.nets import (KVCache, SelfAttention, Transformer, fp32_linear,
                                 prefix_causal_mask, written_out_attention)

D64 = torch.float64


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny float64 models gain nothing from threads, and on a shared 2-core machine
    a second thread made a training step 30x slower; restore the setting afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny_cfg(**overrides) -> FlowConfig:
    """Three blocks (identity, reversed, identity) so both orders are covered."""
    values = dict(chunk=3, action_dim=2, context_dim=5, n_context=2, n_blocks=3)
    return FlowConfig.at("smoke", **{**values, **overrides})


def make_flow(cfg=None, head_std=0.3, seed=0) -> ARFlow:
    """A float64 flow whose zero-initialised output heads are randomised (non-trivial)."""
    torch.manual_seed(seed)
    flow = ARFlow(cfg or tiny_cfg()).double()
    if head_std:
        for block in flow.blocks:
            torch.nn.init.normal_(block.head.weight, std=head_std)
            torch.nn.init.normal_(block.head.bias, std=head_std)
    return flow


def inputs(cfg, B, seed=1, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    a = scale * torch.randn(B, cfg.chunk, cfg.action_dim, generator=g, dtype=D64)
    c = torch.randn(B, cfg.n_context, cfg.context_dim, generator=g, dtype=D64)
    return a, c


def max_diff(x, y) -> float:
    return (x - y).abs().max().item()


# -- nets ------------------------------------------------------------------------------------
def test_prefix_causal_mask_matches_its_definition():
    n_prefix, n_tokens = 3, 4
    mask = prefix_causal_mask(n_prefix, n_tokens)
    for q in range(n_prefix + n_tokens):
        for k in range(n_prefix + n_tokens):
            if q < n_prefix:  # context sees all context, never actions
                expected = k < n_prefix
            else:  # action j sees all context and actions <= j
                expected = k < n_prefix or k <= q
            assert mask[q, k].item() == expected, (q, k)


@pytest.mark.parametrize("depth", [1, 2])
@pytest.mark.parametrize("make_cache", [KVCache, lambda: FastCache(7)], ids=["reference", "fast"])
def test_kv_cache_matches_full_masked_pass(depth, make_cache):
    torch.manual_seed(0)
    net = Transformer(width=16, depth=depth, heads=4).double()
    x = torch.randn(3, 2 + 5, 16, dtype=D64)
    mask = prefix_causal_mask(2, 5)
    full = net(x, mask)
    cache = make_cache()
    with pytest.raises(ValueError, match="prefill first"):
        cache.step(x[:, 0])
    # the context and the first token in one prefill (the flow inverse's start token: it sees
    # the whole prefix, which never sees it), then one token per step
    for grad in (True, False):  # the fast cache writes its slots in place
        with torch.set_grad_enabled(grad):
            outs = [cache.prefill(net, x[:, :3], mask[:3, :3])]  # a prefill starts afresh
            outs += [cache.step(x[:, t]) for t in range(3, 7)]
        assert len(cache) == 7
        assert max_diff(torch.stack(outs, 1), full[:, 2:]) < 1e-12
    # the context alone in the prefill (its last token sees the whole context), then steps
    outs = [cache.prefill(net, x[:, :2])] + [cache.step(x[:, t]) for t in range(2, 7)]
    assert max_diff(torch.stack(outs, 1), full[:, 1:]) < 1e-12
    if isinstance(cache, FastCache):
        with pytest.raises(ValueError, match="8 tokens exceed max_len=7"):
            cache.step(x[:, 0])


def test_fast_cache_steps_equal_the_reference_steps():
    # the tuned decode against the few-line one, step by step, on a stack with a wider MLP
    torch.manual_seed(2)
    net = Transformer(width=24, depth=3, heads=3, mlp_ratio=2).double()
    x = torch.randn(5, 9, 24, dtype=D64)
    ref, fast = KVCache(), FastCache(9)
    assert max_diff(ref.prefill(net, x[:, :4]), fast.prefill(net, x[:, :4])) < 1e-13
    for t in range(4, 9):
        assert max_diff(ref.step(x[:, t]), fast.step(x[:, t])) < 1e-13
    assert len(ref) == len(fast) == 9


def test_one_fast_cache_serves_decodes_one_after_another():
    # the flow inverse's blocks decode one after another in one cache: each decode must match
    # its own network's full masked pass, whatever the previous one's batch size or shape
    torch.manual_seed(1)
    nets = [Transformer(width=16, depth=2, heads=4).double(),
            Transformer(width=16, depth=3, heads=2).double(),
            Transformer(width=8, depth=1, heads=1).double()]
    x = torch.randn(3, 6, 16, dtype=D64)
    mask = prefix_causal_mask(2, 4)
    cache, buffers = FastCache(6), []
    for net, B in zip([nets[0]] + nets + nets, (3, 3, 3, 3, 2, 1, 3)):
        xb = x[:B, :, :net.ln_out.normalized_shape[0]]
        outs = [cache.prefill(net, xb[:, :3], mask[:3, :3])]
        outs += [cache.step(xb[:, t]) for t in range(3, 6)]
        assert max_diff(torch.stack(outs, 1), net(xb, mask)[:, 2:]) < 1e-12
        buffers.append(cache.slots)
    assert buffers[1] is buffers[0]  # the same shape again: the buffers are kept
    assert buffers[2] is not buffers[1]  # a deeper network: made again
    with pytest.raises(ValueError, match="7 tokens exceed max_len=6"):
        FastCache(6).prefill(nets[0], torch.randn(3, 7, 16, dtype=D64))


# -- identity at init --------------------------------------------------------------------------
def test_identity_at_init_and_standard_normal_log_prob():
    cfg = tiny_cfg()
    flow = make_flow(cfg, head_std=0)
    a, c = inputs(cfg, 4)
    out = flow(a, c)
    assert isinstance(out, FlowOutput)
    assert torch.equal(out.z, a)
    assert len(out.states) == cfg.n_blocks and all(torch.equal(h, a) for h in out.states)
    expected = torch.distributions.Normal(0.0, 1.0).log_prob(a).sum(dim=(1, 2))
    assert max_diff(out.log_prob, expected) < 1e-12
    assert max_diff(flow.inverse(a, c).actions, a) < 1e-12


# -- forward <-> inverse -----------------------------------------------------------------------
@pytest.mark.parametrize("decode", DECODES)
def test_round_trip_fresh_weights(decode):
    cfg = tiny_cfg()
    flow = make_flow(cfg)
    a, c = inputs(cfg, 8)
    out = flow(a, c)
    assert max_diff(out.z, a) > 0.1  # the flow is far from the identity
    assert max_diff(flow.inverse(out.z, c, decode).actions, a) < 1e-9


def test_round_trip_after_training():
    cfg = tiny_cfg()
    flow = make_flow(cfg, head_std=0.05)
    g = torch.Generator().manual_seed(3)
    W = torch.randn(cfg.n_context * cfg.context_dim, cfg.chunk * cfg.action_dim, generator=g,
                    dtype=D64)

    def toy_batch(B):  # actions are a smooth function of the context, plus a little noise
        c = torch.randn(B, cfg.n_context, cfg.context_dim, generator=g, dtype=D64)
        mean = torch.tanh(c.flatten(1) @ W / 3).view(B, cfg.chunk, cfg.action_dim)
        return mean + 0.1 * torch.randn(mean.shape, generator=g, dtype=D64), c

    opt = torch.optim.Adam(flow.parameters(), lr=3e-3)
    losses = []
    for _ in range(200):
        a, c = toy_batch(64)
        loss = -flow(a, c, noise=True, generator=g).log_prob.mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-20:]) < np.mean(losses[:20]) - 1.0  # it learned something

    a, c = toy_batch(16)
    with torch.no_grad():
        z = flow(a, c).z
        for decode in DECODES:
            assert max_diff(flow.inverse(z, c, decode).actions, a) < 1e-9
        z_prior = torch.randn(z.shape, generator=g, dtype=D64)
        assert max_diff(flow(flow.inverse(z_prior, c).actions, c).z, z_prior) < 1e-9


def test_decodes_agree_and_return_forward_states():
    cfg = tiny_cfg()
    flow = make_flow(cfg)
    z, c = inputs(cfg, 6, seed=5)
    results = {decode: flow.inverse(z, c, decode) for decode in DECODES}
    fast = results["fast"]
    assert isinstance(fast, InverseOutput)
    out = flow(fast.actions, c)
    assert max_diff(out.z, z) < 1e-9
    assert torch.equal(fast.states[0], fast.actions)  # h^0 is the action chunk
    for decode, result in results.items():
        assert max_diff(result.actions, fast.actions) < 1e-12, decode
        assert len(result.states) == cfg.n_blocks
        for h, h_fwd in zip(result.states, out.states):
            assert max_diff(h, h_fwd) < 1e-9, decode
    with pytest.raises(ValueError, match="decode must be one of"):
        flow.inverse(z, c, "cached")


def test_reference_and_naive_decodes_are_differentiable_alike():
    cfg = tiny_cfg()
    flow = make_flow(cfg)
    z, c = inputs(cfg, 2, seed=6)
    grads = []
    for decode in ("reference", "naive"):
        zr = z.clone().requires_grad_()
        flow.inverse(zr, c, decode).actions.pow(2).sum().backward()
        grads.append(zr.grad)
    assert grads[0].abs().max() > 0.1 and max_diff(*grads) < 1e-12


def test_block_inverse_inverts_block():
    cfg = tiny_cfg()
    flow = make_flow(cfg)
    h, c = inputs(cfg, 4)
    n_tokens = cfg.n_context + cfg.chunk
    for block in flow.blocks:
        h_out, _ = block(h, c)
        for cache in (None, KVCache(), FastCache(n_tokens)):
            assert max_diff(block.inverse(h_out, c, cache), h) < 1e-9


# -- exact likelihood --------------------------------------------------------------------------
def test_log_prob_equals_autograd_log_det():
    cfg = tiny_cfg()
    flow = make_flow(cfg)
    a, c = inputs(cfg, 3)
    log_prob = flow.log_prob(a, c)
    D = cfg.chunk * cfg.action_dim
    for i in range(a.shape[0]):
        def z_of_a(x, i=i):
            return flow(x.view(1, cfg.chunk, cfg.action_dim), c[i:i + 1]).z.flatten()

        J = torch.autograd.functional.jacobian(z_of_a, a[i].flatten())
        assert J.shape == (D, D)
        _, log_abs_det = torch.linalg.slogdet(J)
        z = z_of_a(a[i].flatten())
        log_normal = -0.5 * (z ** 2).sum() - 0.5 * D * math.log(2 * math.pi)
        assert abs(log_abs_det.item()) > 0.1  # a volume change is actually being measured
        assert abs(log_prob[i].item() - (log_normal + log_abs_det).item()) < 1e-8


def test_each_block_is_autoregressive_in_its_own_order():
    cfg = tiny_cfg(chunk=4)
    flow = make_flow(cfg)
    assert [b.reverse for b in flow.blocks] == [False, True, False]
    h, c = inputs(cfg, 2)
    H = cfg.chunk
    for block in flow.blocks:
        out, s = block(h, c)
        for t in range(H):
            h2 = h.clone()
            h2[:, t] += 0.7
            out2, s2 = block(h2, c)
            order = list(range(H))[::-1] if block.reverse else list(range(H))
            j = order.index(t)  # position of time step t in this block's order
            before, after = order[:j], order[j + 1:]
            for p in before:  # outputs before j do not see h_t
                assert max_diff(out2[:, p], out[:, p]) < 1e-12
            for p in before + [t]:  # shift by one: s_j depends on h_{<j} only, not on h_j
                assert max_diff(s2[:, p], s[:, p]) < 1e-12
            assert max_diff(out2[:, t], out[:, t]) > 1e-3
            if after:  # the next position in order does depend on h_t
                assert max_diff(s2[:, after[0]], s[:, after[0]]) > 1e-6


def density_on_grid(flow, cfg, axes):
    """pi(a | c) on the grid spanned by `axes` (one 1-d array per chunk position), one c."""
    mesh = np.meshgrid(*axes, indexing="ij")
    a = torch.tensor(np.stack([m.ravel() for m in mesh], 1), dtype=D64)[:, :, None]
    c = torch.randn(1, cfg.n_context, cfg.context_dim, generator=torch.Generator().manual_seed(2),
                    dtype=D64).expand(a.shape[0], -1, -1)
    with torch.no_grad():
        return flow.log_prob(a, c).exp().numpy().reshape(mesh[0].shape)


def test_density_integrates_to_one_one_position():
    cfg = tiny_cfg(chunk=1, action_dim=1)
    flow = make_flow(cfg, head_std=0.1)
    x = np.linspace(-25, 25, 1001)
    p = density_on_grid(flow, cfg, [x])
    standard_normal = np.exp(-0.5 * x ** 2) / math.sqrt(2 * math.pi)
    assert np.abs(p - standard_normal).max() > 0.01  # the weights moved it off N(0, 1)
    assert abs(trapezoid(p, x) - 1) < 1e-8


def test_density_integrates_to_one_two_positions():
    # two positions make the map non-linear: position 1 depends on position 0 and vice versa
    cfg = tiny_cfg(chunk=2, action_dim=1)
    flow = make_flow(cfg, head_std=0.1)
    x = np.linspace(-14, 14, 121)  # the trapezoid rule converges fast on smooth tails
    p = density_on_grid(flow, cfg, [x, x])
    assert abs(trapezoid(trapezoid(p, x, axis=1), x) - 1) < 1e-6


# -- bounds, gradients, sampling ---------------------------------------------------------------
def test_log_scales_stay_inside_bound_for_extreme_inputs():
    cfg = tiny_cfg()
    flow = make_flow(cfg, head_std=10.0)
    a, c = inputs(cfg, 16, scale=1e4)
    out = flow(a, 1e4 * c)
    s = torch.stack(out.log_scales)
    assert s.abs().max() <= cfg.log_scale_bound
    assert s.abs().max() > 0.99 * cfg.log_scale_bound  # the clip is what keeps it there
    assert torch.isfinite(out.log_prob).all()


def test_gradients_reach_every_parameter():
    cfg = tiny_cfg()
    flow = make_flow(cfg)
    a, c = inputs(cfg, 8)
    (-flow(a, c, noise=True).log_prob.mean()).backward()
    for name, p in flow.named_parameters():
        assert p.grad is not None and p.grad.abs().max() > 0, name


def test_noise_perturbs_the_input_state_by_train_noise():
    cfg = tiny_cfg()
    flow = make_flow(cfg)
    a, c = inputs(cfg, 1000)
    out = flow(a, c, noise=True, generator=torch.Generator().manual_seed(0))
    noise = out.states[0] - a
    assert abs(noise.std().item() / cfg.train_noise - 1) < 0.05
    assert torch.equal(flow(a, c).states[0], a)


def test_temperature_scales_z():
    cfg = tiny_cfg()
    flow = make_flow(cfg)
    _, c = inputs(cfg, 5)
    shape = (5, cfg.chunk, cfg.action_dim)
    z = torch.randn(shape, generator=torch.Generator().manual_seed(11), dtype=D64)
    for T in (0.0, 0.5, 1.0):
        for decode in DECODES:
            a = flow.sample(c, temperature=T, generator=torch.Generator().manual_seed(11),
                            decode=decode)
            assert max_diff(a, flow.inverse(T * z, c).actions) < 1e-10
            assert max_diff(flow(a, c).z, T * z) < 1e-9


def test_float32_inputs_work_with_a_float64_flow():
    cfg = tiny_cfg()
    flow = make_flow(cfg)
    a, c = inputs(cfg, 2)
    a32, c32 = a.float(), c.float()
    assert max_diff(flow.log_prob(a32, c32), flow.log_prob(a32.double(), c32.double())) < 1e-12


def test_lite_preset_builds_and_runs_in_float32():
    cfg = FlowConfig.at("lite")
    flow = ARFlow(cfg)
    a = torch.rand(2, cfg.chunk, cfg.action_dim) * 2 - 1
    c = torch.randn(2, cfg.n_context, cfg.context_dim)
    with torch.no_grad():
        out = flow(a, c)
        assert out.log_prob.shape == (2,) and out.z.shape == a.shape
        assert flow.sample(c).shape == a.shape


# -- bf16 autocast (trainer.autocast): the float32 path unchanged, the bf16 path close ----------
BF16 = dict(device_type="cpu", dtype=torch.bfloat16)


def test_fp32_linear_is_the_layer_outside_autocast_and_float32_inside():
    torch.manual_seed(0)
    layer, x = torch.nn.Linear(8, 3), torch.randn(4, 8)
    assert torch.equal(fp32_linear(layer, x), layer(x))
    with torch.autocast(**BF16):
        assert layer(x).dtype == torch.bfloat16  # what autocast makes of a plain layer
        xb = x.to(torch.bfloat16)
        y = fp32_linear(layer, xb)
    assert y.dtype == torch.float32 and torch.equal(y, layer(xb.float()))
    assert fp32_linear(layer.double(), x.double()).dtype == torch.float64  # never downcast


def test_float32_attention_is_torchs_fused_kernel_and_the_bf16_path_agrees():
    torch.manual_seed(0)
    attn, x, mask = SelfAttention(16, 2), torch.randn(3, 7, 16), prefix_causal_mask(2, 5)
    q, k, v = attn.qkv(x).view(3, 7, 3, 2, 8).permute(2, 0, 3, 1, 4)
    fused = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    assert torch.equal(attn(x, mask), attn.proj(fused.transpose(1, 2).reshape(3, 7, 16)))
    # the written-out formula is the same attention (float32 rounding apart), mask included
    scores = (q @ k.transpose(-2, -1)) / math.sqrt(8)
    by_hand = torch.where(mask, scores.exp(), 0.0)
    by_hand = (by_hand / by_hand.sum(-1, keepdim=True)) @ v
    torch.testing.assert_close(written_out_attention(q, k, v, mask), by_hand, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fused, by_hand, rtol=1e-5, atol=1e-6)
    with torch.autocast(**BF16):
        y = attn(x, mask)
    assert y.dtype == torch.bfloat16
    torch.testing.assert_close(y.float(), attn(x, mask), rtol=0, atol=0.05)


def test_bf16_log_prob_is_close_to_float32_and_its_log_det_terms_are_float32():
    cfg = tiny_cfg()
    # heads of a flow's typical size: with head_std 0.3 this flow's log-probs reach -4e4, and
    # a bf16 rounding of a conditioner feature moves them by percents
    flow = make_flow(cfg, head_std=0.05).float()
    a, c = (t.float() for t in inputs(cfg, 32))
    ref = flow(a, c)
    with torch.autocast(**BF16):
        out = flow(a, c)
    assert out.log_prob.dtype == out.z.dtype == torch.float32
    assert all(s.dtype == torch.float32 for s in out.log_scales)
    assert not torch.equal(out.log_prob, ref.log_prob)  # bf16 did run, so the next check can fail
    torch.testing.assert_close(out.log_prob, ref.log_prob, rtol=0.02, atol=0.01)


def test_each_block_stays_autoregressive_under_bf16():
    """The mask holds exactly in the bf16 path too: a masked key weighs exactly 0, so the
    Jacobian stays triangular and the log-determinant stays the sum of the log-scales."""
    cfg = tiny_cfg(chunk=4)
    flow = make_flow(cfg).float()
    h, c = (t.float() for t in inputs(cfg, 2))
    with torch.autocast(**BF16):
        for block in flow.blocks:
            out, s = block(h, c)
            order = list(range(cfg.chunk))[::-1] if block.reverse else list(range(cfg.chunk))
            for j, t in enumerate(order):
                h2 = h.clone()
                h2[:, t] += 0.7
                out2, s2 = block(h2, c)
                for p in order[:j]:
                    assert torch.equal(out2[:, p], out[:, p]) and torch.equal(s2[:, p], s[:, p])
                assert torch.equal(s2[:, t], s[:, t])


# -- bad input -----------------------------------------------------------------------------------
def test_bad_inputs_raise_clear_errors():
    cfg = tiny_cfg()
    flow = make_flow(cfg)
    a, c = inputs(cfg, 4)
    with pytest.raises(ValueError, match=r"actions: expected shape \(B, 3, 2\).*got \(4, 4, 2\)"):
        flow(torch.zeros(4, 4, 2, dtype=D64), c)
    with pytest.raises(ValueError, match=r"actions: expected shape .*got \(3, 2\)"):
        flow.log_prob(a[0], c)
    with pytest.raises(ValueError, match=r"context: expected shape \(4, 2, 5\).*got \(4, 2, 6\)"):
        flow(a, torch.zeros(4, 2, 6, dtype=D64))
    with pytest.raises(ValueError, match=r"context: expected shape \(4, 2, 5\).*got \(3, 2, 5\)"):
        flow(a, c[:3])
    bad = a.clone()
    bad[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="actions: NaN or Inf in 1 of 24"):
        flow(bad, c)
    with pytest.raises(ValueError, match="z: NaN or Inf"):
        flow.inverse(torch.full_like(a, float("inf")), c)
    with pytest.raises(ValueError, match="context: NaN or Inf"):
        flow.sample(torch.full_like(c, float("nan")))
    with pytest.raises(ValueError, match="temperature must be >= 0"):
        flow.sample(c, temperature=-1.0)
    with pytest.raises(ValueError, match="width 30 is not divisible by FlowConfig.heads 4"):
        ARFlow(tiny_cfg(width=30, heads=4))
    with pytest.raises(TypeError, match="cfg must be a FlowConfig"):
        ARFlow({"chunk": 3})


# -- benchmark CLI -------------------------------------------------------------------------------
def test_bench_flow_cli_runs_at_smoke_scale(tmp_path, capsys):
    from romanflow_lite.tools import bench
    from romanflow_lite.base.files import read_json

    default = torch.get_num_threads()
    results = bench.main(["flow", "--scale", "smoke", "--repeats", "1", "--threads", "1,2",
                          "--json", str(tmp_path / "bench.json")])
    assert [r["threads"] for r in results] == [1, 2]
    assert torch.get_num_threads() == default  # the thread count is put back
    for result in results:
        assert result["params"] == sum(p.numel() for p in ARFlow(FlowConfig.at("smoke")).parameters())
        for B in (1, 64):
            assert result[f"max_abs_diff_cached_naive_b{B}"] < 1e-4
            assert result[f"inverse_cached_ms_b{B}"] > 0 and result[f"inverse_naive_ms_b{B}"] > 0
    written = read_json(tmp_path / "bench.json")
    assert [w == pytest.approx(r) for w, r in zip(written, results)] == [True, True]
    out = capsys.readouterr().out
    assert "speedup_cached_over_naive_b64" in out
    rows = {line.split()[0]: line.split()[1:] for line in out.splitlines() if line.strip()}
    assert rows["threads"] == ["1", "2"]  # one column per thread count
    assert bench.thread_counts(None) == sorted({1, default})
    for bad in ("0", "1,x", ""):
        with pytest.raises(ValueError, match="--threads"):
            bench.thread_counts(bad)
    with pytest.raises(SystemExit):
        bench.main(["no-such-bench"])
