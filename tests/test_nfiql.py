"""NF-IQL (eq. 8-13): each objective against an independent computation, the critics' causality,
and the training loop's warm-up, resume and non-finite stop."""
import math

import numpy as np
import pytest
import torch

from romanflow_lite import offline_rl, trainer
from romanflow_lite.config import FlowConfig, NFIQLConfig
from romanflow_lite.critics import CriticEnsemble, PrefixCritic, ValueNet
from romanflow_lite.chunks import ChunkDataset
from romanflow_lite.nfiql import (advantage_weights, at_clip, chunk_q, clipped_fraction,
                                  critic_loss, effective_sample_size, expectile_loss,
                                  polyak_update, prefix_targets, saturation_point, weighted_nll)
from romanflow_lite.policy import FlowPolicy, GaussianBC
from romanflow_lite.base.files import load_checkpoint, save_checkpoint
from romanflow_lite.trainer import NonFiniteError

from conftest import make_episode


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

OBS_DIM, ACT_DIM, H = 5, 2, 4


def brute_force_targets(rewards, dones, next_values, gamma):
    """Eq. 8 with a Python loop: walk the prefix, stop adding (and bootstrapping) at a terminal."""
    B, H = len(rewards), len(rewards[0])
    out = np.zeros((B, H))
    for b in range(B):
        for j in range(H):
            total, ended = 0.0, False
            for i in range(j + 1):
                total += gamma ** i * rewards[b][i]
                if dones[b][i]:
                    ended = True
                    break
            if not ended:
                total += gamma ** (j + 1) * next_values[b][j]
            out[b, j] = total
    return out


def test_prefix_targets_equal_a_brute_force_loop_with_a_terminal_inside_the_chunk():
    # row 0: success (r 1, done) at position 2, then padding; row 1: no terminal; row 2: reward
    # and terminal at position 0
    rewards = [[0.0, 0.0, 1.0, 0.0], [0.5, 0.0, 0.25, 0.0], [1.0, 0.0, 0.0, 0.0]]
    dones = [[0, 0, 1, 1], [0, 0, 0, 0], [1, 1, 1, 1]]
    next_v = [[0.3, 0.6, 9.0, 9.0], [0.1, 0.2, 0.3, 0.4], [7.0, 7.0, 7.0, 7.0]]
    gamma = 0.9
    got = prefix_targets(torch.tensor(rewards, dtype=torch.float64),
                         torch.tensor(dones, dtype=torch.float64),
                         torch.tensor(next_v, dtype=torch.float64), gamma)
    expected = brute_force_targets(rewards, dones, next_v, gamma)
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-12)
    # by hand: row 0, prefix 1 bootstraps 0.9^2 * 0.6; prefixes 2, 3 end at the success: 0.81
    assert got[0, 1].item() == pytest.approx(0.81 * 0.6)
    assert got[0, 2].item() == pytest.approx(0.81) and got[0, 3].item() == pytest.approx(0.81)
    assert got[2].tolist() == pytest.approx([1.0] * 4)


def episode(T, rewards, dones, seed=0, task="t0"):
    return make_episode(np.random.default_rng(seed), T, OBS_DIM, ACT_DIM, task=task, goal_id=seed,
                        seed=seed, rewards=rewards, dones=dones)

def test_prefix_targets_on_chunk_windows_match_a_loop_over_the_episode():
    """D_H padding + eq. 8 against a loop over the raw episode: the window starting 2 steps
    before a success keeps the success's value after it (an absorbing state)."""
    ep = episode(5, [0, 0, 0, 0, 1], [0, 0, 0, 0, 1])  # success at the last step
    ds = ChunkDataset([ep], H, ["state"], {"t0": 0}, drop_truncated=True)
    v_of = {i: 0.1 * (i + 1) for i in range(6)}  # V(c_i): a made-up function of the step index
    gamma = 0.95
    for w in range(len(ds)):
        batch = ds.batch([w])
        t = int(batch["t"][0])
        next_v = torch.tensor([[v_of[min(t + j + 1, 5)] for j in range(H)]], dtype=torch.float64)
        got = prefix_targets(batch["rewards"].double(), batch["dones"].double(), next_v, gamma)[0]
        for j in range(H):  # the loop walks the episode itself
            total, k = 0.0, 0
            while k <= j and t + k < 5:
                total += gamma ** k * float(ep.rewards[t + k])
                if ep.dones[t + k]:
                    break
                k += 1
            else:
                total += gamma ** (j + 1) * v_of[t + j + 1]
            assert got[j].item() == pytest.approx(total), (t, j)


def test_prefix_targets_reject_mismatched_shapes():
    with pytest.raises(ValueError, match="share one"):
        prefix_targets(torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(2, 4), 0.9)


def test_critic_loss_and_chunk_q_by_loops():
    torch.manual_seed(0)
    q, y = torch.randn(3, 4, H, dtype=torch.float64), torch.randn(4, H, dtype=torch.float64)
    loop = sum((q[m, b, j] - y[b, j]) ** 2 for m in range(3) for b in range(4) for j in range(H))
    assert critic_loss(q, y).item() == pytest.approx(loop.item() / (3 * 4 * H))
    q_bar = chunk_q(q)
    for b in range(4):
        assert q_bar[b].item() == pytest.approx(sum(q[m, b, j].item() for m in range(3)
                                                     for j in range(H)) / (3 * H))
    with pytest.raises(ValueError, match=r"\(M, B, H\)"):
        critic_loss(q[0], y)


def test_expectile_loss_closed_form():
    u = torch.tensor([-2.0, -0.5, 0.0, 1.0, 3.0], dtype=torch.float64)
    tau = 0.8
    by_hand = (0.2 * 4 + 0.2 * 0.25 + 0.0 + 0.8 * 1 + 0.8 * 9) / 5
    assert expectile_loss(u, tau).item() == pytest.approx(by_hand)
    with pytest.raises(ValueError, match="tau"):
        expectile_loss(u, 1.0)


def sample_expectile(x, tau, iters=200):
    """The tau-expectile of a sample by bisection on its first-order condition
    tau * sum (x - m)_+ = (1 - tau) * sum (m - x)_+ (independent of the loss code)."""
    lo, hi = float(np.min(x)), float(np.max(x))
    for _ in range(iters):
        m = 0.5 * (lo + hi)
        g = tau * np.clip(x - m, 0, None).sum() - (1 - tau) * np.clip(m - x, 0, None).sum()
        lo, hi = (m, hi) if g > 0 else (lo, m)
    return 0.5 * (lo + hi)


@pytest.mark.parametrize("tau", [0.5, 0.75, 0.9])
def test_expectile_minimiser_over_a_constant_is_the_sample_expectile(tau):
    x = torch.as_tensor(np.random.default_rng(1).exponential(size=400), dtype=torch.float64)
    v = torch.zeros((), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([v], lr=1, max_iter=200, tolerance_grad=1e-14, tolerance_change=1e-16)

    def closure():
        opt.zero_grad()
        loss = expectile_loss(x - v, tau)
        loss.backward()
        return loss
    opt.step(closure)
    expected = sample_expectile(x.numpy(), tau)
    assert v.item() == pytest.approx(expected, abs=1e-6)
    if tau == 0.5:
        assert v.item() == pytest.approx(x.mean().item(), abs=1e-8)
    else:
        assert v.item() > x.mean().item()  # an upper expectile


def test_advantage_weights_clip_saturation_and_no_gradient():
    adv = torch.tensor([-1.0, 0.0, 0.02, 0.05, 50.0], requires_grad=True)
    beta, clip = 45.0, 5.0
    w = advantage_weights(adv, beta, clip)
    expected = [clip if beta * a > 700 else min(math.exp(beta * a), clip) for a in adv.tolist()]
    assert w.tolist() == pytest.approx(expected, rel=1e-6)
    assert not w.requires_grad and torch.isfinite(w).all()  # exp(2250) would overflow
    s = saturation_point(beta, clip)
    assert s == pytest.approx(math.log(5) / 45)
    assert w[adv.detach() >= s].eq(clip).all() and w[adv.detach() < s].lt(clip).all()
    assert saturation_point(0.0, clip) == math.inf
    with pytest.raises(ValueError, match="clip"):
        advantage_weights(adv, 1.0, 0.0)


def test_at_clip_counts_float32_weights_that_round_below_the_clip():
    for clip in (5.0, 20.0, 7.3):
        w = advantage_weights(torch.tensor([100.0, 0.0, -1.0]), 1.0, clip)  # float32
        assert at_clip(w, clip).tolist() == [True, False, False]
        assert clipped_fraction(w, clip) == pytest.approx(1 / 3)
        assert clipped_fraction(w.double(), clip) == pytest.approx(1 / 3)
    assert clipped_fraction(torch.tensor([5.0 * (1 - 1e-5)]), 5.0) == 0.0  # not at it


def test_effective_sample_size_by_hand():
    assert effective_sample_size(torch.ones(7)) == pytest.approx(7)
    assert effective_sample_size(torch.tensor([1.0, 0.0, 0.0])) == pytest.approx(1)
    assert effective_sample_size(torch.tensor([3.0, 1.0])) == pytest.approx(16 / 10)


def test_weighted_nll_holds_the_weight_fixed():
    log_prob = torch.tensor([-1.0, -2.0, -3.0], requires_grad=True)
    adv = torch.tensor([0.1, -0.2, 0.3], requires_grad=True)
    w = torch.exp(2 * adv)  # a weight that *would* carry a gradient to A
    loss = weighted_nll(log_prob, w, dims=2)
    loss.backward()
    assert loss.item() == pytest.approx(-(w.detach() * log_prob.detach()).mean().item() / 2)
    assert log_prob.grad.tolist() == pytest.approx((-w.detach() / 6).tolist())
    assert adv.grad is None  # sg[w]: nothing flows back into the critic side


def test_polyak_update_arithmetic():
    torch.manual_seed(0)
    online, target = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    before = [p.detach().clone() for p in target.parameters()]
    polyak_update(target, online, 0.1)
    for t, b, o in zip(target.parameters(), before, online.parameters()):
        torch.testing.assert_close(t, 0.9 * b + 0.1 * o.detach())
    polyak_update(target, online, 1.0)
    for t, o in zip(target.parameters(), online.parameters()):
        assert torch.equal(t, o)
    with pytest.raises(ValueError, match="rate"):
        polyak_update(target, online, 1.5)


def small_critic(seed=0):
    torch.manual_seed(seed)
    return PrefixCritic(OBS_DIM, 2, H, ACT_DIM, n_context=2, width=16, depth=2, heads=2, hidden=16)


def test_prefix_q_does_not_depend_on_later_actions():
    critic = small_critic().double()
    for p in critic.parameters():  # move off the init so that every path carries signal
        p.data.add_(0.1 * torch.randn_like(p))
    obs, task = torch.randn(3, OBS_DIM, dtype=torch.float64), torch.tensor([0, 1, 0])
    a = torch.rand(3, H, ACT_DIM, dtype=torch.float64) * 2 - 1
    q = critic(obs, task, a)
    assert q.shape == (3, H)
    for j in range(H):
        changed = a.clone()
        changed[:, j] += 0.5
        q2 = critic(obs, task, changed)
        torch.testing.assert_close(q2[:, :j], q[:, :j], atol=1e-12, rtol=0)  # prefixes before j
        assert (q2[:, j:] - q[:, j:]).abs().min() > 1e-8  # Q^(j) and later do see a_j


def test_ensemble_members_differ_and_stack():
    torch.manual_seed(0)
    ens = CriticEnsemble(2, obs_dim=OBS_DIM, n_tasks=2, chunk=H, action_dim=ACT_DIM, width=16,
                         depth=1, heads=2, hidden=16)
    obs, task = torch.randn(5, OBS_DIM), torch.zeros(5, dtype=torch.long)
    q = ens(obs, task, torch.zeros(5, H, ACT_DIM))
    assert q.shape == (2, 5, H) and torch.equal(q, torch.zeros_like(q))  # zero-initialised heads
    v = ValueNet(OBS_DIM, 2, 2, 8, 16)
    assert torch.equal(v(obs, task), torch.zeros(5))
    for m in ens.members:  # once the heads move, independent bodies give different values
        torch.nn.init.normal_(m.head.weight)
    q = ens(obs, task, torch.zeros(5, H, ACT_DIM))
    assert not torch.allclose(q[0], q[1])
    with pytest.raises(ValueError, match="actions must be"):
        ens(torch.randn(5, OBS_DIM), torch.zeros(5, dtype=torch.long), torch.zeros(5, H + 1, ACT_DIM))


# ----------------------------------------------------------------------------- the loop

def toy_chunks():
    eps = []
    for i in range(6):
        T = 10
        success = i % 2 == 0
        r = np.zeros(T)
        d = np.zeros(T)
        if success:
            r[-1] = d[-1] = 1
        eps.append(episode(T, r, d, seed=i, task=f"t{i % 2}"))
    return ChunkDataset(eps, H, ["state"], {"t0": 0, "t1": 1}, drop_truncated=True)


FLOW = FlowConfig(action_dim=ACT_DIM, chunk=H, context_dim=8, n_context=2, n_blocks=2, width=16,
                  depth=1, heads=2)
CFG = NFIQLConfig.at("smoke", warmup_steps=4, steps=6, batch_size=8, log_every=2, ckpt_every=3,
                     critic_width=16, critic_heads=2, value_hidden=16, actor_warmup=2, gamma=0.9)


def fit(critics, value, actors, data, cfg, ckpt_path, **kw):
    return trainer.fit(offline_rl.NFIQL(critics, value, actors, cfg), data, ckpt_path, **kw)


def build(seed=0):
    data = toy_chunks()
    stats = {"mean": data.obs.mean(0), "std": data.obs.std(0)}
    critics, value = offline_rl.build_critics(OBS_DIM, 2, H, ACT_DIM, CFG, stats, seed=seed)
    torch.manual_seed(seed)
    actors = {"flow": offline_rl.Actor(FlowPolicy(OBS_DIM, 2, FLOW, hidden=16), 1.0, 5.0),
              "gauss": offline_rl.Actor(GaussianBC(OBS_DIM, 2, H, ACT_DIM, 2, 8, 16), 1.0, 5.0)}
    return data, critics, value, actors


def state_of(*modules):
    return [t.detach().clone() for m in modules for t in m.state_dict().values()]


def test_warm_up_keeps_the_actor_frozen_and_trains_the_critics(tmp_path):
    data, critics, value, actors = build()
    actor0, critic0 = state_of(actors["flow"].model), state_of(critics)
    cfg = NFIQLConfig.at("smoke", **{**CFG.to_dict(), "steps": 0})
    hist = fit(critics, value, actors, data, cfg, tmp_path / "w.pt", progress=False)
    assert all(torch.equal(a, b) for a, b in zip(actor0, state_of(actors["flow"].model)))
    assert not all(torch.equal(a, b) for a, b in zip(critic0, state_of(critics)))
    assert set(hist["phase"]) == {"warm-up"} and np.isfinite(hist["q_loss"]).all()


def test_resume_gives_the_uninterrupted_run(tmp_path):
    data, critics, value, actors = build()
    full = fit(critics, value, actors, data, CFG, tmp_path / "a.pt", progress=False)
    reference = state_of(critics, value, actors["flow"].model, actors["gauss"].model)

    data, critics, value, actors = build()
    # stops after the first joint step
    fit(critics, value, actors, data, CFG, tmp_path / "b.pt", progress=False, stop_after=5)
    data, critics, value, actors = build()
    fit(critics, value, actors, data, CFG, tmp_path / "b.pt", progress=False, stop_after=1)
    data, critics, value, actors = build()
    resumed = fit(critics, value, actors, data, CFG, tmp_path / "b.pt", progress=False)
    again = state_of(critics, value, actors["flow"].model, actors["gauss"].model)
    assert all(torch.equal(a, b) for a, b in zip(reference, again))
    assert exactly_equal(resumed, full)
    assert {"flow/w_mean", "gauss/ess", "adv_std"} <= set(full)
    joint = [i for i, p in enumerate(full["phase"]) if p == "joint"]
    assert joint and all(np.isfinite(full["flow/loss"][i]) for i in joint)


def exactly_equal(a, b):
    """Histories equal value for value, NaN (an actor's term in the warm-up) equal to NaN."""
    return a.keys() == b.keys() and a["phase"] == b["phase"] and all(
        np.array_equal(np.asarray(a[k], float), np.asarray(b[k], float), equal_nan=True)
        for k in a if k != "phase")


def test_resume_refuses_changed_settings(tmp_path):
    data, critics, value, actors = build()
    fit(critics, value, actors, data, CFG, tmp_path / "c.pt", progress=False, stop_after=2)
    other = NFIQLConfig.at("smoke", **{**CFG.to_dict(), "tau": 0.9})
    with pytest.raises(ValueError, match="tau"):
        fit(critics, value, actors, data, other, tmp_path / "c.pt", progress=False)
    other = NFIQLConfig.at("smoke", **{**CFG.to_dict(), "gamma": 0.99})
    with pytest.raises(ValueError, match=r"c.pt: cannot resume.*gamma: checkpoint 0.9, now 0.99"):
        fit(critics, value, actors, data, other, tmp_path / "c.pt", progress=False)
    actors["flow"].beta = 3.0
    with pytest.raises(ValueError,
                       match=r"actor flow \[beta, clip\]: checkpoint \[1.0, 5.0\], now \[3.0, 5.0\]"):
        fit(critics, value, actors, data, CFG, tmp_path / "c.pt", progress=False)


def test_non_finite_values_stop_with_the_term_named(tmp_path):
    data, critics, value, actors = build()
    data.rewards[:] = np.nan
    with pytest.raises(NonFiniteError, match="step 0: the critic loss"):
        fit(critics, value, actors, data, CFG, tmp_path / "d.pt", progress=False)


def test_value_net_shape():
    v = ValueNet(OBS_DIM, 2, 2, 8, 16)
    assert v(torch.randn(3, OBS_DIM), torch.tensor([0, 1, 1])).shape == (3,)


def test_a_plain_nll_control_run_sees_the_batches_and_noise_of_the_nfiql_flow(tmp_path):
    """beta 0 alone skips the critics, yet trains exactly like a beta-0 flow inside a full run:
    same batches, same training noise (the Gaussian actor draws none)."""
    data, critics, value, actors = build()
    actors = {"flow": offline_rl.Actor(actors["flow"].model, 0.0, 5.0), "gauss": actors["gauss"]}
    fit(critics, value, actors, data, CFG, tmp_path / "full.pt", progress=False)
    in_run = state_of(actors["flow"].model)

    data, critics, value, actors = build()
    critic0 = state_of(critics)
    alone = {"control": offline_rl.Actor(actors["flow"].model, 0.0, 5.0)}
    hist = fit(critics, value, alone, data, CFG, tmp_path / "alone.pt", progress=False)
    assert all(torch.equal(a, b) for a, b in zip(in_run, state_of(alone["control"].model)))
    assert all(torch.equal(a, b) for a, b in zip(critic0, state_of(critics)))  # untouched
    assert "q_loss" not in hist and np.isfinite(hist["control/nll"][-1])


def one_line(excinfo) -> str:
    message = str(excinfo.value)
    assert "\n" not in message and len(message) < 300, message
    return message


def test_load_nfiql_refuses_other_sizes_and_kinds_by_name(tmp_path):
    data, critics, value, actors = build()
    path = tmp_path / "n.pt"
    fit(critics, value, actors, data, CFG, path, progress=False)
    stats = {"mean": data.obs.mean(0), "std": data.obs.std(0)}
    models = {n: a.model for n, a in actors.items()}
    offline_rl.load_nfiql(path, critics, value, models)  # the same networks load
    offline_rl.load_nfiql(path, critics, value, {"gauss": models["gauss"]})  # and a subset

    wide = NFIQLConfig.at("smoke", **{**CFG.to_dict(), "critic_width": 32})
    other_critics, other_value = offline_rl.build_critics(OBS_DIM, 2, H, ACT_DIM, wide, stats)
    with pytest.raises(ValueError) as e:
        offline_rl.load_nfiql(path, other_critics, other_value, models)
    assert one_line(e) == f"{path}: made with NFIQLConfig.critic_width 16, this model has 32"

    swapped = {"flow": models["gauss"], "gauss": models["flow"]}
    with pytest.raises(ValueError) as e:
        offline_rl.load_nfiql(path, critics, value, swapped)
    assert one_line(e) == f"{path}: its actors.flow is a 'flow', asked to load a 'bc'"

    bound = FlowPolicy(OBS_DIM, 2, FlowConfig(**{**FLOW.to_dict(), "log_scale_bound": 3.0}), hidden=16)
    with pytest.raises(ValueError) as e:
        offline_rl.load_nfiql(path, critics, value, {"flow": bound})
    assert one_line(e) == (f"{path}: made with actors.flow.FlowConfig.log_scale_bound 5.0, "
                           "this model has 3.0")

    # a record that matches the networks but weights that do not (a hand-edited file):
    # torch's error, its first line only; no record at all is refused by name
    state = load_checkpoint(path)
    state["model_config"] = {**offline_rl.critic_config(other_critics, other_value),
                             "actors": state["model_config"]["actors"]}
    save_checkpoint(state, path)
    with pytest.raises(ValueError) as e:
        offline_rl.load_nfiql(path, other_critics, other_value, models)
    assert one_line(e).startswith(f"{path}: the weights do not fit these networks: ")
    del state["model_config"]
    save_checkpoint(state, path)
    with pytest.raises(KeyError, match=r"not an NF-IQL checkpoint \(no \['model_config'\]\)"):
        offline_rl.load_nfiql(path, critics, value, models)


def test_resume_refuses_another_actor_flow(tmp_path):
    data, critics, value, actors = build()
    fit(critics, value, actors, data, CFG, tmp_path / "f.pt", progress=False, stop_after=2)
    torch.manual_seed(0)
    noisier = FlowPolicy(OBS_DIM, 2, FlowConfig(**{**FLOW.to_dict(), "train_noise": 0.1}), hidden=16)
    actors["flow"] = offline_rl.Actor(noisier, 1.0, 5.0)
    with pytest.raises(ValueError, match=r"f.pt: made with actors.flow.FlowConfig.train_noise "
                                         r"0.05, this model has 0.1$"):
        fit(critics, value, actors, data, CFG, tmp_path / "f.pt", progress=False)


def test_nfiql_records_its_inputs_and_retrains_when_the_il_checkpoint_changed(tmp_path, capsys):
    inputs = {"dataset_sha256": "d0", "il_checkpoint_sha256": {"flow": "f0", "bc": "b0"}}
    data, critics, value, actors = build()
    full = fit(critics, value, actors, data, CFG, tmp_path / "a.pt", progress=False)
    data, critics, value, actors = build()
    fit(critics, value, actors, data, CFG, tmp_path / "i.pt", progress=False, inputs=inputs)
    state = load_checkpoint(tmp_path / "i.pt")
    assert state["inputs"] == inputs
    assert state["model_config"]["NFIQLConfig"]["critic_width"] == 16
    assert state["model_config"]["actors"]["gauss"]["kind"] == "bc"
    capsys.readouterr()
    changed = {**inputs, "il_checkpoint_sha256": {"flow": "f1", "bc": "b0"}}
    data, critics, value, actors = build()
    again = fit(critics, value, actors, data, CFG, tmp_path / "i.pt", progress=False, inputs=changed)
    assert "stale (input il_checkpoint_sha256.flow changed)" in capsys.readouterr().out
    assert (tmp_path / "i.stale.pt").exists() and exactly_equal(again, full)
    assert load_checkpoint(tmp_path / "i.pt")["inputs"] == changed


# ----------------------------------------------------------------------------- precision

def at_precision(precision):
    return NFIQLConfig.at("smoke", **{**CFG.to_dict(), "precision": precision})


def test_bf16_keeps_q_v_and_the_losses_float32_and_stays_close_to_fp32(tmp_path):
    data, critics, value, actors = build()
    agent = offline_rl.NFIQL(critics, value, actors, at_precision("bf16"))
    batch = data.sample(8, np.random.default_rng(0))
    body_dtypes = []
    critics.members[0].body.layers[0].mlp[0].register_forward_hook(
        lambda m, i, out: body_dtypes.append(out.dtype))
    with agent.autocast():
        q = critics(batch["obs"], batch["task"], batch["actions"])
        v = value(batch["obs"], batch["task"])
    assert body_dtypes == [torch.bfloat16]  # the critic's transformer ran in bf16 ...
    assert q.dtype == v.dtype == torch.float32  # ... its read-outs in float32 (A = Q-bar - V)
    h16 = fit(critics, value, actors, data, at_precision("bf16"), tmp_path / "b.pt", progress=False)
    assert all(p.dtype == torch.float32 for m in (critics, value, actors["flow"].model)
               for p in m.parameters())
    assert load_checkpoint(tmp_path / "b.pt")["settings"]["precision"] == "bf16"
    data, critics, value, actors = build()
    h32 = fit(critics, value, actors, data, at_precision("fp32"), tmp_path / "a.pt", progress=False)
    assert load_checkpoint(tmp_path / "a.pt")["settings"]["precision"] == "fp32"
    assert not exactly_equal(h16, h32)  # bf16 did run, so the closeness below can fail
    for key in ("q_loss", "v_loss", "v_mean", "flow/loss", "flow/nll", "gauss/nll"):
        np.testing.assert_allclose(h16[key], h32[key], rtol=0.05, atol=0.01, err_msg=key)


def test_resume_is_exact_under_bf16(tmp_path):
    data, critics, value, actors = build()
    full = fit(critics, value, actors, data, at_precision("bf16"), tmp_path / "a.pt",
               progress=False)
    reference = state_of(critics, value, actors["flow"].model, actors["gauss"].model)
    data, critics, value, actors = build()
    fit(critics, value, actors, data, at_precision("bf16"), tmp_path / "b.pt", progress=False,
        stop_after=5)
    data, critics, value, actors = build()
    resumed = fit(critics, value, actors, data, at_precision("bf16"), tmp_path / "b.pt",
                  progress=False)
    again = state_of(critics, value, actors["flow"].model, actors["gauss"].model)
    assert all(torch.equal(a, b) for a, b in zip(reference, again)) and exactly_equal(resumed, full)


def test_adv_scale_is_the_running_std_with_a_floor():
    assert offline_rl.adv_scale(4.0) == pytest.approx(2.0, rel=1e-12)
    assert offline_rl.adv_scale(0.0) == pytest.approx(1e-6)
    assert offline_rl.adv_scale(0.0, adv_norm=False) == 1.0
    for bad in (None, -1.0, math.nan):
        with pytest.raises(ValueError, match="adv_var"):
            offline_rl.adv_scale(bad)


def test_a_dataset_without_reward_gives_uniform_weights_not_nan(tmp_path):
    """No reward anywhere: Q-bar = V = 0 exactly (zero-initialised heads, zero targets), so the
    running variance of A is 0; A / adv_scale is 0 and every eq. 12 weight is 1."""
    eps = [episode(10, np.zeros(10), np.r_[np.zeros(9), 1.0], seed=i, task=f"t{i % 2}") for i in range(4)]
    data = ChunkDataset(eps, H, ["state"], {"t0": 0, "t1": 1}, drop_truncated=True)
    stats = {"mean": data.obs.mean(0), "std": data.obs.std(0)}
    critics, value = offline_rl.build_critics(OBS_DIM, 2, H, ACT_DIM, CFG, stats, seed=0)
    torch.manual_seed(0)
    actors = {"flow": offline_rl.Actor(FlowPolicy(OBS_DIM, 2, FLOW, hidden=16), 1.0, 5.0)}
    agent = offline_rl.NFIQL(critics, value, actors, CFG)
    hist = trainer.fit(agent, data, tmp_path / "r0.pt", progress=False)
    joint = [p == "joint" for p in hist["phase"]]  # warm-up rows log no actor loss (nan)
    assert agent.adv_var == 0.0 and any(joint) and np.isfinite(np.asarray(hist["flow/loss"])[joint]).all()
    target = offline_rl.load_nfiql(tmp_path / "r0.pt", *offline_rl.build_critics(
        OBS_DIM, 2, H, ACT_DIM, CFG, stats, seed=0), {})
    adv = offline_rl.dataset_advantages(target, value, data, np.arange(len(data)))
    a = torch.as_tensor(adv["adv"] / offline_rl.adv_scale(agent.adv_var, CFG.adv_norm))
    assert torch.equal(advantage_weights(a, 1.0, 5.0), torch.ones_like(a))
