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
# # 03 · NF-IQL with prefix critics
#
# **Prerequisites:** notebooks 00-02 (the datasets, the likelihood of eq. 6 and the IL
# checkpoints this stage starts from); TD targets, Q and V functions, and the idea of
# advantage-weighted regression (Spinning Up's introduction to RL covers them).
#
# **Time:** smoke under 1 min, lite about 40 min, reference mode not measured yet on the 2-core CPU
#
# **Reference mode** (`REFERENCE = True`, or `pipeline --reference`): the notebook starts from the
# committed reference's shipped IL and NF-IQL models, target critics and value included
# (`data/reference/`), instead of training them, so the widget below works on the reference's
# critics (a shipped file leaves out the online critics, which only training reads: loaded, they
# equal the target critics, so the eq. 9 check below runs on those); it replays the first tenth of each evaluation's episodes at stage seed 0 and says how
# many outcomes equal the reference's evaluation log.
#
# Stage II of RoMAN-Flow's Algorithm 1 improves the imitation policy of notebook 02 from the
# rewards in the offline data, **without ever sampling from the autoregressive policy**. It
# learns which dataset chunks are better than the policy's average at their state, then
# re-weights the exact likelihood of eq. 6 towards them.
#
# **What you will learn**
#
# - prefix critics: one causal transformer pass gives a Q value for every action prefix
#   $Q^{(j)}(c_t, a_{t:t+j})$, each with its own TD target (eq. 8-9);
# - expectile regression: a state value $V$ that sits near the *upper* end of the dataset's
#   chunk values (eq. 10-11);
# - advantage-weighted likelihood: $w = \min(e^{\beta A}, \text{clip})$ and why only
#   $\beta\cdot\mathrm{std}(A)$ matters (eq. 12-13), with an interactive widget;
# - how to tell whether the stage did anything: weights per operator, paired seeds, intervals.
#
# **The equations** (B windows from $\mathcal D_H$, $M$ critics, prefixes $j = 0..H-1$):
#
# $$y_{t,j} = \sum_{i=0}^{j}\gamma^i r_{t+i} + \gamma^{j+1}\prod_{i\le j}(1-d_{t+i})\,
#   \mathrm{sg}[V_\phi(c_{t+j+1})] \qquad\text{(8)}$$
# $$\mathcal L_Q = \mathbb E\Big[\tfrac{1}{MH}\sum_{m,j}\big(Q^{(j)}_{\omega_m}(c_t,a_{t:t+j})
#   - y_{t,j}\big)^2\Big] \qquad\text{(9)}\qquad
#   \bar Q = \tfrac{1}{MH}\sum_{m,j} Q^{(j)}_{\bar\omega_m} \qquad\text{(10)}$$
# $$\mathcal L_V = \mathbb E\big[\rho_\tau(\mathrm{sg}[\bar Q] - V_\phi(c_t))\big],\quad
#   \rho_\tau(u) = |\tau - \mathbb 1[u<0]|\,u^2 \qquad\text{(11)}$$
# $$A_t = \bar Q - V_\phi(c_t),\quad w_t = \min(e^{\beta A_t}, \text{clip}) \qquad\text{(12)}
#   \qquad \mathcal L_\pi = -\mathbb E\big[\mathrm{sg}[w_t]\log\pi_\theta(\mathbf a_t\mid c_t)\big]
#   \qquad\text{(13)}$$
#
# The paper writes eq. 8 without the done factor; a success ends our episodes, so the product
# of $(1-d)$ cuts the bootstrap at a terminal inside the chunk.
#
# **Pseudocode** (`romanflow_lite/offline_rl.py`: `NFIQL.update` is one pass of the loop body,
# `trainer.fit` the loop itself, shared with notebook 02's IL):
#
# ```
# load pi_theta from the IL checkpoint; init critics Q_1..Q_M, targets, V
# repeat N_warm times:   batch -> y (eq. 8) -> update Q (eq. 9), V (eq. 11) -> Polyak targets
# repeat N_iql times:    the same, then A (eq. 12) -> update pi_theta with eq. 13 (w fixed)
# ```

# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"
BENCHMARKS = ["metaworld", "robosuite"]  # which benchmarks this run post-trains and evaluates
BETA = None              # an ablation: another beta (own checkpoints and table rows); None: config
TEMPERATURE = None       # AR-NF sampling temperature; None: ILConfig default (same as notebook 02)
TORCH_THREADS = 2
REFERENCE = False        # True: the reference's shipped models, not trained here (romanflow_lite/shipped.py)

# %%
import math

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import display

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from romanflow_lite import il, offline_rl, series, trainer
from romanflow_lite.base import results as res
from romanflow_lite.config import ILConfig, NFIQLConfig
from romanflow_lite.evaluator import Evaluator
from romanflow_lite.nfiql import prefix_targets, weight_summary
from romanflow_lite.run_folder import RunFolder
from romanflow_lite.tools.report import replay
from romanflow_lite.sim.benchmarks import result_groups
from romanflow_lite.tools import plots, widgets
from romanflow_lite.tools.plots import save_figure

# Operations knobs (which seeds, baselines on or off, keep rows already evaluated) are run
# options, set with `pipeline --option`; see romanflow_lite/run_options.py.
folder = RunFolder("03", SCALE, SEED, RUN_DIR, DATA_DIR, BENCHMARKS, threads=TORCH_THREADS, reference=REFERENCE)
evaluator = Evaluator(folder)
paths = folder.paths
rl_cfg = {name: folder.config(NFIQLConfig, name) for name in folder.names}  # gamma, clip, steps per benchmark
il_cfg = {name: folder.config(ILConfig, name) for name in folder.names}
temperature = folder.temperature(TEMPERATURE)
beta = NFIQLConfig.at(SCALE).beta if BETA is None else float(BETA)
tag = "" if BETA is None else f"_b{beta:g}"  # checkpoint and row suffix of an ablation
for name, cfg in rl_cfg.items():
    print(f"{name}: warm-up {cfg.warmup_steps} + joint {cfg.steps} steps, batch {cfg.batch_size}, "
          f"gamma {cfg.gamma}, clip {cfg.clip}, tau {cfg.tau}, HUBL alpha {cfg.hubl_alpha}; "
          f"seeds {folder.seeds(name)}")
print(f"scale {SCALE}: beta {beta} ({'on A / std(A)' if NFIQLConfig.at(SCALE).adv_norm else 'on raw A'}), "
      f"AR-NF temperature {temperature}; threads {torch.get_num_threads()}")

# %% [markdown]
# ## 1 · Data and the IL checkpoints
#
# NF-IQL starts from the IL policy of notebook 02 and trains on the same training episodes
# (the same split, seed `SEED`). Windows that a time limit cuts short are dropped here: the
# value after a time limit is unknown, so their prefix targets would be guesses. Windows cut
# by a success stay (the terminal's value is known: the episode is over).

# %%
for name in folder.names:  # notebook 02's checkpoints first: a wrong RUN_DIR fails here, at once
    for seed in folder.seeds(name):
        folder.upstream(series.IL_FLOW, name, seed), folder.upstream(series.IL_BC, name, seed)
data_of = {name: folder.data(name, il_cfg[name].val_fraction, gamma=rl_cfg[name].gamma,
                            drop_truncated=True) for name in folder.names}
for name, data in data_of.items():
    ds = folder.dataset(name)
    ok = sum(ep.succeeded for ep in ds.episodes)
    print(f"{name}: {len(data.train)} training windows, {len(ds.episodes)} episodes, {ok} successful; "
          f"IL checkpoints of seeds {folder.seeds(name)}, e.g. {folder.upstream(series.IL_FLOW, name, folder.seeds(name)[0]).name}")

# %% [markdown]
# ## 2 · Eq. 8 on a real window, by hand
#
# Take a training window that ends in a success inside the chunk. Walk it step by step: add
# discounted rewards, and bootstrap from $V(c_{t+j+1})$ only if the episode is still running.
# The package's vectorised `prefix_targets` must give the same numbers.

# %%
first = folder.names[0]
d0 = data_of[first].train
term = np.flatnonzero(d0.dones[d0.starts] == 0)  # windows that start before a terminal...
cut = [w for w in term[:5000] if d0.window(w)["dones"][:-1].any()]  # ...and contain one
w = cut[0] if cut else 0
win = d0.window(w)
fake_v = np.linspace(0.2, 0.8, d0.H)  # any V values will do for the arithmetic check
gamma = rl_cfg[first].gamma
by_hand = []
for j in range(d0.H):
    total, alive = 0.0, True
    for i in range(j + 1):
        total += gamma ** i * win["rewards"][i]
        if win["dones"][i]:
            alive = False
            break
    by_hand.append(total + (gamma ** (j + 1) * fake_v[j] if alive else 0.0))
package = prefix_targets(torch.tensor(win["rewards"][None], dtype=torch.float64),
                         torch.tensor(win["dones"][None], dtype=torch.float64),
                         torch.tensor(fake_v[None]), gamma)[0].numpy()
print("rewards ", win["rewards"], "\ndones   ", win["dones"], "\nV(next) ", fake_v.round(3))
print("by hand ", np.round(by_hand, 4), "\npackage ", package.round(4))
assert np.allclose(by_hand, package, atol=1e-9)

# %% [markdown]
# ## 3 · Train: critic warm-up, then joint updates
#
# Per seed, one run trains the critics and V and, after the warm-up, two actors from the same
# batches and the same weights: the **AR-NF** (RoMAN-Flow NF-IQL, from the IL flow) and a
# **Gaussian-MLP IQL** baseline (from the IL Gaussian BC), so the only difference between them
# is the policy class. Checkpoints resume; a finished run is loaded instead of retrained.
#
# Choices at this scale, and why:
# - **reward** 0/1 at success, the data's sparse reward; $\gamma$ = 0.995 (MetaWorld) and 0.997
#   (robosuite) as in the paper's table.
# - **weight sharpness.** With this reward the advantages are a few hundredths, so the paper's
#   $\beta$ (45 on MT50, 10 on RoboMimic: its table of training settings) lands somewhere that
#   depends on how converged the critic is. We divide $A$ by a
#   running std of $A$ and set $\beta$ on that scale (`adv_norm`): at $\beta$ = 0.5 a chunk one
#   std above $V$ gets the weight $e^{0.5} \approx 1.65$ and one std below $e^{-0.5} \approx 0.61$
#   (a prototype, an MLP autoregressive flow on 8 MetaWorld tasks, found
#   $\beta\cdot\mathrm{std}(A)$ near 0.4 best for low-temperature decoding, and sharper weights
#   helping only sampled actions). Clip 5 (MetaWorld) and 20
#   (robosuite) as in the paper.
# - **critic speed.** Each round of bootstrapping moves value $H$ steps back from a success
#   and has to wait about $1/\text{polyak}$ updates for the target critics. At the common
#   polyak 0.005, $V$ on MT50 lite had reached only a fifth of its level after 2500 warm-up
#   steps; at 0.05 it had settled by 2000, so lite uses 0.05 and a 2000-step warm-up (`full`
#   keeps 0.005 with the paper's longer schedule). Both critic and value heads start at 0.
# - **control** (MetaWorld; run options `control_benchmarks`, `control_seeds`): the IL flow trained on with $\beta$ = 0,
#   plain NLL for the same extra steps at the same learning rate, so a gain can be told apart
#   from "trained longer". Its run skips the critics (they cannot change it) but draws the same
#   batches and noise as the NF-IQL flow of its seed: the two differ only in the weights.

# %%
def actors_for(name, data, seed):
    """Fresh copies of notebook 02's IL policies of stage seed `seed`, as the actors of that
    seed's NF-IQL run."""
    flow_cfg, clip = folder.flow_config(name), rl_cfg[name].clip
    flow = il.load_policy("flow", data, flow_cfg, il_cfg[name], folder.upstream(series.IL_FLOW, name, seed))
    gauss = il.load_policy("bc", data, flow_cfg, il_cfg[name], folder.upstream(series.IL_BC, name, seed))
    return {"flow": offline_rl.Actor(flow, beta, clip), "gauss": offline_rl.Actor(gauss, beta, clip)}


runs = {}
for name, data in data_of.items():
    record, cfg = folder.record(name), rl_cfg[name]
    for seed in folder.seeds(name):
        critics, value = offline_rl.build_critics(data.obs_dim, data.n_tasks, record.chunk, record.action_dim,
                                                  cfg, data.stats, seed=seed)
        actors = actors_for(name, data, seed)
        agent = offline_rl.NFIQL(critics, value, actors, cfg)
        ckpt = folder.checkpoint(series.NFIQL, name, seed, tag)
        upstream = dict(il_flow=folder.upstream(series.IL_FLOW, name, seed),
                        il_bc=folder.upstream(series.IL_BC, name, seed))
        h = trainer.fit(agent, data.train, ckpt, seed=seed, desc=f"NF-IQL {name} s{seed}",
                        inputs=folder.inputs(name, **upstream))
        target = offline_rl.load_nfiql(ckpt, critics, value, {k: a.model for k, a in actors.items()})
        runs[(name, seed)] = dict(target=target, value=value, actors=actors, history=h,
                                  adv_std=offline_rl.adv_scale(agent.adv_var, cfg.adv_norm))
        print(f"{name} seed {seed}: critic loss {h['q_loss'][-1]:.2e}, V mean {h['v_mean'][-1]:.3f}, "
              f"std(A) {h['adv_std'][-1]:.4f}, flow weighted NLL {h['flow/loss'][-1]:.3f}, "
              f"ESS/n {h['flow/ess'][-1]:.2f}, clipped {h['flow/clipped'][-1]:.3f}")
        assert all(np.isfinite(h[k][-1]) for k in ("q_loss", "v_loss", "flow/loss", "gauss/loss"))
        if record.name in folder.options.control_benchmarks and (
                folder.options.control_seeds is None or seed in folder.options.control_seeds):
            # beta 0 skips the critics but draws the same batches and noise as the run above
            control = {"control": offline_rl.Actor(actors_for(name, data, seed)["flow"].model, 0.0, cfg.clip)}
            c_hist = trainer.fit(offline_rl.NFIQL(critics, value, control, cfg), data.train,
                                 folder.checkpoint(series.CONTROL, name, seed), seed=seed,
                                 desc=f"control {name} s{seed}",
                                 inputs=folder.inputs(name, il_flow=upstream["il_flow"]))
            runs[(name, seed)]["actors"]["control"] = control["control"]
            print(f"  control (beta 0): plain NLL {c_hist['control/nll'][-1]:.3f} nats/dim")


# %% [markdown]
# ### Eq. 9-13 on a real batch, by hand
#
# Eq. 8 was checked on a window above; the other five are checked here, on a batch of real
# training windows and the critics, value and flow just trained (first benchmark, first
# seed). Each is recomputed with plain loops over critics, windows and prefixes in float64,
# from the same inputs as the function that training calls (`romanflow_lite/nfiql.py`, via
# `offline_rl.NFIQL.update`), and compared with that function's output:
#
# - eq. 9, the prefix critic loss $\frac{1}{MH}\sum_{m,j}(Q^{(j)}_{\omega_m} - y_{t,j})^2$
#   averaged over the batch (`critic_loss`), on the online critics and eq. 8's targets (in
#   reference mode the target critics, which a shipped checkpoint holds in their place);
# - eq. 10, the chunk value $\bar Q$: the mean of the *target* critics over critics and
#   prefixes (`chunk_q`);
# - eq. 11, the expectile value loss $\rho_\tau(\bar Q - V)$ (`expectile_loss`);
# - eq. 12, the advantage $A = \bar Q - V$ (`offline_rl.dataset_advantages`) and its weight
#   $\min(e^{\beta A / s}, \text{clip})$, with $s$ training's running std of $A$
#   (`advantage_weights`; the paper's weight has no clip);
# - eq. 13, the weighted policy loss $-\frac{1}{B}\sum_t w_t\log\pi_\theta(\mathbf a_t\mid c_t)$,
#   reported per action dimension (`weighted_nll`).

# %%
from romanflow_lite import nfiql  # noqa: E402  (the functions checked here)

check_name, check_seed = first, folder.seeds(first)[0]
check_data, check_cfg, check_record = data_of[check_name], rl_cfg[check_name], folder.record(check_name)
# the online critics are not kept in `runs`: load them (and V) again from the run's checkpoint
check_critics, check_value = offline_rl.build_critics(check_data.obs_dim, check_data.n_tasks, check_record.chunk,
                                                      check_record.action_dim, check_cfg, check_data.stats)
check_target = offline_rl.load_nfiql(folder.checkpoint(series.NFIQL, check_name, check_seed, tag),
                                     check_critics, check_value, {})
check_flow = runs[(check_name, check_seed)]["actors"]["flow"]
check_std = runs[(check_name, check_seed)]["adv_std"]  # offline_rl.adv_scale: what training divided A by
check_idx = np.random.default_rng(SEED).choice(len(check_data.train), size=min(64, len(check_data.train)),
                                               replace=False)
b = check_data.train.batch(check_idx)
with torch.no_grad():
    q = check_critics(b["obs"], b["task"], b["actions"])         # (M, B, H), online critics
    q_target = check_target(b["obs"], b["task"], b["actions"])   # (M, B, H), target critics
    y = prefix_targets(check_cfg.reward_scale * b["rewards"], b["dones"],
                       offline_rl.next_values(check_value, b), check_cfg.gamma)
    v = check_value(b["obs"], b["task"])
    log_pi = check_flow.model.log_prob(b["obs"], b["task"], b["actions"])
    q_bar = nfiql.chunk_q(q_target)
    package = {"eq. 9 critic loss": nfiql.critic_loss(q, y).item(),
               "eq. 10 chunk Q": q_bar.double().numpy(),
               "eq. 11 expectile loss": nfiql.expectile_loss(q_bar - v, check_cfg.tau).item(),
               "eq. 12 advantage": offline_rl.dataset_advantages(check_target, check_value, check_data.train,
                                                                 check_idx)["adv"].astype(np.float64)}
    w_package = nfiql.advantage_weights(torch.from_numpy(package["eq. 12 advantage"]) / check_std,
                                        check_flow.beta, check_flow.clip)
    package["eq. 12 weight"] = w_package.numpy()
    H_a, d_a = b["actions"].shape[1:]
    package["eq. 13 policy loss"] = nfiql.weighted_nll(log_pi.double(), w_package, H_a * d_a).item()

# By hand, in float64, each equation from the same inputs as its package function
Q, Q_t, Y, V, LP = (t.double().numpy() for t in (q, q_target, y, v, log_pi))
A_pkg, W_pkg, Qbar_pkg = package["eq. 12 advantage"], package["eq. 12 weight"], package["eq. 10 chunk Q"]
M, B, H = Q.shape
squares = 0.0
for m in range(M):
    for t in range(B):
        for j in range(H):
            squares += (Q[m, t, j] - Y[t, j]) ** 2
q_bar_hand = np.array([sum(Q_t[m, t, j] for m in range(M) for j in range(H)) / (M * H) for t in range(B)])
tau_c = check_cfg.tau
by_hand = {
    "eq. 9 critic loss": (squares / (M * B * H), (Q, Y)),
    "eq. 10 chunk Q": (q_bar_hand, (Q_t,)),
    "eq. 11 expectile loss": (sum((tau_c if x >= 0 else 1 - tau_c) * x * x for x in Qbar_pkg - V) / B,
                              (Qbar_pkg - V,)),
    "eq. 12 advantage": (q_bar_hand - V, (Q_t, V)),
    "eq. 12 weight": (np.array([min(math.exp(check_flow.beta * a / check_std), check_flow.clip) for a in A_pkg]),
                      (W_pkg,)),
    "eq. 13 policy loss": (-sum(W_pkg[t] * LP[t] for t in range(B)) / B / (H_a * d_a), (W_pkg, LP)),
}
for key, (hand, inputs) in by_hand.items():
    pkg = package[key]
    gap = float(np.max(np.abs(np.asarray(hand) - np.asarray(pkg))))
    size = max(float(np.max(np.abs(x))) for x in inputs)
    print(f"{key:22s} by hand {np.ravel(hand)[0]: .6e}{' ...' if np.ndim(hand) else '    '}  "
          f"package {np.ravel(pkg)[0]: .6e}  max gap {gap:.1e}")
    # float32 networks against float64 sums: equal to float32 rounding of the inputs' size
    assert gap <= 1e-6 * size + 1e-12, (key, gap, size)

# %% [markdown]
# ## 4 · Losses and weights during training
#
# The critic loss (eq. 9) falls as the prefix values fit their targets; the mean of $V$
# rises as value propagates back from successes (bootstrapping moves it $H$ steps per
# update, not one). After the warm-up (grey line), the actor's weighted NLL (eq. 13) and the
# weight statistics: mean weight, fraction clipped, and the effective sample size
# $(\sum w)^2/\sum w^2$ as a fraction of the batch.

# %%
fig, axes = plt.subplots(len(folder.names), 4, figsize=(19, 3.6 * len(folder.names)), squeeze=False)
for row, name in zip(axes, folder.names):
    for (n, seed), r in runs.items():
        if n != name:
            continue
        h = r["history"]
        row[0].semilogy(h["step"], h["q_loss"], label=f"critic, seed {seed}")
        row[0].semilogy(h["step"], h["v_loss"], ls="--", label=f"V expectile, seed {seed}")
        row[1].plot(h["step"], h["v_mean"], label=f"mean V, seed {seed}")
        row[1].plot(h["step"], h["adv_std"], ls=":", label=f"std(A), seed {seed}")
        row[2].plot(h["step"], h["flow/loss"], label=f"AR-NF weighted NLL, seed {seed}")
        row[2].plot(h["step"], h["flow/nll"], ls="--", label=f"AR-NF plain NLL, seed {seed}")
        row[3].plot(h["step"], h["flow/ess"], label=f"ESS / n, seed {seed}")
        row[3].plot(h["step"], h["flow/clipped"], ls="--", label=f"clipped, seed {seed}")
    warm = rl_cfg[name].warmup_steps
    titles = [("critic and V losses (eq. 9, 11)", "squared error (reward units²)"),
              ("value scale", "V, std(A) (reward units)"),
              ("actor loss (eq. 13)", "nats per action dimension"),
              ("weight statistics (eq. 12)", "fraction of the batch")]
    for ax, (title, ylabel) in zip(row, titles):
        ax.axvline(warm, color="grey", lw=0.8)
        ax.set(title=f"{name}: {title}", xlabel="gradient step", ylabel=ylabel)
        ax.legend(fontsize=7)
fig.tight_layout()
save_figure(fig, paths.figures / "03_training.png")
plt.show()

# %% [markdown]
# ## 5 · Who gets the weight? Advantages per operator
#
# The data was played by five operators (notebook 00): a clean expert, Gaussian noise,
# random actions with probability $\epsilon$, sloppy segments, and a mis-calibrated view
# (the expert sees object and goal positions shifted by one offset per episode). If
# the critics learned something, chunks of the clean operator should carry higher advantages
# than those of the noisy ones, and chunks of episodes that succeeded more than those that
# failed. We compute $A$ with the trained critics on a sample of training windows.

# %%
name0 = next((n for n in folder.names if not folder.record(n).per_task), first)  # multitask, if run
data0 = data_of[name0]
run0 = runs[(name0, folder.seeds(name0)[0])]
rng = np.random.default_rng(SEED)
n_sample = min(len(data0.train), {"smoke": 2000, "lite": 30000, "full": 60000}[SCALE])
idx = rng.choice(len(data0.train), size=n_sample, replace=False)
adv = offline_rl.dataset_advantages(run0["target"], run0["value"], data0.train, idx)
train_eps = data0.train_episodes
ep_of = data0.train.episode[data0.train.starts[idx]]
operator = np.array([train_eps[e].attrs["operator"] for e in ep_of])
succeeded = np.array([train_eps[e].succeeded for e in ep_of])
task_names = {v: k for k, v in data0.task_index.items()}
task = np.array([task_names[int(t)] for t in data0.train.task[data0.train.starts[idx]]])
a_norm = adv["adv"] / run0["adv_std"]  # the scale the weights were computed on in training
clip0 = run0["actors"]["flow"].clip
summary0 = weight_summary(a_norm, beta, clip0, operator)  # eq. 12 and where its mass goes
w = summary0["weights"]
ops = sorted(summary0["operators"])
per_op = {op: dict(share=s["sample_share"], mean_adv=float(a_norm[operator == op].mean()),
                   mean_w=s["mean_weight"], mass=s["mass_share"]) for op, s in summary0["operators"].items()}
print(f"{name0}: {n_sample} windows, std(A) {adv['adv'].std():.4f} (running std in training "
      f"{run0['adv_std']:.4f}); mean weight {w.mean():.3f}, ESS/n {summary0['ess_fraction']:.2f}, "
      f"clipped {summary0['fraction_clipped']:.3f}")
for op in ops:
    s = per_op[op]
    print(f"  {op:7s} share {s['share']:.3f}  mean A/std {s['mean_adv']:+.3f}  mean w {s['mean_w']:.3f}  "
          f"weight mass {s['mass']:.3f}")
print(f"  successful episodes: mean w {w[succeeded].mean():.3f}; failed: {w[~succeeded].mean():.3f}")

fig, axes = plt.subplots(1, 2, figsize=(12, 4))
for op in ops:
    axes[0].hist(a_norm[operator == op], bins=60, histtype="step", density=True, label=op)
axes[0].axvline(summary0["saturation_point"], color="k", ls="--", lw=0.8,
                label="saturation ln(clip)/beta")
axes[0].set(title=f"{name0}: advantage of dataset chunks per operator", xlabel="A / std(A)",
            ylabel="density")
axes[0].legend(fontsize=8)
x = np.arange(len(ops))
axes[1].bar(x - 0.2, [per_op[o]["share"] for o in ops], 0.4, label="share of chunks")
axes[1].bar(x + 0.2, [per_op[o]["mass"] for o in ops], 0.4, label="share of weight mass")
axes[1].set_xticks(x, ops)
axes[1].set(title=f"{name0}: weight mass per operator (beta {beta}, clip {clip0})",
            xlabel="operator", ylabel="fraction")
axes[1].legend(fontsize=8)
fig.tight_layout()
save_figure(fig, paths.figures / "03_advantage_per_operator.png")
plt.show()
# The critics should rank the clean expert's chunks above the noisy operators' and successful
# episodes above failed ones, or the weights are noise. Asserted in section 10 (at lite), after
# the evaluation has been written.
weight_checks = {"clean above every other operator": bool(
                     "clean" in per_op and per_op["clean"]["mean_w"] > max(
                         [per_op[o]["mean_w"] for o in ops if o != "clean"], default=-1)),
                 "successful above failed episodes": bool(
                     succeeded.any() and (~succeeded).any() and w[succeeded].mean() > w[~succeeded].mean())}
print(weight_checks)

# %% [markdown]
# ## 6 · The advantage-weight widget
#
# How sharp should the weights be? Move $\beta$, $\tau$ and the clip and watch the histogram
# of weights, the fraction clipped, the saturation point $\ln(\text{clip})/\beta$ (every
# advantage above it gets the same weight: the weighting becomes a filter), the effective
# sample size, and the weight mass each operator receives. Filter by task or operator.
#
# $\tau$ changes $V$, so each $\tau$ needs its own baseline: below, one small network fits
# $V_\tau$ for several $\tau$ at once on the frozen $(c, \bar Q)$ pairs (eq. 11 per output).
# Higher $\tau$ moves $V$ up, so advantages shift down and fewer chunks are up-weighted.
#
# Under papermill (no live kernel) the widget cannot be used, so the same cell also draws a
# static figure at a few fixed settings, below the controls.
#
# The controls redraw through the kernel: under *Run All* they appear while later cells are
# still running, and a moved slider redraws only once those cells have finished. Run this
# section on its own (or wait for the run to end) to explore.

# %%
taus = [0.5, 0.6, 0.7, 0.75, 0.8, 0.9]
obs_s = data0.train.obs[data0.train.starts[idx]]
task_s = data0.train.task[data0.train.starts[idx]]
v_tau = offline_rl.fit_expectiles(obs_s, task_s, adv["q_bar"], taus, data0.stats, data0.n_tasks,
                                  steps={"smoke": 50, "lite": 800, "full": 1500}[SCALE], seed=SEED)
adv_by_tau = {tau: (adv["q_bar"] - v) / run0["adv_std"] for tau, v in v_tau.items()}
corr = np.corrcoef(v_tau[rl_cfg[name0].tau], adv["v"])[0, 1] if n_sample > 2 else float("nan")
print(f"V_tau fit: mean V per tau {[round(float(v.mean()), 4) for v in v_tau.values()]}; "
      f"correlation of V_{rl_cfg[name0].tau} with the trained V: {corr:.3f}")
assert all(np.mean(v_tau[a]) <= np.mean(v_tau[b]) + 1e-3 for a, b in zip(taus, taus[1:]))

settings = [(beta, rl_cfg[name0].tau, clip0), (0.2, rl_cfg[name0].tau, clip0), (3.0, rl_cfg[name0].tau, clip0),
            (beta, 0.9, clip0)]
explorer = widgets.AdvantageExplorer(adv_by_tau, task, operator, beta=beta, tau=rl_cfg[name0].tau,
                                     clip=clip0, adv_label="A / std(A)", outcome=succeeded)
display(explorer.widget)  # the live controls first; the static figure below is for papermill
fig = widgets.static_figure(adv_by_tau, task, operator, settings, adv_label="A / std(A)")
save_figure(fig, paths.figures / "03_weights_static.png")
plt.show()

# %% [markdown]
# ### NF-IQL's weights beside filtered BC's
#
# Filtered BC (section 7) is a weighting too: $w = 1$ on every chunk of a successful episode
# and $w = 0$ on the rest. The explorer above knows each chunk's episode outcome (from the
# chunk dataset: every window belongs to one training episode). Its **episodes** filter keeps
# all, only successful or only failed episodes' chunks, and its **weights** toggle switches the
# left panel between NF-IQL's $w = \min(e^{\beta A}, \text{clip})$ (eq. 12, stacked by outcome)
# and the **filtered-BC weights** preset. The status line states both schemes side by side:
# the share of the weight on successful episodes, the ESS and, per operator, each scheme's
# share of the weight mass.
#
# What to look for: filtered BC puts all of its weight on successful episodes, whatever the
# critic thinks, and its ESS is simply the number of such chunks. NF-IQL spreads its weight
# over both outcomes and over the operators by the critic's advantages. If the critic cannot
# tell the chunks of successful episodes from the others, NF-IQL's share on them stays near
# their share of the samples: NF-IQL then trains on almost the IL data, while filtered BC
# trains on the successes only. The cell below prints both schemes at the training settings.

# %%
weights_vs_fbc = widgets.explorer_numbers(adv_by_tau, task, operator, beta, rl_cfg[name0].tau, clip0, outcome=succeeded)
print(f"{name0}, {weights_vs_fbc['n']} chunks, {weights_vs_fbc['n_successful']} of successful episodes "
      f"({weights_vs_fbc['successful_sample_share']:.3f} of the chunks); beta {beta}, tau {rl_cfg[name0].tau}, clip {clip0}")
print(f"  NF-IQL weights:      ESS/n {weights_vs_fbc['ess_fraction']:.3f}, share of weight on successful episodes "
      f"{weights_vs_fbc['success_share']:.3f}")
print(f"  filtered-BC weights: ESS/n {weights_vs_fbc['filtered_bc']['ess_fraction']:.3f}, share of weight on successful "
      f"episodes {weights_vs_fbc['filtered_bc']['success_share']:.3f}")
for k, op in enumerate(weights_vs_fbc["bar_operators"]):
    print(f"  {op:7s} share of chunks {weights_vs_fbc['sample_share'][k]:.3f}; weight mass: NF-IQL {weights_vs_fbc['mass_share'][k]:.3f}, "
          f"filtered BC {weights_vs_fbc['fbc_mass_share'][k]:.3f}")
if succeeded.any():
    fig = widgets.static_figure(adv_by_tau, task, operator, [
        {"beta": beta, "tau": rl_cfg[name0].tau, "clip": clip0},
        {"beta": beta, "tau": rl_cfg[name0].tau, "clip": clip0, "weights": widgets.FILTERED_BC_WEIGHTS}],
        adv_label="A / std(A)", outcome=succeeded)
    save_figure(fig, paths.figures / "03_weights_filtered_bc.png")
    plt.show()

# %% [markdown]
# ## 7 · Filtered BC and the filtered AR-NF: baselines that only need success labels
#
# Clone only the episodes that succeeded. It is the cheapest way to use rewards, and on data
# where the clean operator is the main source of successes it is hard to beat: NF-IQL has to
# do better than this to justify its critics. Two such baselines, so that each comparison
# changes one thing:
#
# - **filtered BC**: the Gaussian MLP of notebook 02's BC, same steps, on the successes only;
# - **filtered AR-NF**: the AR-NF of notebook 02's IL, same steps, trained by eq. 6 on the
#   successes only. Against NF-IQL it differs only in how the data is weighted (a success
#   filter, $w \in \{0, 1\}$ per episode, against the critic's $w = \min(e^{\beta A}, \text{clip})$
#   per chunk, eq. 13); against filtered BC only in the policy class (flow against Gaussian).

# %%
FILTERED_STEMS = {"bc": series.FILTERED_BC, "flow": series.FILTERED_FLOW}
filtered = {}  # {(name, kind, seed): policy}; IL's split, successful episodes only (prepare.restrict)
if folder.options.baselines:
    for name, data in data_of.items():
        for seed in folder.seeds(name):  # one training per stage seed, as IL's
            for kind, stem in FILTERED_STEMS.items():
                print(f"{name} seed {seed}:", end=" ")
                model = il.train_filtered(kind, data, folder.flow_config(name), il_cfg[name],
                                          folder.checkpoint(stem, name, seed), seed, inputs=folder.inputs(name))
                if model is not None:  # tiny data: no success in a part of the split, no row
                    filtered[(name, kind, seed)] = model

# %% [markdown]
# ## 8 · Evaluation on held-out goal variations
#
# The same protocol as notebook 02: held-out layouts, whole chunks executed, success at any
# step; the flows sample at the stated temperature, the Gaussians act with their mean. IL
# and NF-IQL are evaluated with the same seeds, so each seed gives a paired difference.

# %%
METHOD = {"bc": series.BC, "filtered": series.FILTERED, "filtered_flow": series.FILTERED_FLOW_ROW,
          "gauss": series.with_beta(series.GAUSSIAN_IQL, None if BETA is None else beta),
          "il": series.IL, "flow": series.with_beta(series.NF_IQL, None if BETA is None else beta),
          "control": series.CONTROL_ROW}
# source (checkpoint, policy in it): notebooks 04 and 05 reuse these counts for the same policy


for name, data in data_of.items():
    seeds = folder.seeds(name)
    for seed in seeds:  # every row's network of seed s, sampled (the flows) with seed s
        il_policies = actors_for(name, data, seed)  # fresh copies of the IL policies (the runs moved theirs)
        if (name, "flow", seed) in filtered:
            evaluator.evaluate_model(name, METHOD["filtered_flow"], filtered[(name, "flow", seed)], temperature, seed,
                                     (folder.checkpoint(series.FILTERED_FLOW, name, seed), "policy"))
        nfiql_ckpt = folder.checkpoint(series.NFIQL, name, seed, tag)
        evaluator.evaluate_model(name, METHOD["il"], il_policies["flow"].model, temperature, seed, (folder.upstream(series.IL_FLOW, name, seed), "policy"))
        evaluator.evaluate_model(name, METHOD["flow"], runs[(name, seed)]["actors"]["flow"].model, temperature, seed, (nfiql_ckpt, "flow"))
        evaluator.evaluate_model(name, METHOD["gauss"], runs[(name, seed)]["actors"]["gauss"].model, 0.0, seed, (nfiql_ckpt, "gauss"))
        if "control" in runs[(name, seed)]["actors"]:
            evaluator.evaluate_model(name, METHOD["control"], runs[(name, seed)]["actors"]["control"].model, temperature, seed)
        if folder.options.baselines:  # the Gaussians act with their mean: one run per trained network
            evaluator.evaluate_model(name, METHOD["bc"], il_policies["gauss"].model, 0.0, seed,
                                     (folder.upstream(series.IL_BC, name, seed), "policy"))
            if (name, "bc", seed) in filtered:
                evaluator.evaluate_model(name, METHOD["filtered"], filtered[(name, "bc", seed)], 0.0, seed,
                                         (folder.checkpoint(series.FILTERED_BC, name, seed), "policy"))
    evaluator.release(name)
results = evaluator.save_results()  # merged with other runs' rows (other seeds)
if folder.reference:  # a replay of the reference's first episodes: how many outcomes match
    replayed = replay.check_run_folder(folder)

# %% [markdown]
# ## 9 · Tables and the paired difference
#
# Rows as in the paper's Table 1 (MetaWorld, difficulty groups and their unweighted mean)
# and Table 4 (robosuite). Cells pool the seeds' episodes, with Wilson 95% intervals. The
# `runs` column says what a row's seeds are: every row here is trained once per stage seed
# (IL, BC and the filtered baselines of seed $s$ with seed $s$, NF-IQL of seed $s$ from IL of
# seed $s$), so its seeds are training seeds; the Gaussians act with their mean, so each of
# their networks is one run. The NF-IQL minus IL difference is paired by seed (same goals,
# same sampling seed, NF-IQL started from that seed's IL), with a Student-t 95% interval over
# seeds: the seed, one replication of the whole chain, is the unit of replication.

# %%
order = [METHOD[m] for m in ("bc", "filtered", "filtered_flow", "gauss", "il", "control", "flow")]
main_flow = series.NF_IQL
folder.write_tables(results, lambda b: (
    f"NF-IQL results, {b.title}, scale {SCALE}, AR-NF temperature {temperature}, beta "
    f"{NFIQLConfig.at(SCALE).beta} on A/std(A) (rows marked 'beta X': that beta), clip "
    f"{b.config(NFIQLConfig, SCALE).clip}, HUBL alpha {b.config(NFIQLConfig, SCALE).hubl_alpha} "
    f"(the paper's per-benchmark value; 0: plain eq. 8 targets)"), order)
summary = {"scale": SCALE, "seed": SEED, "seeds": {name: folder.seeds(name) for name in folder.names},
           "temperature": temperature, "nfiql_config": {name: cfg.to_dict() for name, cfg in rl_cfg.items()},
           "benchmarks": folder.summaries(results), "operators": {name0: per_op},
           "weight_checks": weight_checks, "inputs": folder.consumed}
for benchmark, entry in summary["benchmarks"].items():
    if METHOD["il"] in results[benchmark] and main_flow in results[benchmark]:
        groups = result_groups(results, benchmark)
        if not res.paired_seeds(results[benchmark][main_flow], results[benchmark][METHOD["il"]], groups):
            print(f"{benchmark}: no seed has every task yet (a cluster part): no NF-IQL - IL difference here")
            continue
        diff = res.seed_difference(results[benchmark][main_flow], results[benchmark][METHOD["il"]], groups)
        entry[series.CLAIM["NF-IQL - IL"].summary] = diff
        print(f"{benchmark}: NF-IQL - IL on the mean over groups, per seed "
              f"{[round(d, 3) for d in diff['diffs']]}: mean {diff['mean']:+.3f}, "
              f"95% t-interval [{diff['ci'][0]:+.3f}, {diff['ci'][1]:+.3f}] over {len(diff['diffs'])} seed(s)")

# %%
fig = plots.success_figure(results, order)
save_figure(fig, paths.figures / "03_success.png")
plt.show()

# %% [markdown]
# ## 10 · What we measured, and checks

# %%
summary["stage_wall_s"] = folder.wall_s
summary["train"] = {f"{n}/s{s}": dict(adv_std=r["adv_std"], **{k: r["history"][k][-1] for k in (
                        "q_loss", "v_mean", "flow/ess", "flow/clipped", "flow/nll")})
                    for (n, s), r in runs.items()}
# keep what a parallel run (other seeds or tasks) recorded
summary = folder.save_summary(summary, keep=("train", "nfiql_config", "seeds"))
print(f"stage wall time {summary['stage_wall_s'] / 60:.1f} min")
for benchmark, methods in results.items():
    for m, per_seed in methods.items():
        assert all(c["episodes"] > 0 for counts in per_seed.values() for c in counts.values()), m
if SCALE != "smoke" and not folder.record(name0).per_task:
    assert all(weight_checks.values()), weight_checks

# %% [markdown]
# ## What the reference found, and why
#
# The sections above measured this run. The committed lite reference (`data/reference/lite/`,
# the README's Results) is a complete lite run of this notebook at its stage seeds. The cell
# below reads its files and the probes measured on it (`data/reference/lite/findings.json`,
# each with its `data/findings.md` section and command) and prints the rows this notebook
# compares, then the findings in the words the report code writes from those numbers
# (`romanflow_lite/tools/report/findings.py`): nothing in them is typed in, and a new
# reference rewrites them. How to read them:
#
# - **Filtered BC against NF-IQL.** Filtered BC uses the reward as one label per episode. Where
#   it beats NF-IQL, the critic's per-chunk weights use the same rewards less well than that
#   label does. That is notebook 00's premise put to the test: cloning only the successes
#   throws data away, and NF-IQL has to earn its critic by using every chunk better.
# - **How far the weights move the loss.** NF-IQL's loss is IL's likelihood with one weight per
#   chunk. If the clean operator's share of the weight mass is close to its share of the chunks
#   (the right panel: the two bars of each operator) and the effective sample size stays near
#   the whole batch, the weights barely separate good chunks from bad ones: NF-IQL is then IL
#   trained a little longer with a slight tilt, and it stays close to IL.
# - **Policy class or critic?** Filtered BC is a Gaussian MLP and NF-IQL a flow, so the gap
#   between them mixes the policy class with the weights. The probe separates the two: it trains
#   the AR-NF itself on filtered BC's success labels, and on the critic's weights in the same
#   schedule. If the flow on the labels matches filtered BC, the class is not the limit and the
#   critic's weights are. Where every Gaussian MLP fails (BC near 0), filtered BC measures the
#   class, not the label, and says nothing about the critic.

# %%
from romanflow_lite.tools import report
from romanflow_lite.tools.report import findings


def weights_panel(ax, ref, b):  # where the reference's weights went, per operator of the data
    w = findings.weights(ref, b)
    if w is None:
        ax.set_axis_off()
        return
    ops = sorted(w["operators"])
    x = np.arange(len(ops))
    ax.bar(x - 0.2, [100 * w["operators"][o]["share"] for o in ops], 0.4, label="share of chunks")
    ax.bar(x + 0.2, [100 * w["operators"][o]["mass"] for o in ops], 0.4, label="share of weight mass")
    ax.set_xticks(x, ops)
    ax.set(title=f"{w['dataset']}: where the reference's weights go (beta {w['beta']:g})",
           xlabel="operator of the data", ylabel="% of notebook 03's sampled windows")
    ax.legend(fontsize=8)


# the committed lite reference at any SCALE of this notebook: its files, never this run's
shown, probes = report.show_stage_findings("nfiql", probe="metaworld_weights")
if shown:
    fig = report.stage_findings_figure(shown, "nfiql", weights_panel)
    save_figure(fig, paths.figures / "03_reference_findings.png")
    plt.show()

# %% [markdown]
# ## Summary
#
# - The critics give a value for every action prefix in one masked pass; the targets of eq. 8
#   stop at a terminal inside the chunk, checked against a step-by-step walk.
# - The expectile $V$ is an upper baseline, so most dataset chunks get $A<0$ and a weight
#   below 1. Where the critics rank well, the clean operator's chunks get more weight than the
#   noisy operators' (section 5 prints whether they do on this run; at lite it is asserted).
# - How much the stage changes the policy is set by $\beta\cdot\mathrm{std}(A)$ and the clip:
#   too soft and NF-IQL equals IL; too sharp and it becomes a filter on few chunks (low ESS).
# - Compare with filtered BC: if cloning only the successes beats NF-IQL, the rewards are
#   being used less well than a success label already allows.

# %% [markdown]
# **Check your understanding**
#
# **Q1.** NF-IQL trains an actor without ever drawing an action from it. Which two properties
# of the method make that possible?
#
# <details><summary>Answer</summary>
#
# The critics and $V$ learn from dataset chunks only (the targets of eq. 8 bootstrap from
# $V$, not from $Q$ at a policy action), so they never ask the actor for an action; and the
# actor's loss (eq. 13) is the exact log-likelihood of those same dataset chunks, weighted, which
# the flow computes in one parallel pass. Sampling, the flow's slow direction, is needed only
# to act.
#
# </details>
#
# **Q2.** With $\tau = 0.75$ most dataset chunks get $A < 0$ and a weight below 1. Why is $V$
# placed that high, and why is a mean weight below 1 harmless?
#
# <details><summary>Answer</summary>
#
# The upper expectile approximates the value of the better actions seen at that state, so
# $A > 0$ marks chunks better than most of what the data does there, not merely better than
# average. Only the weights' ratios between chunks shape what the policy learns; a common
# factor on all of them acts like a change of learning rate (and Adam largely undoes it).
#
# </details>
#
# **Q3.** Why does only $\beta\cdot\mathrm{std}(A)$ matter, and what does the weighting become
# once most chunks with $A > 0$ sit above the saturation point $\ln(\text{clip})/\beta$?
#
# <details><summary>Answer</summary>
#
# $e^{\beta A} = e^{(\beta\,\mathrm{std}(A))\,(A/\mathrm{std}(A))}$: rescaling the rewards or a
# critic that has not converged changes $\mathrm{std}(A)$, and only the product sets how
# different the weights are (hence the running normalisation). Above saturation every chunk
# gets the same weight, the clip, and chunks far below get almost none: the weighting becomes
# a filter on "better than $V$", and the effective sample size falls towards the share of
# such chunks.
#
# </details>
#
# **Q4.** Filtered BC (successful episodes only) beats NF-IQL on some dataset. Which two
# explanations do the baselines of section 7 let you tell apart?
#
# <details><summary>Answer</summary>
#
# Filtered BC differs from NF-IQL in two things at once: the data weighting (a success
# filter against the critic's weights) and the policy class (a Gaussian MLP against the flow).
# The filtered AR-NF changes only the weighting: if it also beats NF-IQL, the critic's weights
# are the weaker signal (e.g. too flat, an ESS near the batch size, so NF-IQL stays close to
# IL); if it does not, the policy class explains the gap.
#
# </details>

# %% [markdown]
# ## Exercises
#
# Worked solutions: `notebooks/solutions/03_solutions.ipynb`. Each code cell below checks
# your answer once you replace `None` by it. They use section 5's sample: the normalised
# advantages `a_norm` of `n_sample` training windows, their `operator`, and `clip0`.
#
# **Exercise 3.1** What effective sample size, as a fraction of the sample, would the weights
# of eq. 12 have at $\beta = 2$ (same advantages, same clip)? (Lite: rerun the notebook with
# `BETA = 2`, which writes its own checkpoints and rows. The ESS falls and more weights reach
# the clip: does the flow move away from the control row, and does the Gaussian IQL row move
# the same way?)

# %%
# Exercise 3.1: your answer
answer_3_1 = None
if answer_3_1 is not None:  # self-check
    w_b2 = np.minimum(np.exp(2.0 * a_norm.astype(np.float64)), clip0)
    assert abs(answer_3_1 - w_b2.sum() ** 2 / (w_b2 ** 2).sum() / len(w_b2)) < 1e-6, \
        "ESS = (sum w)^2 / sum w^2, over the number of weights"
    print("correct")

# %% [markdown]
# **Exercise 3.2** Find the smallest $\beta$ on the grid 0.01, 0.02, ..., 10.00 at which the
# ESS of section 5's weights falls below half of the sample (`math.inf` if none does). The
# widget's $\beta$ slider shows the same curve. (Lite: train at that $\beta$ with `BETA` and
# compare the flow's $T = 0$ and $T = 1$ decoding on the held-out layouts.)

# %%
# Exercise 3.2: your answer
answer_3_2 = None
if answer_3_2 is not None:  # self-check
    def ess_fraction_at(b):
        w_b = np.minimum(np.exp(b * a_norm.astype(np.float64)), clip0)
        return w_b.sum() ** 2 / (w_b ** 2).sum() / len(w_b)
    first_below = next((b for b in np.arange(1, 1001) / 100 if ess_fraction_at(b) < 0.5), math.inf)
    assert answer_3_2 == first_below or abs(answer_3_2 - first_below) < 1e-9, \
        "scan the grid in order and stop at the first beta whose ESS / n is below 0.5"
    print("correct")

# %% [markdown]
# **Exercise 3.3** Replace eq. 10's mean over prefixes by the last prefix only,
# $\bar Q_{\text{last}} = \frac1M\sum_m Q^{(H-1)}_{\bar\omega_m}$ (target critics), keep $V$, the
# running std, $\beta$ and the clip, and recompute the weights of section 5's sample. Give the
# share of the weight mass each operator receives, as a dict `{operator: share}`. Do the
# weights per operator change, and why would they?

# %%
# Exercise 3.3: your answer
answer_3_3 = None
if answer_3_3 is not None:  # self-check
    q_last = []
    with torch.no_grad():
        for k in range(0, len(idx), 1024):
            b_k = data0.train.batch(idx[k:k + 1024])
            q_last.append(run0["target"](b_k["obs"], b_k["task"], b_k["actions"])[:, :, -1].mean(0).numpy())
    a_last = (np.concatenate(q_last) - adv["v"]) / run0["adv_std"]
    expected = weight_summary(a_last, beta, clip0, operator)["operators"]
    assert set(answer_3_3) == set(expected), f"one share per operator: {sorted(expected)}"
    assert all(abs(answer_3_3[op] - expected[op]["mass_share"]) < 1e-6 for op in expected), \
        "Q^(H-1) is the last entry of the critics' (M, B, H) output, averaged over the M critics"
    print("correct")
