# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: tags,-all
#     formats: ipynb,py:percent
#     notebook_metadata_filter: kernelspec,jupytext
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 04 · Solutions: HUBL reward relabeling
#
# Worked solutions to the exercises of notebook 04, each followed by the self-check the
# notebook runs. Run notebook 04 first with the same `RUN_DIR`, `SCALE` and `DATA_DIR`: this
# reads its datasets, its checkpoints and its summary (`results/hubl_summary.json`).
# Exercise 4.1 trains one more NF-IQL run, as long as one of notebook 04's (seconds at smoke),
# under the name notebook 04 would give it, so it is trained once. At smoke scale the numbers
# only exercise the method; read them at lite or above.

# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"
BENCHMARKS = ["metaworld", "robosuite"]
TORCH_THREADS = 2

# %% [markdown]
# ## The notebook's variables
#
# The exercises use what notebook 04 defines: the first dataset `first`, its training windows
# `d0` and episodes `eps0`, the critic's `gamma`, the main strength `alpha0`, section 2's
# window `w` of episode `n` with the made-up values `fake_v`, the episodes' `scores`, and the
# critic-quality numbers `quality` of every run. They are rebuilt here the way the notebook
# builds them; the per-run numbers come from its summary.

# %%
import numpy as np
import torch

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from romanflow_lite import hubl, il, offline_rl, series, trainer
from romanflow_lite.base.files import read_json
from romanflow_lite.config import ILConfig, NFIQLConfig
from romanflow_lite.nfiql import prefix_targets
from romanflow_lite.run_folder import RunFolder
from romanflow_lite.tools import report

folder = RunFolder("04", SCALE, SEED, RUN_DIR, DATA_DIR, BENCHMARKS, threads=TORCH_THREADS)
summary = read_json(folder.paths.results / folder.notebook.results_file("summary"))
first = folder.names[0]
rl_cfg = {first: folder.config(NFIQLConfig, first)}
il_cfg = {first: folder.config(ILConfig, first)}
gamma, alpha0 = rl_cfg[first].gamma, summary["main_alpha"][first]
assert alpha0 > 0, "notebook 04 ran without a positive HUBL alpha: these solutions need one"
data = folder.data(first, il_cfg[first].val_fraction, gamma=gamma, drop_truncated=True)
d0, eps0 = data.train, data.train_episodes
H = d0.H

# section 2's window: the first training window of a successful episode that contains the success
pos, _ = d0.positions(np.arange(len(d0)))
ends_inside = d0.dones[pos][:, :-1].any(axis=1)
succeeded0 = np.array([e.succeeded for e in eps0])[d0.episode[d0.starts]]
in_success = np.flatnonzero(ends_inside & succeeded0)
w = int(in_success[0]) if len(in_success) else 0
n = int(d0.episode[d0.starts[w]])
fake_v = np.linspace(0.2, 0.8, H)


def returns_by_hand(ep):  # eq. 18 (H1), backwards along the episode, as the notebook does
    G, out = 0.0, []
    for i in reversed(range(len(ep))):
        G = float(ep.rewards[i]) + gamma * (1 - float(ep.dones[i])) * G
        out.append(G)
    return out[::-1]


scores = [sum(G) / len(G) for G in map(returns_by_hand, eps0)]  # eq. 19 (H2)


def alphas_for(name):
    return summary["alphas"][name]


quality = {(first, a, s): summary["critic_quality"][f"{first}/a{a:g}/s{s}"]
           for a in alphas_for(first) for s in folder.seeds(first)}
print(f"{first}: {len(eps0)} training episodes ({sum(e.succeeded for e in eps0)} successful), {len(d0)} "
      f"windows, H = {H}, gamma {gamma}, main alpha {alpha0}; alphas of the run {alphas_for(first)}")

# %% [markdown]
# ## Exercise 4.1
#
# **(a)** At $\lambda = 1$ the relabeled reward is $\tilde r_t = r_t + \gamma_t G_{t+1} = G_t$
# (eq. 18 read backwards) and the discount $\tilde\gamma_t = 0$. In the prefix target every
# term after the first carries a factor $\tilde\gamma_t = 0$, so $\tilde y_{t,k} = \tilde r_t =
# G_t$ for every prefix $k$ and $V$ drops out. The best trajectory's rank is 1, so at
# $\alpha = 1$ its $\lambda$ is 1: below, its first window with two unrelated made-up $V$.

# %%
best = int(np.argmax(scores))
w_best = int(np.flatnonzero((d0.episode[d0.starts] == best) & (d0.t[d0.starts] == 0))[0])
b_best = d0.batch([w_best])
lam_best = 1.0 * b_best["hubl_rank"].double()
r_1, g_1 = hubl.relabel(b_best["rewards"].double(), b_best["dones"].double(), b_best["mc_return_next"].double(),
                        lam_best, gamma)
made_up = [torch.zeros(1, H, dtype=torch.float64), torch.linspace(-3, 5, H, dtype=torch.float64)[None]]
targets_1 = [hubl.hubl_prefix_targets(r_1, g_1, v)[0].numpy() for v in made_up]
G_best = float(b_best["returns"][0, 0])
print(f"best episode {best}: lambda {float(lam_best[0, 0])}, G_t {G_best:.5f}")
for v, y in zip(made_up, targets_1):
    print(f"  V = {np.round(v[0].numpy(), 2)}: prefix targets {np.round(y, 5)}")
assert float(lam_best[0, 0]) == 1.0
assert all(np.allclose(y, G_best, atol=1e-6) for y in targets_1)

# %% [markdown]
# **(b)** Every failed episode scores 0 and they all tie, so each one's rank counts all of
# them: at $\alpha = 1$, $\lambda$ is the share of failed training episodes.

# %%
failed = [i for i, e in enumerate(eps0) if not e.succeeded]
answer_4_1 = sum(1 for s in scores if s <= scores[failed[0]]) / len(scores)
print(f"{len(failed)} of {len(eps0)} training episodes failed: lambda {answer_4_1:.4f} at alpha 1")

# %%
# Exercise 4.1: the self-check of the notebook
if answer_4_1 is not None:  # self-check
    failed_4 = [i for i, e in enumerate(eps0) if not e.succeeded]
    assert failed_4, f"{first} has no failed training episode at this scale"
    expected = hubl.rank_lambdas(np.array(scores), 1.0)[failed_4]
    assert np.allclose(answer_4_1, expected, atol=1e-6), "not the rank of a failed episode (ties count)"
    print("4.1: correct")

# %% [markdown]
# **(c)** The run with $\alpha = 1$: the same settings and seed as notebook 04's runs, saved
# under the name notebook 04 gives it (so `ALPHAS = [0, 1.0]` there reuses it, and a finished
# run here is loaded, not retrained). With $\lambda$ up to 1 the best trajectories' targets
# are their returns, spread from 0 (failures, $\lambda$ small but the return 0) to the top
# returns, instead of values smoothed by the critic: the critic learns larger differences
# between chunks, so std(A) grows. The weights $\exp(\beta A / \text{std}(A))$ are taken on
# the normalised advantage (`adv_norm`), so the scale of A cancels out of them: the ESS moves
# only with the *shape* of the normalised advantages, and stays where it was unless a few
# chunks break away from the rest. At smoke scale (a few dozen steps) the numbers below are
# noise. The committed lite reference has $\alpha$ = 0, the record's and 0.5 (printed last):
# that is the trend a lite run with $\alpha = 1$ extends.

# %%
seed = folder.seeds(first)[0]
cfg_1 = folder.config(NFIQLConfig, first, hubl_alpha=1.0)
il_ckpt = folder.upstream(series.IL_FLOW, first, seed)
critics, value = offline_rl.build_critics(data.obs_dim, data.n_tasks, folder.record(first).chunk,
                                          folder.record(first).action_dim, cfg_1, data.stats, seed=seed)
flow = il.load_policy("flow", data, folder.flow_config(first), il_cfg[first], il_ckpt)
agent = offline_rl.NFIQL(critics, value, {"flow": offline_rl.Actor(flow, cfg_1.beta, cfg_1.clip)}, cfg_1)
h_1 = trainer.fit(agent, d0, folder.checkpoint(series.NFIQL_HUBL, first, seed, tag="_a1"), seed=seed,
                  desc=f"NF-IQL {first} alpha 1 s{seed}", inputs=folder.inputs(first, il_flow=il_ckpt))
by_alpha = {a: (summary["train"][f"{first}/a{a:g}/s{seed}"]["adv_std"], summary["train"][f"{first}/a{a:g}/s{seed}"]["flow/ess"])
            for a in alphas_for(first)}
by_alpha[1.0] = (h_1["adv_std"][-1], h_1["flow/ess"][-1])
for a, (adv_std, ess) in sorted(by_alpha.items()):
    print(f"alpha {a:g}: std(A) {adv_std:.5f}, ESS/n {ess:.3f} (last logged values, seed {seed})")
reference = read_json(report.REFERENCE_ROOT / "lite" / folder.record(first).name / "results" / "hubl_summary.json")
ref_dataset = next(iter(reference["alphas"]))  # the reference's first dataset (robosuite: per task)
for a in reference["alphas"][ref_dataset]:
    runs_a = [v for k, v in reference["train"].items() if k.startswith(f"{ref_dataset}/a{a:g}/s")]
    print(f"lite reference, {ref_dataset}, alpha {a:g}: std(A) {np.mean([r['adv_std'] for r in runs_a]):.4f}, "
          f"ESS/n {np.mean([r['flow/ess'] for r in runs_a]):.3f} (mean over {len(runs_a)} seed(s))")

# %% [markdown]
# ## Exercise 4.2
#
# **(a)** Failed episodes score 0, so $\lambda = 0$: their targets are eq. 8's exactly, the
# critic's bootstrap with nothing of the (zero) observed return blended in. **(b)** Section
# 2's window with $\lambda_n = \alpha\, s_n / \max_m s_m$, by the notebook's loop over steps.
# **(c)** The score makes $\lambda$ depend on the returns' scale and on the single best
# episode (one unusually fast success lowers everybody's $\lambda$); the rank depends only on
# the order of the scores.

# %%
lam_score = alpha0 * scores[n] / max(scores)
ep, G_n, T, t = eps0[n], returns_by_hand(eps0[n]), len(eps0[n]), int(d0.t[d0.starts[w]])
prefix = []
for k in range(H):
    total, carry, i = 0.0, 1.0, t
    while i <= t + k and i < T:
        g_i = gamma * (1 - float(ep.dones[i]))
        G_next = G_n[i + 1] if i + 1 < T else 0.0
        total += carry * (float(ep.rewards[i]) + g_i * lam_score * G_next)  # eq. 21's reward
        carry *= g_i * (1 - lam_score)                                      # and discount
        i += 1
    prefix.append(total + carry * fake_v[k])
answer_4_2 = np.array(prefix)
rank_lam = alpha0 * sum(1 for s in scores if s <= scores[n]) / len(scores)
print(f"episode {n}: lambda by score {lam_score:.4f} (by rank {rank_lam:.4f}); targets {np.round(answer_4_2, 5)}")

# %%
# Exercise 4.2: the self-check of the notebook
if answer_4_2 is not None:  # self-check
    b_4 = d0.batch([w])
    r_4, g_4 = hubl.relabel(b_4["rewards"].double(), b_4["dones"].double(), b_4["mc_return_next"].double(),
                            alpha0 * scores[n] / max(scores), gamma)
    expected = hubl.hubl_prefix_targets(r_4, g_4, torch.tensor(fake_v[None]))[0].numpy()
    assert np.allclose(answer_4_2, expected, atol=1e-6), "not the prefix targets of the score-based lambda"
    print("4.2: correct")

# %% [markdown]
# ## Exercise 4.3
#
# On a training window HUBL's target is, in part ($\lambda$), the window's own return $G$: the
# critic regresses on the very number the correlation is taken with, so $\bar Q$ follows $G$
# more closely there whether or not it ranks chunks better. A validation window's return
# never entered a target (the ranks and returns are of the training episodes), so its
# correlation measures what the critic learned to generalise. A gap that grows with $\alpha$
# is the part by construction; the committed lite reference's gaps are printed last.

# %%
answer_4_3 = {}
for a in alphas_for(first):
    per_seed = [quality[(first, a, s)]["train"]["rank_corr_q_return"] - quality[(first, a, s)]["val"]["rank_corr_q_return"]
                for s in folder.seeds(first)]
    answer_4_3[a] = float(np.mean(per_seed))
    print(f"alpha {a:g}: training minus validation rank correlation {answer_4_3[a]:+.4f}")
for a in reference["alphas"][ref_dataset]:
    q_a = [v for k, v in reference["critic_quality"].items() if k.startswith(f"{ref_dataset}/a{a:g}/s")]
    gap = np.mean([q["train"]["rank_corr_q_return"] - q["val"]["rank_corr_q_return"] for q in q_a])
    print(f"lite reference, {ref_dataset}, alpha {a:g}: training minus validation {gap:+.4f} ({len(q_a)} seed(s))")

# %%
# Exercise 4.3: the self-check of the notebook
if answer_4_3 is not None:  # self-check
    expected = {a: np.mean([quality[(first, a, s)]["train"]["rank_corr_q_return"]
                            - quality[(first, a, s)]["val"]["rank_corr_q_return"] for s in folder.seeds(first)])
                for a in alphas_for(first)}
    assert set(answer_4_3) == set(expected), f"one entry per alpha of this run: {sorted(expected)}"
    assert all(np.isclose(answer_4_3[a], expected[a], atol=1e-6, equal_nan=True) for a in expected), \
        "not the training minus the validation correlation"
    print("4.3: correct")

# %% [markdown]
# ## Exercise 4.4
#
# **(a)** A window of $H$ steps starting in the last $H - 1$ steps of an episode cut by the
# time limit runs past its end without a terminal: those are the windows dropped, $H - 1$
# per such episode. **(b)** At such an episode's last step the stored return after it is 0 and
# the step is no terminal ($\gamma_t = \gamma$), so eq. 21 gives $\tilde r = r + \gamma\lambda
# \cdot 0 = 0$ and $\tilde\gamma = \gamma(1-\lambda)$: HUBL's one-step target is
# $\gamma(1-\lambda)V(c_T)$ against eq. 8's $\gamma V(c_T)$, a factor $1 - \lambda$ with the
# failures' $\lambda$. The time limit ended the recording, not the task: the state at $c_T$
# may still lead to a success, yet HUBL blends in a return of 0 as if nothing could follow.
# It pulls the last targets of every cut episode towards 0. Below, the count, and the factor
# measured on the targets with the $\alpha = 0$ run's $V$ (notebook 03's checkpoint).

# %%
kept = folder.data(first, il_cfg[first].val_fraction, gamma=gamma, drop_truncated=False).train
cut = [i for i, e in enumerate(eps0) if not e.succeeded and not e.dones[-1]]
critics_0, value_0 = offline_rl.build_critics(data.obs_dim, data.n_tasks, folder.record(first).chunk,
                                              folder.record(first).action_dim, rl_cfg[first], data.stats, seed=seed)
flow_0 = il.load_policy("flow", data, folder.flow_config(first), il_cfg[first], il_ckpt)
offline_rl.load_nfiql(folder.upstream(series.NFIQL, first, seed), critics_0, value_0, {"flow": flow_0})
last = int(np.flatnonzero((kept.episode[kept.starts] == cut[0]) & (kept.t[kept.starts] == len(eps0[cut[0]]) - 1))[0])
b_last = kept.batch([last])
with torch.no_grad():
    v_next = offline_rl.next_values(value_0, b_last).double()
r, d = b_last["rewards"].double(), b_last["dones"].double()
y_raw = prefix_targets(r, d, v_next, gamma)[0, 0].item()
r_h, g_h = hubl.relabel(r, d, b_last["mc_return_next"].double(), alpha0 * b_last["hubl_rank"].double(), gamma)
y_hubl = hubl.hubl_prefix_targets(r_h, g_h, v_next)[0, 0].item()
answer_4_4 = (len(kept) - len(d0), y_hubl / y_raw)
print(f"{len(cut)} failed training episode(s) cut by the time limit, H - 1 = {H - 1}: "
      f"{answer_4_4[0]} windows added; last step of episode {cut[0]}: eq. 8's target {y_raw:.6f}, "
      f"HUBL's {y_hubl:.6f}, factor {answer_4_4[1]:.4f}")

# %%
# Exercise 4.4: the self-check of the notebook
if answer_4_4 is not None:  # self-check
    kept_4 = folder.data(first, il_cfg[first].val_fraction, gamma=gamma, drop_truncated=False).train
    cut_4 = [i for i, e in enumerate(eps0) if not e.succeeded and not e.dones[-1]]
    assert cut_4, f"{first} has no failed training episode cut by the time limit at this scale"
    expected = (len(kept_4) - len(d0), 1 - hubl.rank_lambdas(np.array(scores), alpha0)[cut_4[0]])
    assert answer_4_4[0] == expected[0], "count the windows of both datasets"
    assert abs(answer_4_4[1] - expected[1]) < 1e-6, "not the factor gamma~ / gamma of a failed episode"
    print("4.4: correct")
