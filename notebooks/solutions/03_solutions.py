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
# # Solutions · 03 NF-IQL with prefix critics
#
# Worked solutions to the exercises of notebook 03, with the notebook's own self-checks. It
# loads notebook 03's NF-IQL checkpoint (critics, value, actors) and notebook 02's IL
# checkpoints from `RUN_DIR`, and the datasets from `DATA_DIR`, so run notebooks 00-03 first
# at the same scale. The runs trained below (other values of $\beta$) go to a temporary
# folder and their rollouts are printed, never written into the run's results.
# At smoke it takes seconds to a minute; at lite its demonstrations of the lite parts train
# and roll out at lite size, as long as the matching parts of
# notebook 03's NF-IQL runs and evaluations.

# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"
TORCH_THREADS = 2

# %%
import math
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from romanflow_lite import il, offline_rl, series, trainer
from romanflow_lite.base import results as res
from romanflow_lite.base.files import load_checkpoint
from romanflow_lite.config import EvalConfig, ILConfig, NFIQLConfig
from romanflow_lite.nfiql import weight_summary
from romanflow_lite.run_folder import RunFolder
from romanflow_lite.sim import rollout

folder = RunFolder("03", SCALE, SEED, RUN_DIR, DATA_DIR, threads=TORCH_THREADS)
name0 = next((n for n in folder.names if not folder.record(n).per_task), folder.names[0])  # as notebook 03
record0, rl_cfg0, il_cfg0 = folder.record(name0), folder.config(NFIQLConfig, name0), folder.config(ILConfig, name0)
seed0 = folder.seeds(name0)[0]
beta, clip0 = NFIQLConfig.at(SCALE).beta, rl_cfg0.clip
data0 = folder.data(name0, il_cfg0.val_fraction, gamma=rl_cfg0.gamma, drop_truncated=True)

# notebook 03's run of (name0, first seed): target critics, V and the running std of A
ckpt0 = folder.upstream(series.NFIQL, name0, seed0)
critics0, value0 = offline_rl.build_critics(data0.obs_dim, data0.n_tasks, record0.chunk, record0.action_dim,
                                            rl_cfg0, data0.stats, seed=seed0)
run0 = {"target": offline_rl.load_nfiql(ckpt0, critics0, value0, {}), "value": value0,
        "adv_std": offline_rl.adv_scale(load_checkpoint(ckpt0)["adv_var"], rl_cfg0.adv_norm)}

# section 5's sample, drawn as notebook 03 draws it
n_sample = min(len(data0.train), {"smoke": 2000, "lite": 30000, "full": 60000}[SCALE])
idx = np.random.default_rng(SEED).choice(len(data0.train), size=n_sample, replace=False)
adv = offline_rl.dataset_advantages(run0["target"], run0["value"], data0.train, idx)
ep_of = data0.train.episode[data0.train.starts[idx]]
operator = np.array([data0.train_episodes[e].attrs["operator"] for e in ep_of])
a_norm = adv["adv"] / run0["adv_std"]
print(f"{name0}, seed {seed0}: {n_sample} windows, beta {beta}, clip {clip0}, running std(A) {run0['adv_std']:.2e}")

# %% [markdown]
# Two helpers for the lite parts of the exercises: an NF-IQL run at another $\beta$ (notebook
# 03's recipe: fresh critics, the IL policies as actors, the same seed and schedule), and a
# rollout on the held-out layouts that returns the counts without saving them.

# %%
eval_cfg0 = folder.config(EvalConfig, name0)


def train_at(b, kinds=("flow", "gauss")):
    """NF-IQL at beta `b` from notebook 02's IL policies, in a temporary checkpoint: {kind: actor}."""
    flow_cfg = folder.flow_config(name0)
    models = {"flow": lambda: il.load_policy("flow", data0, flow_cfg, il_cfg0, folder.upstream(series.IL_FLOW, name0, seed0)),
              "gauss": lambda: il.load_policy("bc", data0, flow_cfg, il_cfg0, folder.upstream(series.IL_BC, name0, seed0))}
    actors = {k: offline_rl.Actor(models[k](), b, clip0) for k in kinds}
    critics, value = offline_rl.build_critics(data0.obs_dim, data0.n_tasks, record0.chunk, record0.action_dim,
                                              rl_cfg0, data0.stats, seed=seed0)
    with tempfile.TemporaryDirectory() as tmp:
        h = trainer.fit(offline_rl.NFIQL(critics, value, actors, rl_cfg0), data0.train,
                        Path(tmp) / "nfiql_beta.pt", seed=seed0, desc=f"NF-IQL beta {b}", progress=False)
    print(f"beta {b}: final ESS/n {h['flow/ess'][-1]:.2f}, clipped {h['flow/clipped'][-1]:.3f}")
    return {k: a.model.eval() for k, a in actors.items()}


def success(model, temperature):
    run = rollout.evaluate(il.policy_fn(model, temperature, seed0), folder.dataset(name0).tasks,
                           eval_cfg0.episodes_per_task, seed=seed0, chunk=record0.chunk,
                           max_envs=eval_cfg0.max_envs, max_steps=eval_cfg0.max_steps, progress=False)
    return (sum(c["successes"] for c in run.counts.values()), sum(c["episodes"] for c in run.counts.values()))


def ess_fraction(weights):
    weights = np.asarray(weights, np.float64)
    return weights.sum() ** 2 / (weights ** 2).sum() / len(weights)

# %% [markdown]
# ## Exercise 3.1
#
# The weights of eq. 12 at $\beta = 2$ are $\min(e^{2A/s}, \text{clip})$ on the same normalised
# advantages; the ESS is $(\sum w)^2/\sum w^2$, here divided by the sample size.

# %%
w_b2 = np.minimum(np.exp(2.0 * a_norm.astype(np.float64)), clip0)
answer_3_1 = ess_fraction(w_b2)
for b in (beta, 2.0):
    s = weight_summary(a_norm, b, clip0, operator)
    print(f"beta {b}: ESS/n {s['ess_fraction']:.3f}, at the clip {s['fraction_clipped']:.3f}, "
          f"saturation A/std(A) = {s['saturation_point']:.2f}")

# Exercise 3.1: the notebook's self-check
if answer_3_1 is not None:  # self-check
    w_b2 = np.minimum(np.exp(2.0 * a_norm.astype(np.float64)), clip0)
    assert abs(answer_3_1 - w_b2.sum() ** 2 / (w_b2 ** 2).sum() / len(w_b2)) < 1e-6, \
        "ESS = (sum w)^2 / sum w^2, over the number of weights"
    print("correct")

# %% [markdown]
# The lite part, demonstrated at this scale: an NF-IQL run at $\beta = 2$ (both actors) against
# the rows notebook 03 wrote for the same seed. The control row is the flow trained on with
# $\beta = 0$, plain NLL for the same steps: a flow whose row moves away from the control's at
# $\beta = 2$ but not at $\beta = 0.5$ is moved by the weights, not by the extra steps. The
# Gaussian IQL actor sees the same weights; if it moves the other way, the policy class, not
# the weighting, decides what the weights are worth. At smoke the rows are a few episodes and
# only show the method.

# %%
results = res.load_results(folder.paths.results / folder.notebook.results_file("results"))
rows = results.get(record0.name, {})
for method in (series.NF_IQL, series.GAUSSIAN_IQL, series.CONTROL_ROW):
    counts = rows.get(method, {}).get(str(seed0))
    if counts:
        print(f"notebook 03, beta {beta}: {method}: {sum(c['successes'] for c in counts.values())}/"
              f"{sum(c['episodes'] for c in counts.values())}")
sharp = train_at(2.0)
temperature = folder.temperature()
for kind, temp in (("flow", temperature), ("gauss", 0.0)):
    s, n = success(sharp[kind], temp)
    print(f"beta 2.0: {kind} at T = {temp}: {s}/{n} held-out episodes")

# %% [markdown]
# ## Exercise 3.2
#
# The ESS fraction falls as $\beta$ grows: the weights of chunks below $V$ shrink towards 0
# while those above saturate at the clip, so in the limit the ESS approaches the share of the
# chunks at the clip. Scan the grid in order.

# %%
grid = np.arange(1, 1001) / 100
curve = np.array([ess_fraction(np.minimum(np.exp(b * a_norm.astype(np.float64)), clip0)) for b in grid])
below = np.flatnonzero(curve < 0.5)
answer_3_2 = float(grid[below[0]]) if len(below) else math.inf
print(f"ESS / n falls below 0.5 at beta = {answer_3_2} (at beta {beta}: {curve[np.argmin(abs(grid - beta))]:.3f}; "
      f"at 10: {curve[-1]:.3f}; share of A > 0: {(a_norm > 0).mean():.3f})")

fig, ax = plt.subplots(figsize=(6.5, 3.6))
ax.plot(grid, curve, label="ESS / n of section 5's sample")
ax.axhline(0.5, color="grey", ls=":", label="half the sample")
ax.axhline((a_norm > 0).mean(), color="k", ls="--", lw=0.8, label="share of chunks with A > 0")
ax.axvline(beta, color="tab:green", lw=0.8, label=f"this scale's beta ({beta})")
ax.set(xscale="log", title=f"{name0}: effective sample size against beta (clip {clip0})",
       xlabel="beta (on A / std(A))", ylabel="ESS / n (fraction of the sample)", ylim=(0, 1.02))
ax.legend(fontsize=8)
fig.tight_layout()
plt.show()

# Exercise 3.2: the notebook's self-check
if answer_3_2 is not None:  # self-check
    def ess_fraction_at(b):
        w_b = np.minimum(np.exp(b * a_norm.astype(np.float64)), clip0)
        return w_b.sum() ** 2 / (w_b ** 2).sum() / len(w_b)
    first_below = next((b for b in np.arange(1, 1001) / 100 if ess_fraction_at(b) < 0.5), math.inf)
    assert answer_3_2 == first_below or abs(answer_3_2 - first_below) < 1e-9, \
        "scan the grid in order and stop at the first beta whose ESS / n is below 0.5"
    print("correct")

# %% [markdown]
# The lite part, demonstrated: the flow trained at that $\beta$ and decoded at $T = 0$ (the
# image of $\mathbf z = 0$) and $T = 1$. Sharper weights concentrate the flow on fewer chunks;
# whether that helps the mode ($T = 0$) more than the samples ($T = 1$) is the question (the
# prototype of notebook 03's section 3 found sharper weights helping only sampled actions).

# %%
if math.isfinite(answer_3_2):
    half = train_at(answer_3_2, kinds=("flow",))
    for temp in (0.0, 1.0):
        s, n = success(half["flow"], temp)
        print(f"beta {answer_3_2}: flow at T = {temp}: {s}/{n} held-out episodes")

# %% [markdown]
# ## Exercise 3.3
#
# The critics return every prefix's value, shape $(M, B, H)$; the last prefix is index
# $H - 1$, the whole chunk. Average it over the $M$ target critics, subtract the same $V$,
# divide by the same running std and weigh as before.

# %%
q_last = []
with torch.no_grad():
    for k in range(0, len(idx), 1024):
        b_k = data0.train.batch(idx[k:k + 1024])
        q_last.append(run0["target"](b_k["obs"], b_k["task"], b_k["actions"])[:, :, -1].mean(0).numpy())
a_last = (np.concatenate(q_last) - adv["v"]) / run0["adv_std"]
last = weight_summary(a_last, beta, clip0, operator)
mean = weight_summary(a_norm, beta, clip0, operator)
answer_3_3 = {op: s["mass_share"] for op, s in last["operators"].items()}
print(f"{'operator':9s} {'share':>6s} {'mass, mean over prefixes':>25s} {'mass, last prefix':>18s}")
for op in sorted(answer_3_3):
    print(f"{op:9s} {mean['operators'][op]['sample_share']:6.3f} {mean['operators'][op]['mass_share']:25.3f} "
          f"{answer_3_3[op]:18.3f}")
print(f"ESS/n: mean over prefixes {mean['ess_fraction']:.3f}, last prefix {last['ess_fraction']:.3f}; "
      f"correlation of the two advantages {np.corrcoef(a_norm, a_last)[0, 1]:.3f}")

# Exercise 3.3: the notebook's self-check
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

# %% [markdown]
# Why they can change. $Q^{(j)}$ values the chunk's first $j + 1$ actions and then the state
# reached, so the short prefixes depend mostly on the first actions and on $V$ a step or two
# ahead, and the mean over prefixes dilutes what the chunk's later actions do. The last prefix
# alone is the value of the whole chunk, regressed on the longest reward sum and the bootstrap
# $H$ steps ahead, so it separates chunks more by their later actions, and it is a single
# regression target rather than an average of $H$, so it is also noisier. The table above
# measures how much the weight mass per operator moves on this run; the correlation says how
# much of the ranking the two aggregations share. (The trained critics and $V$ are unchanged
# here: $V$ was fitted to the mean over prefixes, so the last-prefix advantages are also
# shifted, and a run that trained with it would refit $V$.)
