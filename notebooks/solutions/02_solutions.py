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
# # Solutions · 02 Imitation learning
#
# Worked solutions to the exercises of notebook 02, with the notebook's own self-checks. It
# loads notebook 02's IL checkpoints from `RUN_DIR` and the datasets from `DATA_DIR`, so run
# notebooks 00-02 first at the same scale. The rollouts here are printed, never written into
# the run's results: the extra policies trained below live in a temporary folder.
# At smoke it takes seconds to a minute; at lite its demonstrations of the lite parts train
# and roll out at lite size, as long as the matching parts of
# notebook 02's training and evaluation.

# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"
TORCH_THREADS = 2

# %%
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from romanflow_lite import il, prepare, series
from romanflow_lite.config import EvalConfig, ILConfig
from romanflow_lite.run_folder import RunFolder
from romanflow_lite.sim import rollout
from romanflow_lite.trainer import nll_per_dim

folder = RunFolder("02", SCALE, SEED, RUN_DIR, DATA_DIR, threads=TORCH_THREADS)
first = folder.names[0]
mw_name = next((n for n in folder.names if not folder.record(n).per_task), first)  # as notebook 02
il_cfg = folder.config(ILConfig, mw_name)
eval_cfg = folder.config(EvalConfig, mw_name)
eval_seed = folder.seeds(mw_name)[0]
data = folder.data(mw_name, il_cfg.val_fraction)
shown = {mw_name: eval_seed}  # notebook 02's figures and checks show its first stage seed
trained = {(mw_name, kind, eval_seed): dict(model=il.load_policy(kind, data, folder.flow_config(mw_name), il_cfg,
                                                      folder.upstream(series.IL_STEMS[kind], mw_name, eval_seed)))
           for kind in il.KINDS}

# notebook 02's anchor states (section 4): clean-expert steps, drawn with the same generator
operators = np.array([data.train_episodes[e].attrs.get("operator", "?") for e in data.train.episode])
clean_steps = np.flatnonzero(operators == "clean")
anchor_pool = clean_steps if len(clean_steps) else np.arange(len(data.train.obs))
anchors = np.random.default_rng(SEED).choice(anchor_pool, size=min(3, len(anchor_pool)), replace=False)


def success(model, temperature):
    """Successes and episodes on the held-out layouts of `mw_name` (notebook 02's protocol)."""
    run = rollout.evaluate(il.policy_fn(model, temperature, eval_seed), folder.dataset(mw_name).tasks,
                           eval_cfg.episodes_per_task, seed=eval_seed, chunk=folder.record(mw_name).chunk,
                           max_envs=eval_cfg.max_envs, max_steps=eval_cfg.max_steps, progress=False)
    return sum(c["successes"] for c in run.counts.values()), sum(c["episodes"] for c in run.counts.values())


print(f"{mw_name}: {len(data.train)} training windows, {len(data.val)} validation windows; "
      f"evaluation: {eval_cfg.episodes_per_task} episodes per task, seed {eval_seed}")

# %% [markdown]
# ## Exercise 2.1
#
# Score the $T = 0$ chunk with the flow's own `log_prob` and divide by $Hd$. For comparison,
# 200 chunks drawn at $T = 1$ at the same state.

# %%
flow_policy, i = trained[(mw_name, "flow", shown[mw_name])]["model"], anchors[0]
obs0, task0 = torch.as_tensor(data.train.obs[i:i + 1]), torch.as_tensor(data.train.task[i:i + 1])
with torch.no_grad():
    chunk0 = torch.as_tensor(flow_policy.act(obs0, task0, temperature=0.0))
    answer_2_1 = flow_policy.log_prob(obs0, task0, chunk0).item() / chunk0[0].numel()
    n = 200
    draws = torch.as_tensor(flow_policy.act(obs0.repeat(n, 1), task0.repeat(n), temperature=1.0,
                                            generator=torch.Generator().manual_seed(SEED)))
    at_t1 = flow_policy.log_prob(obs0.repeat(n, 1), task0.repeat(n), draws) / chunk0[0].numel()
print(f"log pi per dim: T = 0 chunk {answer_2_1:.3f}; T = 1 samples mean {at_t1.mean():.3f} "
      f"(max {at_t1.max():.3f}); share of T = 1 samples above the T = 0 chunk "
      f"{(at_t1 > answer_2_1).float().mean():.2f}")

# Exercise 2.1: the notebook's self-check
if answer_2_1 is not None:  # self-check
    flow_policy, i = trained[(mw_name, "flow", shown[mw_name])]["model"], anchors[0]
    obs0, task0 = torch.as_tensor(data.train.obs[i:i + 1]), torch.as_tensor(data.train.task[i:i + 1])
    with torch.no_grad():
        chunk0 = torch.as_tensor(flow_policy.act(obs0, task0, temperature=0.0))
        per_dim = flow_policy.log_prob(obs0, task0, chunk0).item() / chunk0[0].numel()
    assert abs(answer_2_1 - per_dim) < 1e-4, "score the T = 0 chunk with the flow's log_prob, per H * d"
    print("correct")

# %% [markdown]
# The image of $\mathbf z = 0$ is usually a high-density chunk, but it need not be the mode:
# $\log\pi(\mathbf a) = \log\mathcal N(\mathbf z) - \sum s$, and the log-scales vary with the
# chunk, so a chunk whose $\mathbf z$ is further from 0 can be more likely if the flow squeezes
# space more around it. With two modes in $\mathbf a$-space, $\mathbf z = 0$ can even map to the
# low-density region between them.
#
# The lite question, demonstrated at this scale: both policies on the held-out layouts at
# $T = 0$ and $T = 1$ (notebook 02 evaluates the flow at `ILConfig.temperature` and BC at 0). A
# Gaussian's $T = 0$ is its mean, which averages the operators' actions; the flow's $T = 0$ is
# one decoded chunk. A lower temperature leaves out the spread that the noisy operators put
# into the data, which is why one would expect it to help the flow; a Gaussian whose mean sits
# between two modes gains nothing from $T = 0$, and sampling at $T = 1$ only adds noise around
# that mean. The rows below test it: at smoke they are a few episodes and measure nothing; at
# lite each row is `episodes_per_task` episodes on every task.

# %%
for kind in il.KINDS:
    for temperature in (0.0, 1.0):
        s, n = success(trained[(mw_name, kind, eval_seed)]["model"], temperature)
        print(f"{series.IL_ROWS[kind]} at T = {temperature}: {s}/{n} held-out episodes")

# %% [markdown]
# ## Exercise 2.2
#
# Each window of `data.train` starts at `data.train.starts[w]`; `data.train.episode` maps a step
# to its episode in `data.train_episodes`, which carries the operator.

# %%
window_ops = np.array([data.train_episodes[e].attrs["operator"] for e in data.train.episode[data.train.starts]])
answer_2_2 = float(np.mean(window_ops == "clean"))
shares = {op: round(float(np.mean(window_ops == op)), 3) for op in sorted(set(window_ops))}
print(f"clean share of the training windows: {answer_2_2:.3f}; all operators: {shares}")

# Exercise 2.2: the notebook's self-check
if answer_2_2 is not None:  # self-check
    window_ops = np.array([data.train_episodes[e].attrs["operator"] for e in data.train.episode[data.train.starts]])
    assert abs(answer_2_2 - np.mean(window_ops == "clean")) < 1e-9, \
        "data.train.episode[data.train.starts] names each window's episode in data.train_episodes"
    print("correct")

# %% [markdown]
# The lite part: the same flow and steps on the clean operator's episodes only, through
# `prepare.restrict` (the same split, so nothing of the validation part leaks in). The clean
# expert is a small share of the data (about a tenth of the episodes), so the flow sees far
# fewer states, but only good actions. If it beats IL on all data, the other operators' chunks
# cost more (by pulling the policy towards their mistakes) than their coverage of states is
# worth; that is the trade that NF-IQL's weights try to avoid by keeping every chunk but
# weighting it. The smoke data have too few episodes to hold every operator: where the clean
# operator is missing from either part of the split, the cell trains on the operator with the
# most training episodes instead and says so (the method, not the answer).

# %%
def with_operator(op):
    return lambda ep: ep.attrs["operator"] == op


train_ops = [ep.attrs["operator"] for ep in data.train_episodes]
val_ops = {ep.attrs["operator"] for ep in data.val_episodes}
chosen = "clean" if "clean" in train_ops and "clean" in val_ops else max(
    (op for op in set(train_ops) if op in val_ops), key=train_ops.count)
if chosen != "clean":
    print(f"no clean episodes in both parts of this scale's split: training on {chosen!r} instead")
sub = prepare.restrict(data, with_operator(chosen))
with tempfile.TemporaryDirectory() as tmp:
    one_op, history = il.train_policy("flow", sub, folder.flow_config(mw_name), il_cfg,
                                      Path(tmp) / "il_flow_one_operator.pt", SEED, progress=False)
temperature = folder.temperature()
print(f"flow on {chosen!r} only: {len(sub.train_episodes)} training episodes, final val NLL "
      f"{history['val_nll'][-1]:.3f} nats/dim")
for label, model in ((f"{chosen} only", one_op), ("all data (IL)", trained[(mw_name, "flow", shown[mw_name])]["model"])):
    s, n = success(model, temperature)
    print(f"  {label} at T = {temperature}: {s}/{n} held-out episodes")

# %% [markdown]
# ## Exercise 2.3
#
# Group the validation windows by their episode's operator and average the NLL per dimension
# over each group (in batches, weighted by batch size).

# %%
val = data.val
val_window_ops = np.array([data.val_episodes[e].attrs["operator"] for e in val.episode[val.starts]])
mean_nll = {}
with torch.no_grad():
    for op in sorted(set(val_window_ops)):
        idx = np.flatnonzero(val_window_ops == op)
        total = sum(float(nll_per_dim(flow_policy, val.batch(idx[k:k + 1024]), noise=False)) * len(idx[k:k + 1024])
                    for k in range(0, len(idx), 1024))
        mean_nll[op] = total / len(idx)
answer_2_3 = max(mean_nll, key=mean_nll.get)
print({op: round(v, 3) for op, v in mean_nll.items()}, "-> most surprising:", answer_2_3)

fig, ax = plt.subplots(figsize=(6, 3.4))
ax.bar(list(mean_nll), list(mean_nll.values()), color="tab:blue")
ax.set(title=f"{mw_name}: validation NLL of the IL flow per operator ({SCALE})", xlabel="operator",
       ylabel="NLL (nats per action dimension)")
fig.tight_layout()
plt.show()

# Exercise 2.3: the notebook's self-check
if answer_2_3 is not None:  # self-check
    flow_policy, val = trained[(mw_name, "flow", shown[mw_name])]["model"], data.val
    val_ops = np.array([data.val_episodes[e].attrs["operator"] for e in val.episode[val.starts]])
    mean_nll = {}
    with torch.no_grad():
        for op in sorted(set(val_ops)):
            idx = np.flatnonzero(val_ops == op)
            total = sum(float(nll_per_dim(flow_policy, val.batch(idx[k:k + 1024]), noise=False)) * len(idx[k:k + 1024])
                        for k in range(0, len(idx), 1024))
            mean_nll[op] = total / len(idx)
    assert answer_2_3 == max(mean_nll, key=mean_nll.get), f"mean NLL per operator: {mean_nll}"
    print("correct")

# %% [markdown]
# What to expect, and why (compare with the order printed above; at smoke the flow is barely
# trained and the validation part holds few operators). The epsilon operator replaces a share
# of its actions by uniform noise and the sloppy one plays random segments: a uniform action
# over $[-1, 1]^d$ is far from what the other operators do at that state, so the flow can give
# it little density. The Gaussian operator's noise is continuous around the expert's action,
# and the clean and mis-calibrated operators act like a deterministic expert (the latter
# aiming at a shifted target), which a flow can learn sharply. Whatever the order, the NLL
# averages over all of them: what the flow imitates best need not be what it should imitate.
