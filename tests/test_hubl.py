"""HUBL relabeling (hubl.py): hand-worked episodes, its limits (alpha 0: eq. 8; lambda 1: the MC
return), the chunk dataset's G_{t+1} and rank against loops over the raw episodes, NF-IQL
with hubl_alpha > 0 (targets, resume, settings), and the critic-quality statistics."""
import numpy as np
import pytest
import torch

from romanflow_lite import offline_rl, trainer
from romanflow_lite.config import NFIQLConfig
from romanflow_lite.chunks import ChunkDataset
from romanflow_lite.hubl import (critic_quality, hubl_prefix_targets, mc_returns, next_returns,
                                 rank_lambdas, relabel, step_fields, trajectory_scores)
from romanflow_lite.nfiql import prefix_targets
from romanflow_lite.policy import GaussianBC
from romanflow_lite.sim.benchmarks import METAWORLD, ROBOSUITE
from romanflow_lite.base.files import load_checkpoint

from conftest import make_episode

OBS_DIM, ACT_DIM, H = 3, 2, 3

# (rewards, dones): a success, a failure, a time-limit end after rewards (hubl.py is not tied to
# the 0/1 contract), and a second failure whose score ties the first
HAND = [([0, 0, 0, 1], [0, 0, 0, 1]), ([0, 0, 0], [0, 0, 0]), ([0.5, 0, 1], [0, 0, 0]),
        ([0, 0, 0, 0, 0], [0, 0, 0, 0, 0])]


def hand_returns(gamma=0.5):
    return [mc_returns(np.array(r, np.float32), np.array(d, np.uint8), gamma) for r, d in HAND]


def test_hand_worked_returns_scores_and_lambdas():
    G = hand_returns()
    np.testing.assert_allclose(G[0], [0.125, 0.25, 0.5, 1.0])
    np.testing.assert_allclose(G[1], [0, 0, 0])
    # time-limit end: only the rewards seen count, nothing after the last step (G_T = 0)
    np.testing.assert_allclose(G[2], [0.5 + 0.5 * 0 + 0.25 * 1, 0 + 0.5 * 1, 1])
    np.testing.assert_allclose(next_returns(G[0]), [0.25, 0.5, 1.0, 0.0])
    s = trajectory_scores(G)
    np.testing.assert_allclose(s, [1.875 / 4, 0, 2.25 / 3, 0])
    # ranks #{s_m <= s_n}: the two failures tie at 2 of 4, the success is 3rd, C is 4th
    np.testing.assert_allclose(rank_lambdas(s, 0.2), [0.15, 0.1, 0.2, 0.1])


def test_hand_worked_relabel():
    G = hand_returns()
    r, d = (np.array(x, np.float32) for x in HAND[0])
    r_new, g_new = relabel(r, d, next_returns(G[0]), 0.15, 0.5)
    # r + 0.5 (1 - d) 0.15 G_{t+1}; at the terminal gamma_t = 0: reward kept, discount 0
    np.testing.assert_allclose(r_new, [0.075 * 0.25, 0.075 * 0.5, 0.075 * 1.0, 1.0])
    np.testing.assert_allclose(g_new, [0.425, 0.425, 0.425, 0.0])
    r, d = (np.array(x, np.float32) for x in HAND[2])
    r_new, g_new = relabel(r, d, next_returns(G[2]), 0.2, 0.5)
    # time-limit end: the last step has G_{t+1} = 0, so its reward stays and its bootstrap shrinks
    np.testing.assert_allclose(r_new, [0.5 + 0.1 * 0.5, 0.1 * 1.0, 1.0])
    np.testing.assert_allclose(g_new, [0.4, 0.4, 0.4])


def loop_rank(scores, alpha):
    return [alpha * sum(1 for m in scores if m <= n) / len(scores) for n in scores]


@pytest.mark.parametrize("alpha", [0.0, 0.15, 1.0])
def test_rank_lambdas_match_a_loop_and_lie_in_0_alpha(alpha):
    rng = np.random.default_rng(1)
    scores = np.concatenate([rng.normal(size=20), np.zeros(7), np.full(3, 0.5)])  # with ties
    perm = rng.permutation(scores)
    lam = rank_lambdas(perm, alpha)
    np.testing.assert_allclose(lam, loop_rank(perm, alpha), atol=1e-15)
    if alpha > 0:
        assert (lam > 0).all() and (lam <= alpha).all() and lam.max() == alpha
    else:
        assert (lam == 0).all()


def test_rank_lambdas_and_scores_reject_bad_input():
    with pytest.raises(ValueError, match="alpha must lie in"):
        rank_lambdas([0.0, 1.0], 1.5)
    with pytest.raises(ValueError, match=r"scores must be a non-empty \(N,\) array, got shape \(0,\)"):
        rank_lambdas([], 0.1)
    with pytest.raises(ValueError, match="trajectory 1 has returns of shape"):
        trajectory_scores([np.zeros(3), np.zeros((2, 2))])
    with pytest.raises(ValueError, match="share one"):
        relabel(np.zeros(3), np.zeros(3), np.zeros(4), 0.1, 0.9)
    with pytest.raises(ValueError, match=r"\(B, H\)"):
        hubl_prefix_targets(torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(3))


def loop_hubl_targets(rewards, discounts, next_values):
    """y_k = sum_{j<=k} (prod_{i<j} g_i) r_j + (prod_{i<=k} g_i) V_k, with explicit loops."""
    B, H = rewards.shape
    out = np.zeros((B, H))
    for b in range(B):
        for k in range(H):
            total, carry = 0.0, 1.0
            for j in range(k + 1):
                total += carry * rewards[b, j]
                carry *= discounts[b, j]
            out[b, k] = total + carry * next_values[b, k]
    return out


def random_batch(seed=0, B=6, H=5):
    gen = torch.Generator().manual_seed(seed)
    r = (torch.rand(B, H, generator=gen, dtype=torch.float64) < 0.3).double()
    d = (torch.rand(B, H, generator=gen, dtype=torch.float64) < 0.2).double()
    d = torch.cummax(d, dim=1).values  # padding after a terminal repeats done, as in D_H
    v = torch.randn(B, H, generator=gen, dtype=torch.float64)
    G_next = torch.rand(B, H, generator=gen, dtype=torch.float64)
    lam = torch.rand(B, 1, generator=gen, dtype=torch.float64)
    return r, d, v, G_next, lam


def test_hubl_prefix_targets_match_a_loop():
    r, d, v, G_next, lam = random_batch()
    r_new, g_new = relabel(r, d, G_next, lam, 0.9)
    got = hubl_prefix_targets(r_new, g_new, v)
    np.testing.assert_allclose(got.numpy(), loop_hubl_targets(r_new.numpy(), g_new.numpy(), v.numpy()),
                               atol=1e-12)


def test_alpha_zero_gives_the_eq7_targets():
    r, d, v, G_next, _ = random_batch(seed=3)
    r_new, g_new = relabel(r, d, G_next, 0.0, 0.95)
    assert torch.equal(r_new, r)
    np.testing.assert_allclose(hubl_prefix_targets(r_new, g_new, v).numpy(),
                               prefix_targets(r, d, v, 0.95).numpy(), atol=1e-12)


def hand_episodes():
    """The HAND episodes as chunk-dataset episodes (random obs and actions)."""
    return [make_episode(np.random.default_rng(i), len(r), OBS_DIM, ACT_DIM, task="t0", seed=i,
                         rewards=r, dones=d) for i, (r, d) in enumerate(HAND)]


def test_lambda_one_gives_the_mc_return_for_every_prefix():
    """lambda 1: gamma~ = 0 everywhere, so y_k = r~_0 = r_0 + gamma_0 G_{t+1} = G_t, whatever V."""
    gamma = 0.9
    ds = ChunkDataset(hand_episodes(), H, ["state"], {"t0": 0}, gamma=gamma)
    batch = ds.batch(np.arange(len(ds)))
    r_new, g_new = relabel(batch["rewards"], batch["dones"], batch["mc_return_next"], 1.0, gamma)
    y = hubl_prefix_targets(r_new, g_new, torch.randn(len(ds), H) * 100)
    np.testing.assert_allclose(y.numpy(), batch["returns"][:, :1].expand(-1, H).numpy(), atol=1e-6)


def brute_force_hubl(episodes, H, gamma):
    """Per window and position, from the raw episodes with loops: G_{t+j+1} (0 on padding and
    after the last step) and the episode's rank #{s_m <= s_n} / N."""
    G = []
    for ep in episodes:
        g, row = 0.0, []
        for t in reversed(range(len(ep))):
            g = float(ep.rewards[t]) + gamma * (1 - float(ep.dones[t])) * g
            row.append(g)
        G.append(row[::-1])
    scores = [sum(g) / len(g) for g in G]
    rank = loop_rank(scores, 1.0)
    rows = []
    for n, ep in enumerate(episodes):
        T = len(ep)
        for t in range(T):
            valid = [t + j < T and not any(ep.dones[t:t + j]) for j in range(H)]
            g_next = [(G[n][t + j + 1] if t + j + 1 < T else 0.0) if valid[j] else 0.0 for j in range(H)]
            rows.append((g_next, [rank[n]] * H))
    return rows


def test_step_fields_by_hand_are_what_the_chunk_dataset_carries():
    """hubl.step_fields on the HAND episodes (gamma 0.5), worked out by hand, and the chunk
    dataset's per-step arrays are exactly its output (ChunkDataset computes none itself)."""
    fields = step_fields([r for r, _ in HAND], [d for _, d in HAND], 0.5)
    np.testing.assert_allclose(fields["returns"], [0.125, 0.25, 0.5, 1.0, 0, 0, 0, 0.75, 0.5, 1.0,
                                                   0, 0, 0, 0, 0])
    np.testing.assert_allclose(fields["mc_return_next"], [0.25, 0.5, 1.0, 0.0, 0, 0, 0, 0.5, 1.0, 0.0,
                                                          0, 0, 0, 0, 0])
    # scores 15/32, 0, 3/4, 0: ranks #{s_m <= s_n} / 4 = 3/4, 2/4 (a tie), 1, 2/4, per step
    np.testing.assert_allclose(fields["hubl_rank"], [0.75] * 4 + [0.5] * 3 + [1.0] * 3 + [0.5] * 5)
    episodes = hand_episodes()
    ds = ChunkDataset(episodes, H, ["state"], {"t0": 0}, gamma=0.5)
    from_episodes = step_fields([ep.rewards for ep in episodes], [ep.dones for ep in episodes], 0.5)
    for key, want in from_episodes.items():
        got = getattr(ds, key)
        assert got.dtype == want.dtype == np.float32 and np.array_equal(got, want), key
        np.testing.assert_allclose(got, fields[key])
    with pytest.raises(ValueError, match="2 reward arrays but 1 done arrays"):
        step_fields([[0.0], [1.0]], [[0]], 0.5)


@pytest.mark.parametrize("H_", [1, 3, 6])
def test_dataset_returns_and_ranks_match_a_loop_over_the_episodes(H_):
    rng = np.random.default_rng(H_)
    episodes = hand_episodes() + [
        make_episode(rng, T, OBS_DIM, ACT_DIM, task="t0", success_at=s)
        for T, s in [(9, 8), (6, None), (11, 3), (9, 8)]]  # (9, 8) twice: a tie among successes
    # a terminal with steps after it (robomimic files can mark done early)
    episodes.append(make_episode(rng, 7, OBS_DIM, ACT_DIM, task="t0", rewards=[0, 1, 0, 0, 0, 1, 0],
                                 dones=[0, 1, 0, 0, 0, 1, 0]))
    ds = ChunkDataset(episodes, H_, ["state"], {"t0": 0}, gamma=0.9)
    want = brute_force_hubl(episodes, H_, 0.9)
    got = ds.window(np.arange(len(ds)))
    assert len(ds) == len(want)
    np.testing.assert_allclose(got["mc_return_next"], [w[0] for w in want], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(got["hubl_rank"], [w[1] for w in want], rtol=1e-6)
    assert got["mc_return_next"].dtype == got["hubl_rank"].dtype == np.float32


def test_relabeled_targets_on_windows_match_a_walk_along_the_episode():
    """D_H padding + relabel + hubl_prefix_targets against walking the raw episode: the window
    that runs past a success keeps the success's relabeled value (an absorbing state)."""
    gamma, alpha = 0.9, 0.6
    episodes = hand_episodes()
    ds = ChunkDataset(episodes, H, ["state"], {"t0": 0}, gamma=gamma, drop_truncated=True)
    G = [mc_returns(ep.rewards, ep.dones, gamma) for ep in episodes]
    lam = rank_lambdas(trajectory_scores(G), alpha)
    v_of = lambda n, i: 0.1 * (i + 1) + n  # V(c_i) of episode n: made up
    for w in range(len(ds)):
        b = ds.batch([w])
        n, t = int(b["episode"][0]), int(b["t"][0])
        ep, T = episodes[n], len(episodes[n])
        next_v = torch.tensor([[v_of(n, min(t + j + 1, T)) for j in range(H)]], dtype=torch.float64)
        r_new, g_new = relabel(b["rewards"].double(), b["dones"].double(),
                               b["mc_return_next"].double(), alpha * b["hubl_rank"].double(), gamma)
        got = hubl_prefix_targets(r_new, g_new, next_v)[0]
        for k in range(H):
            total, carry, i = 0.0, 1.0, t
            while i <= t + k and i < T:
                g_t = gamma * (1 - float(ep.dones[i]))
                G_next = float(G[n][i + 1]) if i + 1 < T else 0.0
                total += carry * (float(ep.rewards[i]) + g_t * lam[n] * G_next)
                carry *= g_t * (1 - lam[n])
                i += 1
            total += carry * v_of(n, i)  # carry is 0 past a terminal
            assert got[k].item() == pytest.approx(total), (n, t, k)


def test_benchmark_records_set_hubl_alpha():
    assert METAWORLD.config(NFIQLConfig, "lite").hubl_alpha == 0.0
    assert ROBOSUITE.config(NFIQLConfig, "lite").hubl_alpha == 0.15
    assert NFIQLConfig().hubl_alpha == 0.0


# ----------------------------------------------------------------------------- NF-IQL with HUBL

CFG = NFIQLConfig.at("smoke", warmup_steps=3, steps=4, batch_size=8, log_every=2, ckpt_every=3,
                     critic_width=16, critic_heads=2, value_hidden=16, actor_warmup=2, gamma=0.9,
                     hubl_alpha=0.5)


def toy_data(gamma=0.9):
    """Six 8-step episodes over two tasks; three succeed, at different steps (distinct ranks)."""
    eps = [make_episode(np.random.default_rng(i), 8, OBS_DIM, ACT_DIM, task=f"t{i % 2}", seed=i,
                        success_at=None if i % 2 else 7 - i // 2) for i in range(6)]
    return ChunkDataset(eps, H, ["state"], {"t0": 0, "t1": 1}, gamma=gamma)


def build(cfg=CFG, gamma=0.9):
    data = toy_data(gamma)
    stats = {"mean": data.obs.mean(0), "std": data.obs.std(0)}
    critics, value = offline_rl.build_critics(OBS_DIM, 2, H, ACT_DIM, cfg, stats, seed=0)
    torch.manual_seed(0)
    actors = {"gauss": offline_rl.Actor(GaussianBC(OBS_DIM, 2, H, ACT_DIM, 2, 8, 16), 1.0, 5.0)}
    return data, offline_rl.NFIQL(critics, value, actors, cfg)


def weights(agent):
    return [t.detach().clone() for m in (agent.critics, agent.value, agent.actors["gauss"].model)
            for t in m.state_dict().values()]


def test_nfiql_regresses_on_the_relabeled_targets():
    data, agent = build()
    batch = data.batch(np.arange(len(data)))
    with torch.no_grad():
        v_next = offline_rl.next_values(agent.value, batch)
    r_new, g_new = relabel(batch["rewards"], batch["dones"], batch["mc_return_next"],
                           0.5 * batch["hubl_rank"], 0.9)
    y = agent.hubl_targets(batch)
    torch.testing.assert_close(y, hubl_prefix_targets(r_new, g_new, v_next))
    assert not torch.allclose(y, prefix_targets(batch["rewards"], batch["dones"], v_next, 0.9))


def test_nfiql_refuses_windows_with_another_gamma_or_no_hubl_keys():
    data, agent = build(gamma=0.99)  # the data's returns at 0.99, the critic's gamma 0.9
    with pytest.raises(ValueError, match=r"NFIQLConfig.gamma 0.9; build the ChunkDataset with gamma=0.9"):
        agent.update(data.batch(np.arange(len(data))), 0, torch.Generator())
    batch = {k: v for k, v in data.batch(np.arange(4)).items() if k != "hubl_rank"}
    with pytest.raises(KeyError, match=r"needs the batch keys \['hubl_rank'\]"):
        agent.critic_step(batch, 0)


def test_hubl_run_resumes_to_the_uninterrupted_run(tmp_path):
    data, agent = build()
    full = trainer.fit(agent, data, tmp_path / "a.pt", progress=False)
    reference = weights(agent)
    data, agent = build()
    trainer.fit(agent, data, tmp_path / "b.pt", progress=False, stop_after=4)
    data, agent = build()
    resumed = trainer.fit(agent, data, tmp_path / "b.pt", progress=False)
    assert all(torch.equal(a, b) for a, b in zip(reference, weights(agent)))
    assert np.array_equal(full["q_loss"], resumed["q_loss"])


def test_hubl_alpha_is_always_a_setting(tmp_path):
    """alpha is recorded like every other setting, 0 included: a HUBL run refuses to resume a
    run without HUBL and vice versa."""
    off = NFIQLConfig.at("smoke", **{**CFG.to_dict(), "hubl_alpha": 0.0})
    _, agent = build(off)
    assert agent.settings()["hubl_alpha"] == 0.0
    assert build()[1].settings()["hubl_alpha"] == 0.5
    data, agent = build(off)
    trainer.fit(agent, data, tmp_path / "off.pt", progress=False, stop_after=2)
    assert load_checkpoint(tmp_path / "off.pt")["settings"]["hubl_alpha"] == 0.0
    data, agent = build(off)
    trainer.fit(agent, data, tmp_path / "off.pt", progress=False)  # resumes
    data, agent = build()
    with pytest.raises(ValueError, match=r"cannot resume.*hubl_alpha: checkpoint 0.0, now 0.5"):
        trainer.fit(agent, data, tmp_path / "off.pt", progress=False)
    data, agent = build()
    trainer.fit(agent, data, tmp_path / "on.pt", progress=False, stop_after=2)
    data, agent = build(off)
    with pytest.raises(ValueError, match=r"cannot resume.*hubl_alpha: checkpoint 0.5, now 0.0"):
        trainer.fit(agent, data, tmp_path / "on.pt", progress=False)


# ----------------------------------------------------------------------------- critic quality

def test_critic_quality_on_a_hand_worked_sample():
    q = np.array([1.0, 2.0, 3.0, 4.0])
    v = np.array([2.0, 2.0, 2.0, 2.0])                 # A = -1, 0, 1, 2: std sqrt(1.25)
    G = np.array([0.0, 0.0, 0.5, 1.0])
    ops = np.array(["gauss", "gauss", "clean", "clean"])
    ok = np.array([False, False, True, True])
    out = critic_quality(q, v, G, ops, ok, beta=1.0, clip=np.exp(1.5), adv_scale=1.0)
    assert out["corr_q_return"] == pytest.approx(np.corrcoef(q, G)[0, 1])
    # Spearman with the tie in G at its mean rank 1.5: ranks (1, 2, 3, 4) against (1.5, 1.5, 3, 4)
    assert out["rank_corr_q_return"] == pytest.approx(np.corrcoef([1, 2, 3, 4], [1.5, 1.5, 3, 4])[0, 1])
    assert out["adv_std"] == pytest.approx(np.sqrt(1.25))
    assert out["fraction_positive"] == 0.5
    assert out["reference_gap"] == pytest.approx(1.5 - (-0.5)) == out["success_gap"]
    w = np.array([np.exp(-1), 1.0, np.exp(1), np.exp(1.5)])  # the last at the clip
    assert out["fraction_clipped"] == 0.25
    assert out["ess_fraction"] == pytest.approx(w.sum() ** 2 / (w ** 2).sum() / 4)
    assert out["operators"]["clean"]["mass_share"] == pytest.approx(w[2:].sum() / w.sum())
    assert out["operators"]["gauss"]["mean_weight"] == pytest.approx(w[:2].mean())
    assert out["operators"]["clean"]["mean_adv"] == pytest.approx(1.5)
    assert sum(o["mass_share"] for o in out["operators"].values()) == pytest.approx(1.0)


def test_critic_quality_scale_and_undefined_cases():
    rng = np.random.default_rng(0)
    q, v = rng.normal(size=50), rng.normal(size=50)
    ops, ok = np.array(["clean"] * 50), np.zeros(50, bool)
    out = critic_quality(q, v, np.zeros(50), ops, ok, beta=0.5, clip=5.0)
    # G constant: no ranking to measure; one operator and no success: the gaps are undefined
    assert np.isnan(out["corr_q_return"]) and np.isnan(out["rank_corr_q_return"])
    assert np.isnan(out["reference_gap"]) and np.isnan(out["success_gap"])
    # adv_scale None: A is divided by its own std, so the mean A/s has unit std
    a = (q - v) / np.std(q - v)
    assert out["operators"]["clean"]["mean_adv"] == pytest.approx(a.mean())
    with pytest.raises(ValueError, match="operator must have q_bar's shape"):
        critic_quality(q, v, np.zeros(50), ops[:3], ok, 0.5, 5.0)
    with pytest.raises(ValueError, match="non-finite"):
        critic_quality(np.r_[q[:-1], np.nan], v, np.zeros(50), ops, ok, 0.5, 5.0)
