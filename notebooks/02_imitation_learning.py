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
# # 02 · Imitation learning: maximum likelihood on action chunks
#
# **Prerequisites:** notebook 00 (the datasets it writes, the operators) and notebook 01 (the
# AR-NF likelihood, eq. 2-5); maximum likelihood, train/validation splits.
#
# **Time:** smoke under 1 min, lite about 44 min, reference mode not measured yet on the 2-core CPU
#
# **Reference mode** (`REFERENCE = True`, or `pipeline --reference`): the notebook starts from the
# committed reference's shipped IL and BC models (`data/reference/`) instead of training them,
# replays the first tenth of each evaluation's episodes at stage seed 0 and says how many outcomes
# equal the reference's evaluation log.
#
# Stage I of RoMAN-Flow's Algorithm 1 fits the conditional AR-NF of notebook 01 to the offline
# chunks of notebook 00 by maximum likelihood, then measures the policy in the simulators.
#
# **What you will learn**
#
# - the imitation objective (eq. 6) and that the package computes exactly it;
# - how training and validation NLL (nats per action dimension) evolve, and what they do and
#   do not tell you about success;
# - what the flow buys over the classic Gaussian behaviour-cloning policy where operators
#   disagree: samples against the dataset's actions at the same state;
# - how to evaluate honestly: held-out goal variations, the whole chunk executed before
#   re-planning, success at any step, episode counts and Wilson 95% intervals.
#
# The objective, for chunks $(c_t, \mathbf a_t) \sim \mathcal D_H$:
#
# $$\mathcal L_{\mathrm{IL}} = -\,\mathbb E_{(c_t,\mathbf a_t)\sim\mathcal D_H}
#   \big[\log \pi_\theta(\mathbf a_t \mid c_t)\big],\qquad
#   \log \pi_\theta(\mathbf a \mid c) = \log \mathcal N(\mathbf z; 0, I)
#   - \sum_{l=1}^{L}\sum_{j=1}^{H} \mathbf 1^\top \mathbf s^{(l)}_{j}.$$
#
# Because the whole chunk is observed, every $(\boldsymbol\mu, \mathbf s)$ comes out of one
# masked transformer pass per block: training never runs the sequential inverse.

# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"
BENCHMARKS = ["metaworld", "robosuite"]   # which benchmarks this run trains and evaluates
TEMPERATURE = None                        # AR-NF sampling temperature; None: ILConfig default
TORCH_THREADS = 2
REFERENCE = False        # True: the reference's shipped models, not trained here (romanflow_lite/shipped.py)

# %%
import json

import matplotlib.pyplot as plt
import numpy as np
import torch

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from romanflow_lite import il, series
from romanflow_lite.config import EvalConfig, ILConfig
from romanflow_lite.evaluator import Evaluator
from romanflow_lite.flow import standard_normal_log_prob
from romanflow_lite.run_folder import RunFolder
from romanflow_lite.tools.report import replay
from romanflow_lite.tools import plots
from romanflow_lite.tools.plots import save_figure
from romanflow_lite.trainer import nll_per_dim

folder = RunFolder("02", SCALE, SEED, RUN_DIR, DATA_DIR, BENCHMARKS, threads=TORCH_THREADS, reference=REFERENCE)
evaluator = Evaluator(folder)
paths = folder.paths
il_cfg = {name: folder.config(ILConfig, name) for name in folder.names}  # steps differ per benchmark
temperature = folder.temperature(TEMPERATURE)
eval_cfg = {name: folder.config(EvalConfig, name) for name in folder.names}
seeds = {name: folder.seeds(name) for name in folder.names}  # stage seeds: one training run each
for name in folder.names:
    print(f"{name}: {il_cfg[name].steps} steps at batch {il_cfg[name].batch_size}, stage seeds "
          f"{seeds[name]}, {eval_cfg[name].episodes_per_task} episodes per task")
print(f"scale {SCALE}: evaluation temperature {temperature}, torch threads {torch.get_num_threads()}")

# %% [markdown]
# ## 1 · The data
#
# The datasets come from notebook 00 (mixed-quality operators on training goal variations
# 0-39). If they are not there yet they are generated now with the same command. Windows of
# $H$ steps never cross episodes; validation NLL uses whole episodes held out per task.

# %%
for name in folder.names:
    ds = folder.dataset(name)
    ok = sum(ep.succeeded for ep in ds.episodes)
    print(f"{name}: {len(ds.episodes)} episodes, {ds.num_steps} steps, {len(ds.tasks)} task(s), "
          f"success {ok / len(ds.episodes):.2f}")

# %% [markdown]
# ## 2 · Eq. 6 by hand, equal to the package
#
# Before training anything: the loss the trainer minimises is the mean of
# $-\log\pi_\theta$ over a batch, divided by $H\cdot d$ to report nats per action dimension.
# Rebuild it from the flow's latent and log-scales and compare.

# %%
first = folder.names[0]
check_data = folder.data(first, il_cfg[first].val_fraction)
check_cfg = folder.flow_config(first)
policy = il.build_policy("flow", check_data, check_cfg, il_cfg[first], SEED).double()
for p in policy.flow.parameters():  # leave the identity init, so the check is not trivial
    p.data.add_(0.05 * torch.randn_like(p))
batch = {k: (v.double() if v.is_floating_point() else v)
         for k, v in check_data.train.sample(32, np.random.default_rng(SEED)).items()}
out = policy.flow(batch["actions"], policy.encoder(batch["obs"], batch["task"]))
by_hand = -(standard_normal_log_prob(out.z) - sum(s.sum(dim=(1, 2)) for s in out.log_scales))
by_hand = by_hand.mean() / (check_cfg.chunk * check_cfg.action_dim)
package = nll_per_dim(policy, batch, noise=False)
print(f"NLL per dim: by hand {by_hand.item():.12f}, package {package.item():.12f}")
assert torch.allclose(by_hand, package, atol=1e-10, rtol=0)
del policy

# %% [markdown]
# ## 3 · Train the AR-NF and the Gaussian-BC baseline
#
# Same windows, same context encoder, same optimiser (Adam, gradient clipping at 1.0, linear
# warm-up then cosine decay), same number of steps. The flow trains on dataset actions plus
# Gaussian noise of std 0.05 (it keeps the density from collapsing onto repeated actions).
# Each stage seed $s$ trains its own pair (initialisation, batches and noise from $s$), and
# NF-IQL of seed $s$ (notebook 03) starts from the AR-NF of seed $s$: a seed is one
# replication of the whole chain, so differences paired by seed compare trainings, not only
# sampling noise. Checkpoints go to `RUN_DIR/checkpoints/` (`..._s<seed>.pt`); a finished
# checkpoint is loaded instead of retrained, and an interrupted one resumes where it stopped,
# to the same result.

# %%
trained = {}
for name in folder.names:
    data = folder.data(name, il_cfg[name].val_fraction)  # one split (seed SEED) for every seed
    for seed in seeds[name]:
        for kind in il.KINDS:
            # inputs: what the run consumes; a checkpoint made from other data is trained afresh
            model, history = il.train_policy(kind, data, folder.flow_config(name), il_cfg[name],
                                             folder.checkpoint(series.IL_STEMS[kind], name, seed), seed,
                                             inputs=folder.inputs(name))
            trained[(name, kind, seed)] = dict(model=model, history=history, data=data)
            print(f"{name} {kind} seed {seed}: final val NLL {history['val_nll'][-1]:.3f} nats/dim")
            assert np.isfinite(history["val_nll"]).all()
shown = {name: seeds[name][0] for name in folder.names}  # the seed the figures below show

# %%
fig, axes = plt.subplots(1, len(folder.names), figsize=(5.5 * len(folder.names), 4), squeeze=False)
for ax, name in zip(axes[0], folder.names):
    for kind, colour in (("flow", "C0"), ("bc", "C1")):
        h = trained[(name, kind, shown[name])]["history"]
        ax.plot(h["step"], h["train_nll"], color=colour, alpha=0.5, label=f"{series.IL_ROWS[kind]} train")
        ax.plot(h["val_step"], h["val_nll"], color=colour, ls="--", label=f"{series.IL_ROWS[kind]} val")
    ax.set(title=f"{name}: NLL of action chunks (seed {shown[name]})", xlabel="gradient step",
           ylabel="NLL (nats per action dimension)")
    ax.legend(fontsize=8)
fig.tight_layout()
save_figure(fig, paths.figures / "02_nll_curves.png")
plt.show()

# %% [markdown]
# A lower NLL means the model puts more density on the demonstrated chunks, *all* of them:
# good and bad operators alike. That is exactly what imitation does, and why notebook 03 will
# re-weight the same likelihood by advantage.
#
# ## 4 · Where operators disagree
#
# Take a state from a clean-expert episode and, from every other episode of the same task, the
# state closest to it (standardised state distance). Their first actions, coloured by operator,
# show the spread the policy has to model. The flow's samples spread over those actions; the Gaussian puts one
# ellipse in the middle.

# %%
mw_name = next((n for n in folder.names if not folder.record(n).per_task), first)  # multitask, if run
data = trained[(mw_name, "flow", shown[mw_name])]["data"]
episodes = data.train_episodes  # ChunkDataset.episode indexes the training episodes
operators = np.array([episodes[e].attrs.get("operator", "?") for e in data.train.episode])
clean_steps = np.flatnonzero(operators == "clean")
anchor_pool = clean_steps if len(clean_steps) else np.arange(len(data.train.obs))
rng = np.random.default_rng(SEED)
anchors = rng.choice(anchor_pool, size=min(3, len(anchor_pool)), replace=False)
x = (data.train.obs - data.stats["mean"]) / data.stats["std"]
n_samples = 200
fig, axes = plt.subplots(1, len(anchors), figsize=(5 * len(anchors), 4.5), squeeze=False)
for ax, i in zip(axes[0], anchors):
    # one state per other episode of the task: its closest to the anchor (consecutive states of
    # one episode would otherwise fill the neighbourhood with a single operator)
    others = (data.train.task == data.train.task[i]) & (data.train.episode != data.train.episode[i])
    cand = np.flatnonzero(others)
    dist = np.linalg.norm(x[cand] - x[i], axis=1)
    best = {}
    for k in np.argsort(dist):
        best.setdefault(int(data.train.episode[cand[k]]), int(cand[k]))
    near = np.array(list(best.values())[:30], dtype=int)
    if len(near) == 0:
        continue
    for op in sorted(set(operators[near])):
        sel = near[operators[near] == op]
        ax.scatter(data.train.actions[sel, 0], data.train.actions[sel, 1], s=25, label=f"data: {op}")
    obs = np.repeat(data.train.obs[i : i + 1], n_samples, 0)
    task = np.repeat(data.train.task[i : i + 1], n_samples, 0)
    gen = torch.Generator().manual_seed(SEED)
    for kind, marker in (("flow", "."), ("bc", "x")):
        a = trained[(mw_name, kind, shown[mw_name])]["model"].act(obs, task, temperature=1.0, generator=gen)
        ax.scatter(a[:, 0, 0], a[:, 0, 1], s=6, marker=marker, alpha=0.35,
                   label=f"{series.IL_ROWS[kind]} samples (T=1)")
    task_name = [t for t, k in data.task_index.items() if k == data.train.task[i]][0]
    ax.set(title=f"{task_name}: first action of the chunk", xlabel="action dim 0 (dx, scaled)",
           ylabel="action dim 1 (dy, scaled)", xlim=(-1.1, 1.1), ylim=(-1.1, 1.1))
    ax.legend(fontsize=7)
fig.tight_layout()
save_figure(fig, paths.figures / "02_samples_vs_data.png")
plt.show()

# %% [markdown]
# ## 5 · Evaluation on held-out goal variations
#
# Every method is rolled out on the same held-out layouts with the same seeds: goal variations
# (MetaWorld) or placements (robosuite) that no training episode used, one per evaluation
# episode, taken from the benchmark record (`eval_ids`); the cell below prints them and checks
# them against the dataset's. The policy is asked for a chunk, all $H$ actions are executed,
# then it is asked again. An episode succeeds if the task is solved at any step before it ends
# (at the record's horizon, or the scale's cap, printed below). The flow samples at temperature
# `temperature` (stated in the table); BC acts with its mean.
#
# The scripted expert is a sanity row: it is what the clean operator of the data does.

# %%
for name in folder.names:  # the layouts come from the record: these are the ids rolled out
    record, e_cfg = folder.record(name), eval_cfg[name]
    held_out = record.eval_ids(e_cfg.episodes_per_task)
    seen = {ep.attrs["goal_id"] for ep in folder.dataset(name).episodes}
    assert not seen & set(held_out), f"{name}: an evaluation layout is in the training data"
    steps = min(e_cfg.max_steps or record.horizon, record.horizon)  # the scale's cap, if any, first
    ids = f"{held_out[0]}" if len(held_out) == 1 else f"{held_out[0]}-{held_out[-1]}"
    print(f"{name}: held-out layouts {ids} ({len(held_out)} per task; the training "
          f"data used {min(seen)}-{max(seen)}); episodes end after {steps} steps")

# %%
for name in folder.names:
    for seed in seeds[name]:  # each seed's own networks, sampled (the flow) with that seed
        for kind, temp in (("flow", temperature), ("bc", 0.0)):
            evaluator.evaluate_model(name, series.IL_ROWS[kind], trained[(name, kind, seed)]["model"], temp, seed,
                                     source=(folder.checkpoint(series.IL_STEMS[kind], name, seed), "policy"))
    record = folder.record(name)
    first = folder.run_seeds(name)[0]  # the expert acts without noise: one run, under the first seed
    if record.expert_policy is not None and first in seeds[name]:  # memoryless experts (MetaWorld)
        evaluator.evaluate(name, series.EXPERT, record.expert_policy(folder.dataset(name).tasks),
                           first, chunk=1)
    evaluator.release(name)
results = evaluator.save_results()
if folder.reference:  # a replay of the reference's first episodes: how many outcomes match
    replayed = replay.check_run_folder(folder)

# %% [markdown]
# ## 6 · The tables
#
# MetaWorld is shaped like the paper's Table 1 (difficulty groups of Seo et al. 2022 and their
# unweighted mean); robosuite like Table 4 (one column per task). Each cell is the success rate
# over the seed-pooled episodes with its Wilson 95% interval (a normal interval for the mean of
# group means); `episodes` is the total behind the row.

# %%
order = [series.EXPERT, series.BC, series.IL]
tables = folder.write_tables(results, lambda b: f"IL results, {b.title}, scale {SCALE}, "
                            f"AR-NF temperature {temperature}", order)

# %%
fig = plots.success_figure(results, order)
save_figure(fig, paths.figures / "02_success.png")
plt.show()

# %% [markdown]
# ## 7 · What we measured, and checks
#
# The summary below is also written to `RUN_DIR/results/il_summary.json` (wall time, final NLL,
# success per group) for the report of notebook 07.

# %%
summary = {"scale": SCALE, "seed": SEED, "temperature": temperature, "stage_wall_s": folder.wall_s,
           "torch_threads": torch.get_num_threads(),
           "il_config": {name: cfg.to_dict() for name, cfg in il_cfg.items()},
           # IL and BC trained per stage seed (the report's `runs` column reads it: series.seed_kind)
           "per_seed_training": True,
           "train": {f"{name}/{kind}/s{seed}": dict(final_val_nll=t["history"]["val_nll"][-1],
                                                    final_train_nll=t["history"]["train_nll"][-1])
                     for (name, kind, seed), t in trained.items()},
           "groups": folder.summaries(results), "inputs": folder.consumed}
summary = folder.save_summary(summary, keep=("train",))  # other seeds' entries (a job's share) stay
print(json.dumps(summary["train"], indent=1))
print(f"stage wall time {summary['stage_wall_s'] / 60:.1f} min")

for benchmark in results:
    for method, per_seed in results[benchmark].items():
        for counts in per_seed.values():
            assert all(c["episodes"] > 0 for c in counts.values()), (benchmark, method)
# (a cluster job of stage seed 1 or 2 has no expert row, which is seed 0's: the whole notebook checks)
if SCALE != "smoke" and "metaworld" in results and series.EXPERT in summary["groups"]["metaworld"]:
    s = summary["groups"]["metaworld"]
    flow_mean = s[series.IL]["Mean"]["mean"]
    expert_mean = s[series.EXPERT]["Mean"]["mean"]
    print(f"MetaWorld mean success: AR-NF IL {flow_mean:.3f}, expert {expert_mean:.3f}")
    # A trained policy must be far above random (0.00-0.02 on MT50) and no better than the expert.
    assert 0.05 < flow_mean <= expert_mean + 0.05

# %% [markdown]
# ## Summary
#
# - Eq. 6 is the mean negative log-likelihood of whole chunks, computed in one parallel pass
#   per block; the package's loss equals the hand-built one.
# - Both policies imitate *everybody* in the data. The flow can represent the spread of the
#   operators' actions at a state, the Gaussian cannot; whether that helps success depends on
#   how the modes differ (a multimodal sample is only useful if each mode is a good action).
# - Success is measured on goal variations the policy never saw, with counts and intervals.

# %% [markdown]
# **Check your understanding**
#
# **Q1.** The validation NLL keeps falling while the success rate stays flat. How can both be
# true?
#
# <details><summary>Answer</summary>
#
# The NLL measures how much density the policy puts on *all* demonstrated chunks, those of the
# noisy and sloppy operators included. Fitting them better is better imitation, not better
# acting: the policy can become a more faithful copy of a mixture that succeeds only half of the
# time. Success also depends on states the data never shows (small errors compound once the
# policy drifts), which no likelihood on dataset chunks sees.
#
# </details>
#
# **Q2.** Why is the evaluation run on goal variations that no training episode used, and
# why is the whole chunk executed before the policy is asked again?
#
# <details><summary>Answer</summary>
#
# Held-out layouts measure whether the policy generalises, not whether it memorised the
# training layouts (a MetaWorld task is deterministic given its goal variation, so replaying a
# memorised episode would score). Executing all $H$ actions is the protocol of the paper's
# chunked policies: the chunk is the unit the policy models, and re-planning after every step
# would evaluate a different controller.
#
# </details>
#
# **Q3.** A smoke table reads 0.000 [0.00, 0.49]. What does the interval say, and why a Wilson
# interval rather than $\hat p \pm 1.96\sqrt{\hat p(1-\hat p)/n}$?
#
# <details><summary>Answer</summary>
#
# With a handful of episodes, no success is compatible with a true rate anywhere up to about
# one half: the smoke numbers measure nothing about the method, only that the code runs. The
# normal interval collapses to $[0, 0]$ at $\hat p = 0$ (its width is $\sqrt{\hat p(1-\hat p)}$),
# claiming certainty from a few episodes; the Wilson interval stays honest at small $n$ and at
# rates near 0 or 1.
#
# </details>

# %% [markdown]
# ## Exercises
#
# Worked solutions: `notebooks/solutions/02_solutions.ipynb`. Each code cell below checks
# your answer once you replace `None` by it.
#
# **Exercise 2.1** At temperature $T$ the flow acts with $\mathbf a = F^{-1}(T\mathbf z)$,
# $\mathbf z\sim\mathcal N(0, I)$, so $T = 0$ returns one chunk per state, the image of the
# latent's mode. For the first anchor state of section 4 (`anchors[0]`, the multitask
# dataset's flow), compute $\log\pi(\mathbf a_{T=0}\mid c)/(Hd)$, the log-density per action
# dimension of that chunk. Is it above the mean of the same quantity over $T = 1$ samples, and
# must the image of $\mathbf z = 0$ be the most likely chunk? (Lite: evaluate the flow at
# $T = 0$ and $T = 1$ on the held-out layouts. Which is better, and why might the answer differ
# for a Gaussian policy, whose $T = 0$ is its mean?)

# %%
# Exercise 2.1: your answer
answer_2_1 = None
if answer_2_1 is not None:  # self-check
    flow_policy, i = trained[(mw_name, "flow", shown[mw_name])]["model"], anchors[0]
    obs0, task0 = torch.as_tensor(data.train.obs[i:i + 1]), torch.as_tensor(data.train.task[i:i + 1])
    with torch.no_grad():
        chunk0 = torch.as_tensor(flow_policy.act(obs0, task0, temperature=0.0))
        per_dim = flow_policy.log_prob(obs0, task0, chunk0).item() / chunk0[0].numel()
    assert abs(answer_2_1 - per_dim) < 1e-4, "score the T = 0 chunk with the flow's log_prob, per H * d"
    print("correct")

# %% [markdown]
# **Exercise 2.2** What share of the multitask dataset's training windows (`data.train`, one
# per start step) comes from the clean operator's episodes? (Lite: train the flow on those
# episodes only, `prepare.restrict(data, lambda ep: ep.attrs["operator"] == "clean")`, and
# evaluate it. Does success go up or down, and what does that say about the value of the rest
# of the data?)

# %%
# Exercise 2.2: your answer
answer_2_2 = None
if answer_2_2 is not None:  # self-check
    window_ops = np.array([data.train_episodes[e].attrs["operator"] for e in data.train.episode[data.train.starts]])
    assert abs(answer_2_2 - np.mean(window_ops == "clean")) < 1e-9, \
        "data.train.episode[data.train.starts] names each window's episode in data.train_episodes"
    print("correct")

# %% [markdown]
# **Exercise 2.3** Which operator's validation chunks (`data.val`, no training noise) does the
# multitask flow find most surprising, i.e. has the highest mean NLL per dimension? Give its
# name, and explain the order of the operators.

# %%
# Exercise 2.3: your answer
answer_2_3 = None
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
