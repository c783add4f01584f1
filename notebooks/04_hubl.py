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
# # 04 · HUBL reward relabeling
#
# **Prerequisites:** notebook 03 (NF-IQL: the prefix TD targets, the critics, the advantage
# and its weights), discounted returns; the run folder of notebooks 00-02 (this notebook
# starts from notebook 02's IL flow and reuses notebook 03's runs where they exist).
#
# **Time:** smoke under 1 min, lite about 191 min, reference mode not measured yet on the 2-core CPU
#
# **Reference mode** (`REFERENCE = True`, or `pipeline --reference`): the notebook reads the
# committed reference's shipped IL and NF-IQL models (`data/reference/`) and trains one NF-IQL run
# of its own, the one of alpha 0 and the main alpha that notebook 03's is not (MetaWorld: the main
# alpha 0.2; robosuite, whose 03 run has its main alpha: alpha 0), since the 04 models are not
# shipped (the reference folder keeps to 40 MB); it replays the first tenth of each evaluation's
# episodes at stage seed 0 and says how many outcomes equal the reference's evaluation log.
#
# Notebook 03's critics learn from **bootstrapped** targets: the value of a chunk is its reward
# plus the discounted value the critic itself predicts for the next context. With the data's
# reward (1 at a success, 0 everywhere else) and $\gamma \approx 0.995$, that is a weak signal.
# RoMAN-Flow's appendix on reward relabeling blends part of the **observed return** into the
# target, more for the better trajectories of the dataset (HUBL, "heuristic blending"). This
# notebook shows what that does to the targets, to the critic's ranking of chunks and to the
# post-trained policy, in an ablation over the blending strength $\alpha$.
#
# **Why bootstrapped targets are biased here.** A target $y = r + \gamma V(c')$ knows about the
# success only through $V(c')$. Far from a success every reward is 0, so what $V$ says there
# is whatever the critic has propagated back so far: one chunk of $H$ steps per round of
# "Q fits the target, V fits Q, the target critics follow", each round about $1/\text{polyak}$
# updates long. Until then the targets are pulled towards the initial value (0 here). A small
# critic adds a second bias: it cannot tell apart every pair of nearby contexts, so the value it
# gives a context of a failed episode and a similar one of a successful episode are smoothed
# towards each other, and the bootstrap copies that error into the next target (the critic
# regresses on its own estimate). The Monte Carlo return $G_t$ has neither bias, it is what the
# episode actually achieved, but it values the operator who played the data, not a better
# policy, and is noisy. HUBL mixes the two.
#
# **What you will learn**
#
# - the Monte Carlo return, the trajectory score and its rank, and how the rank sets how much
#   of each trajectory's target comes from its observed return;
# - that HUBL is only a relabeling: a new reward and a shorter discount, fed to the same
#   prefix targets of eq. 8, so the critic, V and actor updates of notebook 03 are unchanged;
# - how to measure whether a critic ranks chunks better: correlation of $\bar Q$ with the
#   return, the advantage gap between operators, std(A), where eq. 12's weight mass goes, ESS;
# - an ablation over $\alpha$ with paired seeds, against IL and filtered BC.
#
# **The equations** (trajectory $n$ of $N$ in the training split, $T_n$ steps, rewards $r$,
# terminal flags $d$):
#
# $$\gamma_{n,t} = \gamma(1-d_{n,t}),\qquad G_{n,t} = r_{n,t} + \gamma_{n,t}\,G_{n,t+1},\quad
#   G_{n,T_n} = 0 \qquad\text{(H1: Monte Carlo return)}$$
# $$s_n = \frac{1}{T_n}\sum_{t=0}^{T_n-1} G_{n,t} \qquad\text{(H2: trajectory score)}\qquad
#   \lambda_n = \alpha\,\frac{1}{N}\sum_{m=1}^{N}\mathbb 1[s_m \le s_n]
#   \qquad\text{(H3: rank } \lambda\text{)}$$
# $$\tilde r_{n,t} = r_{n,t} + \gamma_{n,t}\,\lambda_n\,G_{n,t+1},\qquad
#   \tilde\gamma_{n,t} = \gamma_{n,t}(1-\lambda_n) \qquad\text{(H4: relabeled reward, discount)}$$
# $$\tilde y_{t,k} = \sum_{j=0}^{k}\Big(\prod_{i<j}\tilde\gamma_{t+i}\Big)\tilde r_{t+j}
#   + \Big(\prod_{i\le k}\tilde\gamma_{t+i}\Big)\,\mathrm{sg}[V_\phi(c_{t+k+1})]
#   \qquad\text{(H5: relabeled prefix targets)}$$
#
# H1-H4 are the paper's eq. 18-21; H5 writes out the prefix targets its text builds from them.
#
# Read H4 as one step: $\tilde r + \tilde\gamma V(c') = r + \gamma(1-d)\,[\lambda G_{t+1}
# + (1-\lambda) V(c')]$: the next step's value is a blend of what was observed and what the
# critic predicts. $\lambda = 0$ gives eq. 8 back; $\lambda = 1$ gives $\tilde y_{t,k} = G_t$
# for every prefix (no bootstrap at all). Ties count in the rank, so every failed episode
# (score 0) shares one $\lambda$, the lowest, and the best trajectory gets $\alpha$.
#
# **Pseudocode** (`romanflow_lite/hubl.py` holds H1-H5 as pure functions; `ChunkDataset`
# stores $G_{t+1}$ and the rank per window position; `NFIQLConfig.hubl_alpha` switches
# `offline_rl.NFIQL`'s critic step from eq. 8 to H5):
#
# ```
# G, s, rank from the training episodes (once, when the windows are built)
# per batch: lambda = alpha * rank; (r~, gamma~) = H4; y = H5; then eq. 9-13 as in notebook 03
# ```

# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"
BENCHMARKS = ["metaworld", "robosuite"]  # which benchmarks this run post-trains and evaluates
ALPHAS = None            # HUBL strengths to train, e.g. [0, 0.1, 0.3]; None: the scale's default list
TEMPERATURE = None       # AR-NF sampling temperature; None: ILConfig default (same as notebooks 02-03)
TORCH_THREADS = 2
REFERENCE = False        # True: the reference's shipped models, not trained here (romanflow_lite/shipped.py)

# %%
import math

import matplotlib.pyplot as plt
import numpy as np
import torch

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from romanflow_lite import hubl, il, offline_rl, policies, series, trainer
from romanflow_lite.base import results as res
from romanflow_lite.config import ILConfig, NFIQLConfig
from romanflow_lite.evaluator import Evaluator
from romanflow_lite.nfiql import prefix_targets
from romanflow_lite.run_folder import RunFolder
from romanflow_lite.tools.report import replay
from romanflow_lite.sim.benchmarks import result_groups
from romanflow_lite.tools import plots
from romanflow_lite.tools.plots import save_figure

# Operations knobs (which seeds, baselines on or off, keep rows already evaluated) are run
# options, set with `pipeline --option`; see romanflow_lite/run_options.py.
folder = RunFolder("04", SCALE, SEED, RUN_DIR, DATA_DIR, BENCHMARKS, threads=TORCH_THREADS, reference=REFERENCE)
evaluator = Evaluator(folder)
paths = folder.paths
rl_cfg = {name: folder.config(NFIQLConfig, name) for name in folder.names}  # the record's settings
il_cfg = {name: folder.config(ILConfig, name) for name in folder.names}
temperature = folder.temperature(TEMPERATURE)

# The ablation's strengths. "record": the benchmark's own HUBL alpha (robosuite 0.15, the
# paper's RoboMimic value); MetaWorld's record trains without HUBL (alpha 0), so it takes the
# paper's LIBERO value 0.2 instead. alpha 0 (plain eq. 8, the NF-IQL row) is always in the table.
LIBERO_ALPHA = 0.2
DEFAULT_ALPHAS = {"smoke": (0.0, "record", 0.5), "lite": (0.0, "record", 0.5),
                  "full": (0.0, 0.05, "record", 0.3, 0.5)}


def record_alpha(name):
    return rl_cfg[name].hubl_alpha or LIBERO_ALPHA


def alphas_for(name):
    chosen = DEFAULT_ALPHAS[SCALE] if ALPHAS is None else ALPHAS
    if folder.reference and ALPHAS is None:  # reference mode: 03's shipped run and the one alpha
        chosen = (0.0, "record")              # of {0, main} it is not (MetaWorld 0.2, robosuite 0)
    values = [record_alpha(name) if a == "record" else float(a) for a in chosen]
    return sorted({0.0, *values})


def main_alpha(name):
    """The HUBL strength the question is asked about: the record's, fixed before any result."""
    positive = [a for a in alphas_for(name) if a > 0]
    return record_alpha(name) if record_alpha(name) in positive else min(positive, default=0.0)


for name, cfg in rl_cfg.items():
    print(f"{name}: warm-up {cfg.warmup_steps} + joint {cfg.steps} steps, batch {cfg.batch_size}, "
          f"gamma {cfg.gamma}, beta {cfg.beta}, clip {cfg.clip}; alphas {alphas_for(name)} "
          f"(main {main_alpha(name)}); seeds {folder.seeds(name)}")
print(f"scale {SCALE}: AR-NF temperature {temperature}; threads {torch.get_num_threads()}")
assert all(0 <= a <= 1 for n in folder.names for a in alphas_for(n))

# %% [markdown]
# ## 1 · Data and the IL checkpoints
#
# As in notebook 03: the same split as IL (seed `SEED`), windows cut short by a time limit
# dropped, returns computed with the critic's $\gamma$ (the windows' $G$ must use the same
# discount as the targets; `NFIQL` checks it on every batch). The ranks of H3 are taken over
# the **training** episodes only: validation episodes never influence a training target.

# %%
for name in folder.names:  # notebook 02's checkpoints first: a wrong RUN_DIR fails here, at once
    for seed in folder.seeds(name):
        folder.upstream(series.IL_FLOW, name, seed)
data_of = {name: folder.data(name, il_cfg[name].val_fraction, gamma=rl_cfg[name].gamma,
                            drop_truncated=True) for name in folder.names}
for name, data in data_of.items():
    eps = data.train_episodes
    ok = sum(ep.succeeded for ep in eps)
    print(f"{name}: {len(data.train)} training windows from {len(eps)} episodes ({ok} successful), "
          f"{len(data.val)} validation windows; H = {data.train.H}")

# %% [markdown]
# ## 2 · H1-H5 on a real window, by hand
#
# Take a training window of a successful episode that contains the success. Compute the
# returns by walking the episode backwards, every training episode's score, this episode's
# rank by counting, then the relabeled rewards and discounts step by step and the prefix
# targets with a made-up $V$. The package (the dataset's `mc_return_next` and `hubl_rank`,
# `hubl.relabel`, `hubl.hubl_prefix_targets`) must give the same numbers.

# %%
first = folder.names[0]
d0, eps0 = data_of[first].train, data_of[first].train_episodes
gamma, alpha0 = rl_cfg[first].gamma, main_alpha(first) or LIBERO_ALPHA
H = d0.H
first_pos = d0.starts  # the step each window starts at
pos, _ = d0.positions(np.arange(len(d0)))
ends_inside = d0.dones[pos][:, :-1].any(axis=1)  # a terminal before the last position: padding after it
succeeded0 = np.array([e.succeeded for e in eps0])[d0.episode[first_pos]]
in_success = np.flatnonzero(ends_inside & succeeded0)
w = int(in_success[0]) if len(in_success) else 0
n, t = int(d0.episode[first_pos[w]]), int(d0.t[first_pos[w]])


def returns_by_hand(ep):  # H1, backwards along the episode
    G, out = 0.0, []
    for i in reversed(range(len(ep))):
        G = float(ep.rewards[i]) + gamma * (1 - float(ep.dones[i])) * G
        out.append(G)
    return out[::-1]


G_all = [returns_by_hand(ep) for ep in eps0]
scores = [sum(G) / len(G) for G in G_all]                                 # H2
lam = alpha0 * sum(1 for s_m in scores if s_m <= scores[n]) / len(scores)  # H3
ep, G_n, T = eps0[n], G_all[n], len(eps0[n])
fake_v = np.linspace(0.2, 0.8, H)  # V(c_{t+k+1}) for prefix k: any numbers do for the arithmetic
by_hand, r_tilde, g_tilde = [], [], []
for k in range(H):
    total, carry, i = 0.0, 1.0, t
    while i <= t + k and i < T:
        g_i = gamma * (1 - float(ep.dones[i]))
        G_next = G_n[i + 1] if i + 1 < T else 0.0
        r_i = float(ep.rewards[i]) + g_i * lam * G_next                # H4
        if k == H - 1:
            r_tilde.append(r_i), g_tilde.append(g_i * (1 - lam))
        total += carry * r_i
        carry *= g_i * (1 - lam)                                       # 0 after the terminal
        i += 1
    by_hand.append(total + carry * fake_v[k])                          # H5

b = d0.batch([w])
r_pkg, g_pkg = hubl.relabel(b["rewards"].double(), b["dones"].double(), b["mc_return_next"].double(),
                            alpha0 * b["hubl_rank"].double(), gamma)
package = hubl.hubl_prefix_targets(r_pkg, g_pkg, torch.tensor(fake_v[None]))[0].numpy()
raw = prefix_targets(b["rewards"].double(), b["dones"].double(), torch.tensor(fake_v[None]), gamma)[0].numpy()
print(f"{first}: episode {n} ({ep.attrs.get('operator', '?')}, T = {T}), window at t = {t}, alpha {alpha0}")
print(f"G_t by hand {G_n[t]:.4f}, dataset {float(b['returns'][0, 0]):.4f}; "
      f"lambda by hand {lam:.4f}, dataset alpha * rank {alpha0 * float(b['hubl_rank'][0, 0]):.4f}")
print("rewards        ", b["rewards"][0].numpy(), "\ndones          ", b["dones"][0].numpy())
print("r~ by hand     ", np.round(r_tilde, 4), "\nr~ package     ", r_pkg[0].numpy().round(4)[:len(r_tilde)])
print("y~ by hand     ", np.round(by_hand, 4), "\ny~ package     ", package.round(4))
print("y eq. 8 (raw)  ", raw.round(4))
hand_check = dict(max_abs_diff=float(np.max(np.abs(np.array(by_hand) - package))), lam=lam,
                  lam_package=alpha0 * float(b["hubl_rank"][0, 0]), window=w)
assert np.allclose(by_hand, package, atol=1e-6), (by_hand, package)
assert np.allclose(r_tilde, r_pkg[0].numpy()[:len(r_tilde)], atol=1e-6)
assert math.isclose(G_n[t], float(b["returns"][0, 0]), rel_tol=1e-5, abs_tol=1e-6)
assert math.isclose(lam, hand_check["lam_package"], rel_tol=1e-5)

# %% [markdown]
# ## 3 · $\lambda$ against rank
#
# Left: the trajectory scores of the training episodes, sorted. A success late in a long
# episode scores low (its early returns are discounted by many steps), one reached fast
# scores high; every failure scores 0. Right: H3's $\lambda$ for each $\alpha$ of the
# ablation. It is a staircase over ties: all failures share the bottom step, at
# $\alpha \cdot (\text{share of failures})$, so even a failed episode's targets lean a little
# on its observed return of 0.

# %%
lambda_rows = {}
fig, axes = plt.subplots(len(folder.names), 2, figsize=(12, 3.6 * len(folder.names)), squeeze=False)
for (ax_s, ax_l), name in zip(axes, folder.names):
    data = data_of[name]
    G_eps = [hubl.mc_returns(e.rewards, e.dones, rl_cfg[name].gamma) for e in data.train_episodes]
    s = hubl.trajectory_scores(G_eps)
    ok = np.array([e.succeeded for e in data.train_episodes])
    order = np.argsort(s, kind="stable")
    frac = (np.arange(len(s)) + 1) / len(s)
    ax_s.scatter(frac[ok[order]], s[order][ok[order]], s=8, color="tab:green", label="successful")
    ax_s.scatter(frac[~ok[order]], s[order][~ok[order]], s=8, color="tab:red", label="failed")
    ax_s.set(title=f"{name}: trajectory scores s_n (H2)", xlabel="rank of the episode / N",
             ylabel="mean discounted return (reward units)")
    ax_s.legend(fontsize=8)
    for alpha in alphas_for(name):
        if alpha == 0:
            continue
        lam_n = hubl.rank_lambdas(s, alpha)
        # the dataset's per-window rank is the same lambda / alpha (what NFIQL multiplies by alpha)
        per_window = alpha * data.train.hubl_rank[data.train.starts]
        assert np.allclose(lam_n[data.train.episode[data.train.starts]], per_window, atol=1e-6)
        assert (lam_n > 0).all() and (lam_n <= alpha + 1e-12).all(), "lambda outside (0, alpha]"
        ax_l.step(frac, lam_n[order], where="post", marker=".", label=f"alpha {alpha:g}")
        lambda_rows[f"{name}/a{alpha:g}"] = dict(min=float(lam_n.min()), max=float(lam_n.max()),
                                                 failed=float(lam_n[~ok].mean()) if (~ok).any() else None)
    ax_l.set(title=f"{name}: blending weight lambda_n (H3)", xlabel="rank of the episode / N",
             ylabel="lambda (fraction of G in the target)")
    ax_l.legend(fontsize=8)
    print(f"{name}: {len(s)} episodes, {ok.mean():.0%} successful; " + ", ".join(
        f"alpha {k.split('/a')[1]}: lambda in [{v['min']:.3f}, {v['max']:.3f}]"
        for k, v in lambda_rows.items() if k.startswith(name + "/")))
fig.tight_layout()
save_figure(fig, paths.figures / "04_lambda_rank.png")
plt.show()

# %% [markdown]
# ## 4 · Train the ablation: NF-IQL with $\alpha$ = 0 and with HUBL
#
# One NF-IQL run per (dataset, $\alpha$, seed), each starting from notebook 02's IL flow, with
# everything but `hubl_alpha` as in notebook 03 (same $\beta$, clip, $\tau$, steps). Runs of one
# seed draw the same batches and the same training noise, so two $\alpha$ of one seed differ
# only in the critic's targets: their difference is paired. Checkpoints resume; a finished run
# is loaded instead of retrained.
#
# At the benchmark's own strength (MetaWorld's record: $\alpha$ = 0; robosuite's: 0.15) this
# run *is* notebook 03's NF-IQL run: the same config, seed, batches and noise (03 trains a
# Gaussian actor beside the flow, but a Gaussian's log-prob draws no noise and actors do not
# touch the critics). So that row loads 03's finished checkpoint instead of training it again
# (it is read, never rewritten), which saves one NF-IQL run per seed.

# %%
def nfiql_of_03(name, seed, critics, value, flow, cfg):
    """Notebook 03's finished NF-IQL run of (name, seed), loaded into these modules (with the
    Gaussian actor 03 trained beside the flow); (agent, history). Never trains or rewrites it."""
    ckpt = folder.upstream(series.NFIQL, name, seed)
    gauss = il.load_policy("bc", data_of[name], folder.flow_config(name), il_cfg[name],
                           folder.upstream(series.IL_BC, name, seed))
    actors = {"flow": offline_rl.Actor(flow, cfg.beta, cfg.clip), "gauss": offline_rl.Actor(gauss, cfg.beta, cfg.clip)}
    agent = offline_rl.NFIQL(critics, value, actors, cfg)
    # stop_after=0: fit loads the run and takes no step; inputs=None: 03 checked its own staleness
    h = trainer.fit(agent, data_of[name].train, ckpt, seed=seed, stop_after=0, progress=False)
    done = h["step"][-1] if h.get("step") else 0
    if done < agent.steps:
        raise RuntimeError(f"{ckpt.resolve()}: notebook 03's run stopped at step {done} of {agent.steps}; "
                           "run notebook 03 to the end first")
    return agent, h


runs = {}
for name, data in data_of.items():
    record = folder.record(name)
    for alpha in alphas_for(name):
        cfg = folder.config(NFIQLConfig, name, hubl_alpha=alpha)
        in_03 = cfg == rl_cfg[name] and cfg.beta == NFIQLConfig.at(SCALE).beta  # 03's settings exactly
        for seed in folder.seeds(name):
            upstream = dict(il_flow=folder.upstream(series.IL_FLOW, name, seed))  # seed s starts from IL of seed s
            critics, value = offline_rl.build_critics(data.obs_dim, data.n_tasks, record.chunk,
                                                      record.action_dim, cfg, data.stats, seed=seed)
            flow = il.load_policy("flow", data, folder.flow_config(name), il_cfg[name], upstream["il_flow"])
            if in_03:
                agent, h = nfiql_of_03(name, seed, critics, value, flow, cfg)
                ckpt = folder.checkpoint(series.NFIQL, name, seed)
                print(f"{name} alpha {alpha:g} seed {seed}: notebook 03's NF-IQL run ({ckpt.name})")
            else:
                agent = offline_rl.NFIQL(critics, value, {"flow": offline_rl.Actor(flow, cfg.beta, cfg.clip)}, cfg)
                ckpt = folder.checkpoint(series.NFIQL_HUBL, name, seed, tag=f"_a{alpha:g}")
                h = trainer.fit(agent, data.train, ckpt, seed=seed, desc=f"NF-IQL {name} alpha {alpha:g} s{seed}",
                                inputs=folder.inputs(name, **upstream))
            target = offline_rl.load_nfiql(ckpt, critics, value, {"flow": flow})
            runs[(name, alpha, seed)] = dict(target=target, value=value, flow=flow, history=h,
                                             adv_std=offline_rl.adv_scale(agent.adv_var, cfg.adv_norm), cfg=cfg, checkpoint=ckpt)
            print(f"{name} alpha {alpha:g} seed {seed}: critic loss {h['q_loss'][-1]:.2e}, V mean "
                  f"{h['v_mean'][-1]:.3f}, std(A) {h['adv_std'][-1]:.4f}, ESS/n {h['flow/ess'][-1]:.2f}")
            assert all(np.isfinite(h[k][-1]) for k in ("q_loss", "v_loss", "flow/loss")), (name, alpha, seed)

fig, axes = plt.subplots(len(folder.names), 2, figsize=(12, 3.6 * len(folder.names)), squeeze=False)
for (ax_q, ax_v), name in zip(axes, folder.names):
    for (n_, alpha, seed), r in runs.items():
        if n_ == name:
            h = r["history"]
            ax_q.plot(h["step"], h["q_loss"], label=f"alpha {alpha:g}, seed {seed}")
            ax_v.plot(h["step"], h["v_mean"], label=f"alpha {alpha:g}, seed {seed}")
    for ax in (ax_q, ax_v):
        ax.axvline(rl_cfg[name].warmup_steps, color="grey", lw=0.8)
        ax.legend(fontsize=7)
    if any(np.nanmax(r["history"]["q_loss"]) > 0 for (n_, _, _), r in runs.items() if n_ == name):
        ax_q.set_yscale("log")  # (a dataset without any reward at smoke has a critic loss of 0)
    ax_q.set(title=f"{name}: critic loss (eq. 9 on H5 targets)", xlabel="gradient step",
             ylabel="squared error (reward units²)")
    ax_v.set(title=f"{name}: mean V during training", xlabel="gradient step", ylabel="V (reward units)")
fig.tight_layout()
save_figure(fig, paths.figures / "04_training.png")
plt.show()

# %% [markdown]
# ## 5 · Relabeled against raw targets along two episodes
#
# One successful and one failed training episode, one window per step. The curves are the
# mean over prefixes of the targets (what $\bar Q$ of eq. 10 is fitted to, on average), all
# computed with **the same** $V$ (the $\alpha = 0$ run's, first seed), so they differ only in
# the relabeling. The black line is the observed return $G_t$. The raw eq. 8 target follows the
# critic; HUBL pulls it towards $G_t$: up along the successful episode (a stronger pull, its
# rank is higher), down to 0 along the failed one.

# %%
name_e = first
data_e = data_of[name_e].train
eps_e = data_of[name_e].train_episodes
run_e = runs[(name_e, 0.0, folder.seeds(name_e)[0])]
win_ep = data_e.episode[data_e.starts]
ok_e = [i for i, e in enumerate(eps_e) if e.succeeded]
clean_ok = [i for i in ok_e if eps_e[i].attrs.get("operator") == "clean"]
failed_e = [i for i, e in enumerate(eps_e) if not e.succeeded and (win_ep == i).sum() > 1]
picks = [("successful", (clean_ok or ok_e or [None])[0]), ("failed", (failed_e or [None])[0])]
target_rows = {}
fig, axes = plt.subplots(1, 2, figsize=(13, 4))
for ax, (label, e) in zip(axes, picks):
    if e is None:
        ax.set(title=f"{name_e}: no {label} training episode at this scale", xlabel="step t",
               ylabel="target (reward units)")
        continue
    idx_e = np.flatnonzero(win_ep == e)
    b = data_e.batch(idx_e)
    with torch.no_grad():
        v_next = offline_rl.next_values(run_e["value"], b).double()
    ts = b["t"].numpy()
    r, d = b["rewards"].double(), b["dones"].double()
    y_raw = prefix_targets(r, d, v_next, rl_cfg[name_e].gamma).mean(1).numpy()
    ax.plot(ts, b["returns"][:, 0].numpy(), color="k", lw=2, label="observed return G_t (H1)")
    ax.plot(ts, y_raw, color="tab:blue", label="raw target, eq. 8")
    for alpha in [a for a in alphas_for(name_e) if a > 0]:
        lam_b = alpha * b["hubl_rank"].double()
        r_new, g_new = hubl.relabel(r, d, b["mc_return_next"].double(), lam_b, rl_cfg[name_e].gamma)
        y_new = hubl.hubl_prefix_targets(r_new, g_new, v_next).mean(1).numpy()
        ax.plot(ts, y_new, ls="--", label=f"relabeled, alpha {alpha:g} (lambda {float(lam_b[0, 0]):.3f})")
        target_rows[f"{label}/a{alpha:g}"] = float(np.mean(np.abs(y_new - b["returns"][:, 0].numpy())))
    target_rows[f"{label}/raw"] = float(np.mean(np.abs(y_raw - b["returns"][:, 0].numpy())))
    ax.set(title=f"{name_e}: {label} episode {e} ({eps_e[e].attrs.get('operator', '?')})",
           xlabel="step t (window start)", ylabel="mean prefix target (reward units)")
    ax.legend(fontsize=7)
fig.tight_layout()
save_figure(fig, paths.figures / "04_targets_along_episodes.png")
plt.show()
print("mean |target - G_t| along the episode:", {k: round(v, 4) for k, v in target_rows.items()})

# %% [markdown]
# ### The blending strength as a slider
#
# The same episodes, the same fixed $V$ (the $\alpha = 0$ run's predictions, computed once
# here), and $\alpha$ on a slider from 0 to 1. At $\alpha = 0$ the dashed line lies on eq. 8's
# raw target. As $\alpha$ grows, each trajectory's $\lambda_n = \alpha \cdot \text{rank}_n$
# (eq. 20) grows with it, and eq. 21 takes that share of each step's value from the observed
# return instead of from $V$: the targets move towards $G_t$, the more the higher the episode's
# rank. The right panel is the staircase of eq. 20 over all training episodes at this
# $\alpha$ (the two episodes as stars): every failure shares the bottom step. Moving the
# slider only relabels and sums; nothing is trained. The status line gives each episode's
# $\lambda$ and how far its targets are from $G_t$, raw and relabeled.

# %%
from IPython.display import display

from romanflow_lite.tools import widgets

hubl_episodes = []
for label, e in picks:
    if e is None:
        continue
    b = data_e.batch(np.flatnonzero(win_ep == e))
    with torch.no_grad():  # V once, for every alpha: the slider changes the relabeling only
        v_fixed = offline_rl.next_values(run_e["value"], b).double().numpy()
    hubl_episodes.append(dict(label=f"{label} episode {e} ({eps_e[e].attrs.get('operator', '?')})",
                              t=b["t"].numpy(), rewards=b["rewards"].numpy(), dones=b["dones"].numpy(),
                              next_returns=b["mc_return_next"].numpy(), rank=b["hubl_rank"][:, 0].numpy(),
                              next_values=v_fixed, returns=b["returns"][:, 0].numpy()))
scores_e = hubl.trajectory_scores([hubl.mc_returns(ep.rewards, ep.dones, rl_cfg[name_e].gamma) for ep in eps_e])
if hubl_episodes:
    alpha_explorer = widgets.HublExplorer(hubl_episodes, scores_e, [ep.succeeded for ep in eps_e],
                                          rl_cfg[name_e].gamma, alpha=main_alpha(name_e) or LIBERO_ALPHA,
                                          value_label="V of the alpha = 0 run")
    display(alpha_explorer.widget)
    for row in alpha_explorer.data["episodes"]:  # the numbers at the starting alpha, for papermill
        print(f"alpha {alpha_explorer.data['alpha']:.2f}, {row['label']}: lambda {row['lam']:.3f}, mean |target - G_t| "
              f"raw {row['error_raw']:.4f}, relabeled {row['error_relabeled']:.4f}")
else:
    print(f"{name_e}: no training episode with windows to show at this scale")

# %% [markdown]
# ## 6 · Critic quality with and without HUBL
#
# Does the relabeling make the critic rank chunks better? For every run, on a sample of
# training windows (the weights the actor saw) and on the validation episodes' windows
# (returns the critic never regressed on), `hubl.critic_quality` reports:
#
# - **rank correlation of $\bar Q$ with $G_t$** (Spearman). On training windows HUBL regresses
#   partly on $G$ itself, so a rise there is partly by construction; the validation number is
#   the fair one;
# - **operator gap**: mean $A/\text{std}(A)$ of the clean operator's chunks minus that of the
#   other operators', and the same for successful minus failed episodes. A critic that ranks
#   well separates them;
# - **std(A)** (reward units): how much the critic distinguishes chunks at one context at all;
# - **weight mass** of eq. 12 on the clean operator, against its share of the chunks, and the
#   **ESS** of the weights as a fraction of the sample.

# %%
n_sample = {"smoke": 2000, "lite": 20000, "full": 40000}[SCALE]


def sample_of(data_split, episodes):
    rng = np.random.default_rng(SEED)
    idx = np.sort(rng.choice(len(data_split), size=min(n_sample, len(data_split)), replace=False))
    ep_of = data_split.episode[data_split.starts[idx]]
    return dict(idx=idx, returns=data_split.returns[data_split.starts[idx]],
                operator=np.array([episodes[e].attrs.get("operator", "unknown") for e in ep_of]),
                succeeded=np.array([episodes[e].succeeded for e in ep_of]))


quality = {}
for name, data in data_of.items():
    samples = {"train": (data.train, sample_of(data.train, data.train_episodes)),
               "val": (data.val, sample_of(data.val, data.val_episodes))}
    for alpha in alphas_for(name):
        for seed in folder.seeds(name):
            r = runs[(name, alpha, seed)]
            q = {}
            for split, (ds, smp) in samples.items():
                adv = offline_rl.dataset_advantages(r["target"], r["value"], ds, smp["idx"])
                q[split] = hubl.critic_quality(adv["q_bar"], adv["v"], smp["returns"], smp["operator"],
                                               smp["succeeded"], r["cfg"].beta, r["cfg"].clip,
                                               adv_scale=r["adv_std"])
            quality[(name, alpha, seed)] = q

header = (f"{'dataset':16s} {'alpha':>5s} {'seed':>4s} {'rho val':>8s} {'rho train':>9s} "
          f"{'clean gap':>9s} {'succ gap':>8s} {'std(A)':>8s} {'ESS/n':>6s} {'clean share':>11s} {'clean mass':>10s}")
print(header)
for (name, alpha, seed), q in quality.items():
    tr, va = q["train"], q["val"]
    clean = tr["operators"].get("clean", {"sample_share": float("nan"), "mass_share": float("nan")})
    print(f"{name:16s} {alpha:5g} {seed:4d} {va['rank_corr_q_return']:8.3f} {tr['rank_corr_q_return']:9.3f} "
          f"{tr['reference_gap']:+9.3f} {tr['success_gap']:+8.3f} {tr['adv_std']:8.4f} "
          f"{tr['ess_fraction']:6.2f} {clean['sample_share']:11.3f} {clean['mass_share']:10.3f}")

metrics = [("rank corr of Q-bar with G", "Spearman correlation",
            lambda q: [q["val"]["rank_corr_q_return"], q["train"]["rank_corr_q_return"]], ["validation", "training"]),
           ("advantage gap (training windows)", "mean A / std(A), difference",
            lambda q: [q["train"]["reference_gap"], q["train"]["success_gap"]], ["clean - others", "successful - failed"]),
           ("std(A) (training windows)", "std(A) (reward units)", lambda q: [q["train"]["adv_std"]], ["std(A)"]),
           ("weights (training windows)", "fraction",
            lambda q: [q["train"]["ess_fraction"], q["train"]["operators"].get("clean", {}).get("mass_share", np.nan)],
            ["ESS / n", "weight mass on clean"])]
fig, axes = plt.subplots(len(folder.names), len(metrics), figsize=(5 * len(metrics), 3.6 * len(folder.names)),
                         squeeze=False)
for row, name in zip(axes, folder.names):
    alphas = alphas_for(name)
    for ax, (title, ylabel, get, labels) in zip(row, metrics):
        for k, label in enumerate(labels):
            per_alpha = [[get(quality[(name, a, s)])[k] for s in folder.seeds(name)] for a in alphas]
            line, = ax.plot(alphas, [np.nanmean(v) if np.isfinite(v).any() else np.nan for v in per_alpha],
                            marker="o", label=label)
            for a, v in zip(alphas, per_alpha):
                ax.scatter([a] * len(v), v, s=10, color=line.get_color(), alpha=0.5)
        ax.set(title=f"{name}: {title}", xlabel="HUBL alpha", ylabel=ylabel)
        ax.legend(fontsize=7)
fig.tight_layout()
save_figure(fig, paths.figures / "04_critic_quality.png")
plt.show()

# %% [markdown]
# ## 7 · Filtered BC
#
# The baseline that uses only success labels: a Gaussian MLP cloned on the successful training
# episodes (as in notebook 03). HUBL also leans on the successes, through their high rank;
# if it does not get NF-IQL past filtered BC, the critics still use the rewards less well than
# a success filter does.

# %%
filtered = {}  # notebook 03's filtered BC of each stage seed, trained here only if 03 has not run
if folder.options.baselines:
    for name, data in data_of.items():
        for seed in folder.seeds(name):
            print(f"{name} seed {seed}:", end=" ")
            model = il.train_filtered("bc", data, folder.flow_config(name), il_cfg[name],
                                      folder.checkpoint(series.FILTERED_BC, name, seed), seed,
                                      inputs=folder.inputs(name))
            if model is not None:
                filtered[(name, seed)] = model

# %% [markdown]
# ## 8 · Evaluation on held-out goal variations
#
# The protocol of notebooks 02-03: held-out layouts, whole chunks executed, success at any
# step; the flows sample at the stated temperature, filtered BC acts with its mean. Every
# flow row is evaluated with every stage seed (the same goals per seed), so each seed gives
# paired differences: between $\alpha$ values (same batches in training) and against IL (same
# layouts; NF-IQL of seed $s$ started from IL of seed $s$). Filtered BC acts with its mean, so
# each seed's network is evaluated once, with that seed's layouts. The tables' `runs` column
# says what each row's seeds count: here every row's are training seeds.

# %%
IL_ROW, FILTERED_ROW = series.IL, series.FILTERED
row_of = series.hubl_row  # alpha 0: notebook 03's plain targets


for name, data in data_of.items():
    for seed in folder.seeds(name):
        # source: the checkpoint a row's policy is; rows notebook 03 evaluated already are reused
        evaluator.evaluate_model(name, IL_ROW, policies.load(folder, series.IL_FLOW, name, seed), temperature, seed,
                                 source=(folder.upstream(series.IL_FLOW, name, seed), "policy"))
        for alpha in alphas_for(name):
            evaluator.evaluate_model(name, row_of(alpha), runs[(name, alpha, seed)]["flow"], temperature, seed,
                                     source=(runs[(name, alpha, seed)]["checkpoint"], "flow"), hubl_alpha=alpha)
        if (name, seed) in filtered:
            evaluator.evaluate_model(name, FILTERED_ROW, filtered[(name, seed)], 0.0, seed,
                                     source=(folder.checkpoint(series.FILTERED_BC, name, seed), "policy"))
    evaluator.release(name)
results = evaluator.save_results()  # merged with other runs' rows (other seeds)
if folder.reference:  # a replay of the reference's first episodes: how many outcomes match
    replayed = replay.check_run_folder(folder)

# %% [markdown]
# ## 9 · Tables and paired differences
#
# One table per benchmark (MetaWorld's difficulty groups and their unweighted mean, robosuite
# per task), cells pooled over seeds with Wilson 95% intervals. The differences are of the
# mean over groups, paired by seed, with a Student-t 95% interval over seeds (none with one
# seed): HUBL minus no HUBL for each $\alpha$, no HUBL minus IL, and the main $\alpha$ minus
# filtered BC.

# %%
alphas_of_benchmark = {}
for name in folder.names:
    alphas_of_benchmark.setdefault(folder.record(name).name, set()).update(alphas_for(name))
main_of_benchmark = {folder.record(n).name: main_alpha(n) for n in folder.names}
order = [IL_ROW, FILTERED_ROW] + [row_of(a) for a in sorted(set().union(*alphas_of_benchmark.values()))]
folder.write_tables(results, lambda b: (
    f"HUBL ablation, {b.title}, scale {SCALE}, AR-NF temperature {temperature}, NF-IQL beta "
    f"{b.config(NFIQLConfig, SCALE).beta} on A/std(A), clip {b.config(NFIQLConfig, SCALE).clip}; "
    f"HUBL alpha per row (0: eq. 8's targets); the record's alpha {b.config(NFIQLConfig, SCALE).hubl_alpha}"
    f" (0: MetaWorld, whose main alpha here is the paper's LIBERO value {LIBERO_ALPHA})"), order)


def paired(benchmark, a, b_):
    """a - b on the mean over groups, paired by seed; None where a row is missing or no seed has
    every task of both yet (a part of a cluster run: its merged notebook has them all)."""
    if a not in results[benchmark] or b_ not in results[benchmark]:
        return None
    b_runs = results[benchmark][b_]
    if series.seed_kind(b_) == series.DETERMINISTIC:  # a one-run row meets every seed of a
        b_runs = res.one_run_as_seeds(b_runs, results[benchmark][a])
    groups = result_groups(results, benchmark)
    if not res.paired_seeds(results[benchmark][a], b_runs, groups):
        return None
    return res.seed_difference(results[benchmark][a], b_runs, groups)


def show(d):
    ci = "no interval (one seed)" if len(d["diffs"]) < 2 else f"95% t-interval [{d['ci'][0]:+.3f}, {d['ci'][1]:+.3f}]"
    return f"{d['mean']:+.3f} ({ci}, per seed {[round(x, 3) for x in d['diffs']]})"


differences = {}
for benchmark in main_of_benchmark:  # this run's benchmarks (a cluster part's results file holds the others' rows too)
    main = main_of_benchmark[benchmark]
    pairs = {f"HUBL alpha {a:g} - no HUBL": (row_of(a), row_of(0.0))
             for a in sorted(alphas_of_benchmark[benchmark]) if a > 0}
    pairs["no HUBL - IL"] = (row_of(0.0), IL_ROW)
    pairs[f"HUBL alpha {main:g} - IL"] = (row_of(main), IL_ROW)
    pairs[f"HUBL alpha {main:g} - filtered BC"] = (row_of(main), FILTERED_ROW)
    differences[benchmark] = {}
    for label, (a, b_) in pairs.items():
        d = paired(benchmark, a, b_)
        if d is not None:
            differences[benchmark][label] = d
            print(f"{benchmark}: {label}: {show(d)}")

fig = plots.success_figure(results, order)
save_figure(fig, paths.figures / "04_success.png")
plt.show()

# %% [markdown]
# ## 10 · The question, answered from this run
#
# **Does HUBL raise the critic's ranking quality and NF-IQL's success, and how far is NF-IQL +
# HUBL from filtered BC?** The cell below answers it from this run's numbers, at the main
# $\alpha$ of each benchmark (the record's, fixed before any result; choosing the best
# $\alpha$ of the table instead would fit the evaluation layouts). **At smoke scale the
# numbers mean nothing**: a few dozen gradient steps, a handful of episodes capped at 60 steps.
# The wording is computed, so the same cell reads a lite or full run correctly.

# %%
def mean_over_seeds(name, alpha, get):
    v = [get(quality[(name, alpha, s)]) for s in folder.seeds(name)]
    return float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")


def direction(x, eps=1e-9):
    if not np.isfinite(x):
        return "undefined on this data: a constant return, or no clean-operator episode"
    return "no change" if abs(x) < eps else ("higher" if x > 0 else "lower")


answer = {"critic": {}, "success": {}}
print(f"(scale {SCALE}{': smoke numbers only test the code, they answer nothing' if SCALE == 'smoke' else ''})")
for name in folder.names:
    a = main_alpha(name)
    rho = {al: mean_over_seeds(name, al, lambda q: q["val"]["rank_corr_q_return"]) for al in (0.0, a)}
    gap = {al: mean_over_seeds(name, al, lambda q: q["train"]["reference_gap"]) for al in (0.0, a)}
    answer["critic"][name] = dict(alpha=a, val_rank_corr={f"{k:g}": v for k, v in rho.items()},
                        clean_gap={f"{k:g}": v for k, v in gap.items()})
    print(f"{name}: critic ranking (validation Spearman of Q-bar with G): {rho[0.0]:.3f} without HUBL, "
          f"{rho[a]:.3f} with alpha {a:g} ({direction(rho[a] - rho[0.0])}); clean-operator advantage gap "
          f"{gap[0.0]:+.3f} -> {gap[a]:+.3f} ({direction(gap[a] - gap[0.0])})")
for benchmark, diffs in differences.items():
    a = main_of_benchmark[benchmark]
    vs_nfiql, vs_fbc = diffs.get(f"HUBL alpha {a:g} - no HUBL"), diffs.get(f"HUBL alpha {a:g} - filtered BC")
    answer["success"][benchmark] = {"alpha": a, "success_vs_no_hubl": vs_nfiql, "success_vs_filtered_bc": vs_fbc}
    if vs_nfiql is not None:
        sure = (len(vs_nfiql["diffs"]) > 1 and (vs_nfiql["ci"][0] > 0 or vs_nfiql["ci"][1] < 0))
        print(f"{benchmark}: success, HUBL alpha {a:g} minus NF-IQL without HUBL: {show(vs_nfiql)}; "
              f"{'the interval excludes 0' if sure else 'not distinguishable from 0 with these seeds'}")
    if vs_fbc is not None:
        print(f"{benchmark}: NF-IQL + HUBL (alpha {a:g}) is {abs(vs_fbc['mean']):.3f} "
              f"{'above' if vs_fbc['mean'] > 0 else 'below' if vs_fbc['mean'] < 0 else 'level with'} filtered BC "
              f"on the mean over groups: {show(vs_fbc)}")
    else:
        print(f"{benchmark}: no filtered BC row in this run (baselines off, or too few successes)")

# %% [markdown]
# ## 11 · What we measured, and checks

# %%
summary = {"scale": SCALE, "seed": SEED, "seeds": {n: folder.seeds(n) for n in folder.names},
           "temperature": temperature, "alphas": {n: alphas_for(n) for n in folder.names},
           "main_alpha": {n: main_alpha(n) for n in folder.names},
           "nfiql_config": {n: cfg.to_dict() for n, cfg in rl_cfg.items()},
           "hand_check": hand_check, "lambdas": lambda_rows, "targets_vs_return": target_rows,
           "critic_quality": {f"{n}/a{a:g}/s{s}": q for (n, a, s), q in quality.items()},
           "train": {f"{n}/a{a:g}/s{s}": dict(adv_std=r["adv_std"], **{k: float(r["history"][k][-1]) for k in (
                         "q_loss", "v_mean", "flow/ess", "flow/clipped", "flow/nll")})
                     for (n, a, s), r in runs.items()},
           "benchmarks": folder.summaries(results), "differences": differences, "answer": answer,
           "inputs": folder.consumed, "stage_wall_s": folder.wall_s}
# keep what a parallel run (other seeds) recorded
summary = folder.save_summary(summary, keep=("critic_quality", "train"))
print(f"stage wall time {summary['stage_wall_s'] / 60:.1f} min")
for benchmark, methods in results.items():
    for m, per_seed in methods.items():
        assert all(c["episodes"] > 0 for counts in per_seed.values() for c in counts.values()), m
        assert all(np.isfinite(g["mean"]) for g in summary["benchmarks"][benchmark][m].values()), m
assert all(np.isfinite(q[s]["adv_std"]) for q in quality.values() for s in ("train", "val"))

# %% [markdown]
# ## What the reference found, and why
#
# Section 10 answered the notebook's question from this run. The cell below answers it from the
# committed lite reference (`data/reference/lite/`: its files and the probes measured on it, as
# in notebook 03), in the words the report code writes from those numbers
# (`romanflow_lite/tools/report/findings.py`), so a new reference rewrites them. How to read them:
#
# - **Ranking against sharpness.** HUBL changes the targets the critic regresses on, so it can
#   change which chunks rank high: the Spearman correlation of Q-bar with the return, on
#   validation windows whose returns HUBL never fitted. It also widens the advantages, but the
#   weights are computed on A/std(A) (`adv_norm`), so the wider scale cancels: the effective
#   sample size, the sharpness the policy feels, changes only where the ranking moves weight.
#   A better-ranking critic at the same ESS/n tilts the same amount of weight towards better
#   chunks, which is why its gain in success can stay small.
# - **Paired differences.** HUBL minus no HUBL, and NF-IQL + HUBL minus filtered BC, are paired
#   by seed with a t interval over seeds; one seed gives no interval, and no claim.
# - **Against filtered BC.** A gain from HUBL that leaves NF-IQL below filtered BC leaves
#   notebook 00's premise unmet on that data: the episode's success label is still the better
#   use of the reward there (notebook 03's section of this name says why the critic's weights
#   fall short).

# %%
from romanflow_lite.tools import report
from romanflow_lite.tools.report import findings


def critic_panel(ax, ref, b):  # how well the reference's critic ranks, against alpha
    quality_of = findings.critic(ref, b)
    for dataset, per_alpha in quality_of.items():
        alphas = sorted(per_alpha)
        line, = ax.plot(alphas, [per_alpha[a]["rank_corr_q_return"] for a in alphas], "o-",
                        label=f"{dataset}: rank correlation of Q-bar with G")
        ax.plot(alphas, [per_alpha[a]["ess_fraction"] for a in alphas], "s--", color=line.get_color(),
                label=f"{dataset}: ESS / n")
    ax.set(title=f"{b}: the reference's critic on validation windows (mean over seeds)",
           xlabel="HUBL alpha", ylabel="Spearman rho; ESS as a fraction of n")
    if quality_of:
        ax.legend(fontsize=7)


# the committed lite reference at any SCALE of this notebook: its files, never this run's
shown, probes = report.show_stage_findings("hubl")
if shown:
    fig = report.stage_findings_figure(shown, "hubl", critic_panel)
    save_figure(fig, paths.figures / "04_reference_findings.png")
    plt.show()

# %% [markdown]
# ## Summary
#
# - HUBL is a relabeling of the data: $\tilde r = r + \gamma_t\lambda G_{t+1}$ and
#   $\tilde\gamma = \gamma_t(1-\lambda)$, fed to eq. 8's prefix targets unchanged (checked by
#   hand on a real window). $\lambda$ is a rank: a staircase over ties in $(0, \alpha]$, with
#   every failure on the lowest step.
# - Along a successful episode the relabeled targets move from the critic's estimate towards
#   the observed return; along a failed one, towards 0. That is the bias it trades: less of
#   the critic's own (slow, smoothed) bootstrap, more of the data operator's return.
# - Whether the critic ranks better is measured on validation windows (rank correlation with
#   $G$, which HUBL does not fit there) and on the operator gap of the advantages; whether it
#   helps the policy, by success rates paired by seed, against no HUBL, IL and filtered BC.

# %% [markdown]
# **Check your understanding**
#
# 1. What are a window's relabeled prefix targets at $\lambda = 0$, and at $\lambda = 1$?
#
# <details><summary>Answer</summary>
#
# At $\lambda = 0$, $\tilde r = r$ and $\tilde\gamma = \gamma_t$: eq. 8's prefix targets,
# bootstrapped from $V$. At $\lambda = 1$, $\tilde r_t = r_t + \gamma_t G_{t+1} = G_t$ and
# $\tilde\gamma = 0$, so every prefix target is the Monte Carlo return $G_t$ and $V$ enters
# nowhere (exercise 4.1 checks it on a real window).
#
# </details>
#
# 2. Why does every failed episode get the same $\lambda$, and why is it not 0?
#
# <details><summary>Answer</summary>
#
# A failure has no reward, so every return and its score are 0: all failures tie. The rank of
# eq. 20 (H3) counts the episodes with $s_m \le s_n$, ties included, so each failure counts all
# failures: $\lambda = \alpha \times$ (share of failed episodes), the lowest step of the
# staircase, above 0 whenever some episode fails.
#
# </details>
#
# 3. Which parts of notebook 03's NF-IQL does HUBL change, and which does it leave alone?
#
# <details><summary>Answer</summary>
#
# Only the critic's targets: the rewards and discounts that enter the prefix targets are
# relabeled (eq. 21, H4). The critic loss, the chunk-Q aggregation, the expectile value loss,
# the advantage and the weighted policy loss (eq. 9-13) are the same code, and so are the
# data, the batches and the seeds, which is why the $\alpha$ rows of one seed are paired.
#
# </details>

# %% [markdown]
# ## Exercises
#
# Each numeric exercise has a cell to fill in: set `answer_4_k` and run the cell; the check
# under it compares your answer with one computed from this notebook's own variables (it does
# nothing while the answer is `None`). Worked solutions are in
# `notebooks/solutions/04_solutions.ipynb`.
#
# **Exercise 4.1** At $\alpha = 1$ the best training trajectory gets $\lambda = 1$. (a) Show on
# one of its windows that its relabeled prefix targets are then its Monte Carlo return $G_t$
# for every prefix, whatever $V$ is (try two made-up $V$). (b) Which $\lambda$ does every
# failed training episode of `first` get at $\alpha = 1$? Set `answer_4_1` to it. (c) With a
# lite run, set `ALPHAS = [0, 1.0]`: what happens to std(A) and to the ESS, and why? (The
# solution trains the $\alpha = 1$ run at smoke to show the method.)

# %%
# Exercise 4.1: your answer, the lambda of every failed training episode of `first` at alpha = 1
answer_4_1 = None
if answer_4_1 is not None:  # self-check
    failed_4 = [i for i, e in enumerate(eps0) if not e.succeeded]
    assert failed_4, f"{first} has no failed training episode at this scale"
    expected = hubl.rank_lambdas(np.array(scores), 1.0)[failed_4]
    assert np.allclose(answer_4_1, expected, atol=1e-6), "not the rank of a failed episode (ties count)"
    print("4.1: correct")

# %% [markdown]
# **Exercise 4.2** Replace the rank of H3 by the score itself, $\lambda_n = \alpha\, s_n /
# \max_m s_m$. (a) Whose targets become eq. 8's exactly? (b) Redo section 2's window (`w`, of
# episode `n`, with `alpha0` and the made-up `fake_v`) under this rule: set `answer_4_2` to its
# $H$ relabeled prefix targets. (c) What does the score make $\lambda$ depend on that the rank
# does not?

# %%
# Exercise 4.2: your answer, section 2's window's H prefix targets with lambda = alpha0 * s_n / max_m s_m
answer_4_2 = None
if answer_4_2 is not None:  # self-check
    b_4 = d0.batch([w])
    r_4, g_4 = hubl.relabel(b_4["rewards"].double(), b_4["dones"].double(), b_4["mc_return_next"].double(),
                            alpha0 * scores[n] / max(scores), gamma)
    expected = hubl.hubl_prefix_targets(r_4, g_4, torch.tensor(fake_v[None]))[0].numpy()
    assert np.allclose(answer_4_2, expected, atol=1e-6), "not the prefix targets of the score-based lambda"
    print("4.2: correct")

# %% [markdown]
# **Exercise 4.3** HUBL's rank correlation of $\bar Q$ with $G$ on *training* windows rises
# partly by construction. For each $\alpha$ of this run, take the training correlation minus
# the validation one for `first` (mean over seeds, from `quality`) and set `answer_4_3 =
# {alpha: difference}`. Explain why HUBL inflates the training number, and why the
# validation number does not share the problem (hint: which returns enter the targets?).

# %%
# Exercise 4.3: your answer, {alpha: training minus validation rank correlation of Q-bar with G}
answer_4_3 = None
if answer_4_3 is not None:  # self-check
    expected = {a: np.mean([quality[(first, a, s)]["train"]["rank_corr_q_return"]
                            - quality[(first, a, s)]["val"]["rank_corr_q_return"] for s in folder.seeds(first)])
                for a in alphas_for(first)}
    assert set(answer_4_3) == set(expected), f"one entry per alpha of this run: {sorted(expected)}"
    assert all(np.isclose(answer_4_3[a], expected[a], atol=1e-6, equal_nan=True) for a in expected), \
        "not the training minus the validation correlation"
    print("4.3: correct")

# %% [markdown]
# **Exercise 4.4** The windows a time limit cuts short are dropped here. Keep them
# (`folder.data(first, il_cfg[first].val_fraction, gamma=gamma, drop_truncated=False)`): HUBL
# then takes the return after the last stored step as 0. (a) How many more training windows
# does `first` get? (b) At the last step of a failed episode cut by the time limit, eq. 8's
# one-step target is $\gamma V(c_T)$; by which factor does HUBL at `alpha0` scale it? Set
# `answer_4_4 = (windows, factor)`. How does that bias the episode's last targets?

# %%
# Exercise 4.4: your answer, (training windows added, factor on the last one-step target)
answer_4_4 = None
if answer_4_4 is not None:  # self-check
    kept_4 = folder.data(first, il_cfg[first].val_fraction, gamma=gamma, drop_truncated=False).train
    cut_4 = [i for i, e in enumerate(eps0) if not e.succeeded and not e.dones[-1]]
    assert cut_4, f"{first} has no failed training episode cut by the time limit at this scale"
    expected = (len(kept_4) - len(d0), 1 - hubl.rank_lambdas(np.array(scores), alpha0)[cut_4[0]])
    assert answer_4_4[0] == expected[0], "count the windows of both datasets"
    assert abs(answer_4_4[1] - expected[1]) < 1e-6, "not the factor gamma~ / gamma of a failed episode"
    print("4.4: correct")
