# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: tags,-all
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
# # 00 · Offline data: mixed-quality demonstrations
#
# **Prerequisites:** none in the series; Python and NumPy, and the words of an MDP (state,
# action, reward, episode, discount).
#
# **Time:** smoke under 1 min, lite about 10 min on the 2-core CPU
#
# RoMAN-Flow is an **offline** RL method: it never interacts with the simulator while it learns.
# Everything it knows comes from a fixed dataset of trajectories, and what it can learn depends
# on what is in that dataset. The paper uses public datasets (LeRobot's MetaWorld-MT50 and
# RoboMimic's multi-human data); this project cannot download them, so it makes its own, on the
# CPU, from the scripted experts that ship with MetaWorld and the waypoint experts in
# `romanflow_lite.sim.robosuite_tasks`.
#
# **What you will learn**
#
# - how scripted experts become *operators* of different proficiency (clean, noisy,
#   epsilon-random, sloppy, mis-calibrated), and why most of the perturbation happens *inside*
#   episodes;
# - why a per-task calibration is needed to get a mix of successes and failures on every task;
# - how the sparse reward and the `done` flag are built, and why the env's dense reward is kept
#   for analysis only;
# - what the resulting data look like: success per operator and difficulty group, returns and
#   episode lengths, and frames of a good and a bad episode.
#
# **Why mixed quality.** If every demonstration were perfect, plain imitation (notebook 02)
# would be the right answer and a critic would have nothing to add. If every *episode* were
# either all good or all bad, "clone the successful episodes" would do as well as any critic
# (a prototype on 8 MetaWorld tasks with 25 % clean episodes found exactly that: cloning the
# successful episodes reached 0.64 success, plain cloning 0.38, every advantage-weighted variant less).
# Offline RL earns its keep when good and bad action chunks share an episode and only the
# reward, propagated back by a critic, tells them apart. The recipe below is built for that.

# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"  # datasets live at DATA_DIR/<SCALE>/...

# %%
import matplotlib
import matplotlib.pyplot as plt
import numpy as np

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL=egl before mujoco is imported)
from matplotlib.patches import Patch

from romanflow_lite.config import CollectConfig, check_scale
from romanflow_lite.datasets import load_dataset
from romanflow_lite.hubl import mc_returns
from romanflow_lite.sim import collect
from romanflow_lite.sim.benchmarks import METAWORLD, ROBOSUITE, benchmark
from romanflow_lite.base.files import run_paths, write_csv
from romanflow_lite.tools.plots import save_figure
from romanflow_lite.base.results import wilson_interval

check_scale(SCALE)
# each benchmark record holds its own episode counts and calibration budget at every scale
cfg = {b.name: b.config(CollectConfig, SCALE, seed=SEED) for b in (METAWORLD, ROBOSUITE)}
paths = run_paths(RUN_DIR)
for name, c in cfg.items():
    print(f"{name}: {c}")

# %% [markdown]
# ## 1. Operators
#
# Each episode is played by one operator. All operators query the same scripted expert at
# every step; they differ in what they do with its action (strength multiplier $k = 1$ shown;
# the calibration below scales $k$ per task):
#
# | operator | share | behaviour |
# |---|---|---|
# | clean  | 10 % | the expert's action |
# | gauss  | 15 % | expert + $\mathcal N(0, \sigma^2)$, $\sigma = 0.5k$ |
# | eps    | 20 % | a uniform random action with probability $\varepsilon = 0.25k$ per step |
# | sloppy | 40 % | random-action segments of 10-40 steps, one starting with probability $p = 0.03k$ per step |
# | miscal | 15 % | the expert sees object and goal positions shifted by one offset $\sim\mathcal N(0, s^2)$ per episode, $s = 0.03k$ m |
#
# The clean share is small and the two largest shares (eps, sloppy) perturb *within* an
# episode. The timelines below run each operator against a stand-in expert for 200 steps and
# mark the steps where its action departs from the expert's.

# %%
class StandInExpert:
    """A fixed action: enough to see when an operator departs from its expert."""

    def reset(self):
        pass

    def act(self, obs):
        return np.zeros(METAWORLD.action_dim, np.float32)


see = collect.shift_positions(METAWORLD.miscal_slices("reach"))
obs0 = np.zeros(METAWORLD.make_env("reach").obs_dim)
fig, ax = plt.subplots(figsize=(9, 2.8))
for row, kind in enumerate(collect.OPERATORS):
    op = collect.Operator(kind, collect.operator_param(kind, 1.0), StandInExpert(), METAWORLD.action_dim,
                          np.random.default_rng(SEED + row), see)
    op.reset()
    mask = np.array([op.act(obs0)[1] for _ in range(METAWORLD.horizon)])
    ax.imshow(mask[None], aspect="auto", cmap="Reds", vmin=0, vmax=1,
              extent=(0, METAWORLD.horizon, row + 0.4, row - 0.4))
    ax.text(METAWORLD.horizon + 2, row, f"{mask.mean():.0%}", va="center", fontsize=8)
ax.set_yticks(range(len(collect.OPERATORS)), collect.OPERATORS)
ax.set_ylim(len(collect.OPERATORS) - 0.5, -0.5)
ax.set_xlabel("time in the episode (env steps)")
ax.set_title("Steps where the operator departs from the expert (red), strength k = 1")
fig.tight_layout()
save_figure(fig, paths.figures / "00_operator_timelines.png")
plt.show()

# %% [markdown]
# ## 2. Calibrate and generate (or load)
#
# No single perturbation strength gives mixed success on every task: `reach` shrugs off
# $\sigma = 1$ Gaussian noise while `assembly` collapses at $\sigma = 0.5$. So each task gets its
# own multiplier $k$, found by a short bisection on $\log k$ over training goal ids only, with
# the same seeds at every probe (common random numbers). The target is an overall success of
# about 50 % per task. The strengths are cached in `DATA_DIR/<SCALE>/metaworld_calibration.json`.
#
# **Rewards.** The RL reward is sparse: $r_t = 1$ and $d_t = 1$ at the first success step, where
# the episode ends; an episode that runs into the time limit (200 steps MetaWorld, 500 robosuite)
# ends with $d = 0$, because the future after a time limit is unknown, not worthless. The
# env's dense reward is stored too, for analysis only; section 4 shows why.
#
# The generation below is skipped when the dataset file already exists (delete it, or run
# `python -m romanflow_lite.sim.collect metaworld --scale SCALE --force`, to regenerate).

# %%
collect.collect_benchmark(METAWORLD.name, cfg[METAWORLD.name], DATA_DIR, SCALE)
mw_path = collect.dataset_path(DATA_DIR, SCALE, METAWORLD.name)
mw_tasks = collect.dataset_tasks(METAWORLD.name, cfg[METAWORLD.name])
mw = load_dataset(mw_path)
assert mw.attrs["env"] == METAWORLD.name and mw.tasks == sorted(mw_tasks)
assert mw.attrs["env_args"]["env_kwargs"]["tasks"] == mw_tasks  # robomimic's env_args (parsed)
assert len(mw.episodes) == len(mw_tasks) * cfg[METAWORLD.name].episodes_per_task
assert all(ep.attrs["goal_id"] in METAWORLD.train_ids(None) for ep in mw.episodes), "training goals only"
print(f"{mw_path}: {len(mw.episodes)} episodes, {mw.num_steps} steps, obs keys {mw.obs_keys}")

# %% [markdown]
# The robosuite stand-ins for RoboMimic MH (Lift, Can, Square) use the same operators and
# calibration; each robosuite step costs about ten MetaWorld steps, so the smoke scale plays
# only a few Lift episodes. The number of episodes is set per task (the record's `CollectConfig`
# entries, `"<scale>/<task>"`; the cell below prints each task's, checked against the file):
# Square's policies need many more placements to learn where its handle is (`data/findings.md`,
# "Square: where the learned policies fail"), and Can more than Lift ("Can from 150 episodes").

# %%
robo_cfg = cfg[ROBOSUITE.name]
collect.collect_benchmark(ROBOSUITE.name, robo_cfg, DATA_DIR, SCALE)
robo = {}
for name in ROBOSUITE.dataset_names(robo_cfg.tasks):  # "robosuite/lift", ...: one file per task
    path = collect.dataset_path(DATA_DIR, SCALE, name)
    robo[name] = load_dataset(path)
    # a task may have its own count: the record's "<scale>/<task>" entry
    task = robo[name].tasks[0]
    assert len(robo[name].episodes) == ROBOSUITE.for_task(robo_cfg, SCALE, task).episodes_per_task
    print(f"{path}: {len(robo[name].episodes)} episodes, {robo[name].num_steps} steps")
robo_episodes = [ep for ds in robo.values() for ep in ds.episodes]

# %% [markdown]
# Every stored episode obeys the reward contract: at most one success flag, on the last step,
# with $r = d = 1$ there; otherwise the episode lasted the full horizon with $d = 0$ throughout.

# %%
for ep in mw.episodes + robo_episodes:
    horizon = benchmark(ep.attrs["env"]).horizon
    s = ep.success.astype(bool)
    assert s.sum() <= 1 and (s[-1] or len(ep) == horizon)
    assert np.array_equal(ep.rewards, s.astype(np.float32)) and np.array_equal(ep.dones, s.astype(np.uint8))
print("reward / done contract holds for", len(mw.episodes) + len(robo_episodes), "episodes")

# %% [markdown]
# ## 3. What is in the data
#
# The summary table (one row per task and operator, plus an `all` row per task) is the declared
# output of this notebook: `RUN_DIR/tables/00_dataset_summary.csv`.

# %%
group_of = {t: METAWORLD.group_of(t) for t in mw.tasks}
rows = collect.summary_rows(mw.episodes, METAWORLD.name, group_of)
rows += collect.summary_rows(robo_episodes, ROBOSUITE.name)
write_csv(paths.tables / "00_dataset_summary.csv", rows)
print(collect.format_success_table(collect.success_table(mw.episodes)))
if robo_episodes:
    print()
    print(collect.format_success_table(collect.success_table(robo_episodes)))


# %%
def rate(episodes):
    """(success rate, Wilson 95% half-widths below/above, n)."""
    n, s = len(episodes), sum(ep.succeeded for ep in episodes)
    lo, hi = wilson_interval(s, n)
    p = s / n if n else float("nan")
    return p, (p - lo, hi - p), n


fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), gridspec_kw={"width_ratios": [3, 2]})
mw_groups = METAWORLD.groups_of(mw.tasks)  # the difficulty groups, restricted to the data's tasks
groups = list(mw_groups)
width = 0.8 / len(collect.OPERATORS)
for j, op in enumerate(collect.OPERATORS):
    stats = [rate([e for e in mw.episodes if e.attrs["operator"] == op and group_of[e.attrs["task"]] == g])
             for g in groups]
    x = np.arange(len(groups)) + (j - (len(collect.OPERATORS) - 1) / 2) * width
    axes[0].bar(x, [s[0] for s in stats], width, yerr=np.array([s[1] for s in stats]).T, capsize=2, label=op)
axes[0].set_xticks(range(len(groups)), [f"{g}\n({len(mw_groups[g])} of {len(METAWORLD.groups[g])} tasks)"
                                        for g in groups])
axes[0].set_xlabel("difficulty group (tasks in the data, of the group's)")
axes[0].set_ylabel("episode success rate")
axes[0].set_ylim(0, 1.05)
axes[0].set_title("MetaWorld: success per operator and group (95% Wilson)")
axes[0].legend(fontsize=8, ncol=5, loc="upper center")
per_task = [rate([e for e in mw.episodes if e.attrs["task"] == t])[0] for t in mw.tasks]
axes[1].hist(per_task, bins=np.linspace(0, 1, 11), color="tab:gray", edgecolor="k")
axes[1].axvspan(0.3, 0.7, color="tab:green", alpha=0.15, label="target band 30-70 %")
axes[1].set_xlabel("per-task success rate (all operators)")
axes[1].set_ylabel("number of tasks")
axes[1].set_title(f"MetaWorld: {len(mw.tasks)} tasks")
axes[1].legend(fontsize=8)
fig.tight_layout()
save_figure(fig, paths.figures / "00_success_by_operator_group.png")
plt.show()

# %% [markdown]
# The calibrated strengths tell which tasks are robust: a large $k$ means the operators had to
# be pushed hard before the expert started to fail.

# %%
strengths = {ep.attrs["task"]: ep.attrs["strength"] for ep in mw.episodes}
order = sorted(strengths, key=strengths.get)
colors = {g: c for g, c in zip(METAWORLD.groups, ["tab:green", "tab:blue", "tab:orange", "tab:red"]) if g in mw_groups}
fig, ax = plt.subplots(figsize=(11, 3.4))
ax.bar(range(len(order)), [strengths[t] for t in order], color=[colors[group_of[t]] for t in order])
ax.set_yscale("log")
ax.set_xticks(range(len(order)), order, rotation=90, fontsize=7)
ax.set_xlabel("MetaWorld task")
ax.set_ylabel("strength multiplier k (log)")
ax.set_title("Calibrated perturbation strength per MetaWorld task")
ax.legend(handles=[Patch(color=c, label=g) for g, c in colors.items()], fontsize=8)
fig.tight_layout()
save_figure(fig, paths.figures / "00_calibrated_strength.png")
plt.show()

# %% [markdown]
# ## 4. Returns and episode lengths
#
# With the sparse reward the Monte Carlo return at the start of an episode is
# $G_0 = \gamma^{T-1}$ for a success at step $T$ and 0 for a failure: faster successes are worth
# more, so the return also grades the successful episodes. The dense reward tells a different
# story: a failure that hovers near the goal for 200 steps can collect more dense reward than a
# quick success, which is why the dense reward is never paired with done-at-success here.

# %%
GAMMA = 0.99
fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
for name, eps in [("MetaWorld", mw.episodes), ("robosuite", robo_episodes)]:
    if not eps:
        continue
    good = [e for e in eps if e.succeeded]
    axes[0].hist([len(e) for e in good], bins=20, alpha=0.6, label=f"{name} successes ({len(good)})")
    axes[1].hist([mc_returns(e.rewards, e.dones, GAMMA)[0] for e in eps], bins=20, alpha=0.6, label=name)
ok = [e.dense_rewards.sum() for e in mw.episodes if e.succeeded]
bad = [e.dense_rewards.sum() for e in mw.episodes if not e.succeeded]
axes[2].hist([ok, bad], bins=20, label=[f"successes ({len(ok)})", f"failures ({len(bad)})"])
axes[0].set(xlabel="episode length at first success (steps)", ylabel="episodes",
            title="Steps to success")
axes[1].set(xlabel=f"sparse return G_0 (gamma = {GAMMA})", ylabel="episodes",
            title="Sparse-reward return")
axes[2].set(xlabel="dense return (sum of env reward)", ylabel="episodes",
            title="MetaWorld dense return (analysis only)")
for ax in axes:
    ax.legend(fontsize=8)
fig.tight_layout()
save_figure(fig, paths.figures / "00_returns_lengths.png")
plt.show()
if ok and bad:
    print(f"mean dense return: successes {np.mean(ok):.0f}, failures {np.mean(bad):.0f}")

# %% [markdown]
# ## 5. A good and a bad episode
#
# Frames are not stored in the dataset: MetaWorld is deterministic given the goal variation, so
# replaying an episode's stored actions reproduces it exactly, and we render the replay (EGL,
# corner camera turned upright). The replay doubles as a check of the data: its observations
# must equal the stored ones.

# %%
wins = [e for e in mw.episodes if e.succeeded]
fails = [e for e in mw.episodes if not e.succeeded]
# prefer one task with both a clean success and a failure; else any success and any failure
both = [t for t in mw.tasks if any(e.attrs["task"] == t and e.attrs["operator"] == "clean" for e in wins)
        and any(e.attrs["task"] == t for e in fails)]
if both:
    good = next(e for e in wins if e.attrs["task"] == both[0] and e.attrs["operator"] == "clean")
    bad = next(e for e in fails if e.attrs["task"] == both[0])
else:
    good, bad = (wins or mw.episodes)[0], (fails or mw.episodes)[-1]
render_envs = {}
fig, axes = plt.subplots(2, 5, figsize=(12, 5.4))
for row, ep in enumerate([good, bad]):
    name = ep.attrs["task"]
    if name not in render_envs:
        render_envs[name] = METAWORLD.make_env(name, render=True, size=160)
    env_ep = render_envs[name]
    steps = np.linspace(0, len(ep), 5).astype(int)
    next_obs, success, frames = collect.replay(env_ep, ep.attrs["goal_id"], ep.actions, frames_at=steps)
    assert np.allclose(next_obs, ep.next_obs["state"], atol=1e-4), "replay differs from the stored episode"
    assert np.array_equal(success, ep.success)
    assert len(frames) == 5 and frames[0].shape == (160, 160, 3) and frames[0].dtype == np.uint8
    for col, (t, frame) in enumerate(zip(steps, frames)):
        axes[row, col].imshow(frame)
        axes[row, col].set_title(f"after {t} steps", fontsize=9)
        axes[row, col].axis("off")
    verdict = "success" if ep.succeeded else "failure"
    axes[row, 0].text(-0.1, 0.5, f"{ep.attrs['operator']}\n{verdict}", transform=axes[row, 0].transAxes,
                      ha="right", va="center", fontsize=10)
label = lambda e: f"{e.attrs['task']}, {e.attrs['operator']} {'success' if e.succeeded else 'failure'}"  # noqa: E731
fig.suptitle(f"Replayed from the dataset: {label(good)} (top) vs {label(bad)} (bottom)")
fig.tight_layout()
save_figure(fig, paths.figures / "00_good_bad_frames.png")
plt.show()

# %% [markdown]
# ## 6. Conclusion
#
# - Every task's data mixes successes and failures: the per-task strength pushes most tasks
#   into the 30-70 % band, and the table above reports what was achieved per task and operator.
# - Good and bad behaviour sit side by side *within* episodes (sloppy and epsilon operators
#   are 60 % of the data). An episode label cannot separate them; a per-chunk value estimate can.
#   That is the opening NF-IQL's prefix critics (notebook 03) are meant to use.
# - The clean expert is only 10 % of the episodes, so "clone the successful episodes" throws
#   away most of the data, and plain imitation (notebook 02) averages good and bad actions.
# - The reward is sparse and the episode ends at first success; the time limit is not a
#   terminal. Faster successes have higher discounted return.
#
# Next: notebook 01 builds the AR-NF likelihood from scratch; notebook 02 fits it to these
# action chunks.
#
# **Where the series tests the premise.** That cloning only the successful episodes throws data
# away, and that a critic can use it instead, is the reason for offline RL here. Notebook 03
# trains filtered BC (a Gaussian MLP on the successful episodes only) beside NF-IQL on the same
# data, notebook 04 sets NF-IQL + HUBL against it, and both end with what the committed lite
# reference found, and why. On MetaWorld the success filter beat the critic: at the lite scale
# the critic's weights hardly tell the clean operator's chunks from the rest, so NF-IQL stays
# close to plain imitation, while the AR-NF trained on the success labels themselves (a probe)
# does as well as filtered BC, so the policy class is not what limits it. On robosuite the
# Gaussian MLPs fail, filtered BC included, so there the comparison measures the policy class,
# not the success label. The cell below prints the reference's numbers.

# %%
from IPython.display import Markdown, display

from romanflow_lite.tools import report

# the committed lite reference, at any SCALE of this notebook: its numbers, not typed here
probes = report.load_probes("lite")
for ref in report.load_reference("lite"):
    for b in report.benchmarks_of(ref):
        display(Markdown(f"**{benchmark(b).title}**\n\n" + report.findings_table(ref, b, "hubl") + "\n"
                         + " ".join(report.stage_findings(ref, b, "nfiql", probes))))

# %% [markdown]
# **Check your understanding**
#
# **Q1.** An episode that runs into the time limit ends with $d = 0$, one that succeeds with
# $d = 1$. What would go wrong if the time limit also set $d = 1$?
#
# <details><summary>Answer</summary>
#
# $d = 1$ tells the critic that nothing follows: the bootstrap term
# $\gamma\,(1-d)\,V(s')$ vanishes and the target of the last step is its reward, 0. The
# critic would learn that the states where slow episodes happen to be cut off are worth
# nothing, although the task could still be solved from them. With $d = 0$ the target
# bootstraps from $V(s')$, which is what an unknown future calls for.
#
# </details>
#
# **Q2.** Why does each task get its own perturbation strength $k$ instead of one noise level
# for all tasks?
#
# <details><summary>Answer</summary>
#
# Tasks differ in how much perturbation their expert tolerates (`reach` shrugs off noise that
# ruins `assembly`). One level would give some tasks only successes and others only failures,
# and a task with a single outcome teaches a critic nothing about which chunks are better.
# The bisection on $\log k$ aims every task at about 50 % success.
#
# </details>
#
# **Q3.** Suppose every episode were either played cleanly throughout or perturbed throughout.
# What could a per-chunk critic add over cloning the successful episodes?
#
# <details><summary>Answer</summary>
#
# Little: the episode's outcome would already label every chunk in it, so filtering episodes
# by success selects the good chunks and nothing else. A critic earns its keep only when good
# and bad chunks share an episode (the eps and sloppy operators), because then the outcome
# label is wrong for part of the episode and only a value estimate per chunk can tell them
# apart.
#
# </details>

# %% [markdown]
# ## Exercises
#
# Worked solutions: `notebooks/solutions/00_solutions.ipynb`. Each code cell below checks
# your answer once you replace `None` by it.
#
# **Exercise 0.1** Filtered behaviour cloning keeps only the successful episodes. What share of
# the MetaWorld dataset's environment steps does it keep (steps of successful episodes over
# all steps of `mw`)? Is it larger or smaller than the share of successful *episodes*, and why?

# %%
# Exercise 0.1: your answer
answer_0_1 = None
if answer_0_1 is not None:  # self-check
    kept = sum(len(ep) for ep in mw.episodes if ep.succeeded)
    assert abs(answer_0_1 - kept / sum(len(ep) for ep in mw.episodes)) < 1e-9, \
        "count the steps (len(ep)) of the successful episodes, over the steps of all episodes"
    print("correct")

# %% [markdown]
# **Exercise 0.2** With the sparse reward, the return at the first step of an episode is
# $G_0 = \gamma^{T-1}$ for a success at step $T$ and 0 for a failure. Compute the mean $G_0$
# over all MetaWorld episodes at `GAMMA` from this formula alone, without `mc_returns`.

# %%
# Exercise 0.2: your answer
answer_0_2 = None
if answer_0_2 is not None:  # self-check
    expected = np.mean([mc_returns(ep.rewards, ep.dones, GAMMA)[0] for ep in mw.episodes])
    assert abs(answer_0_2 - expected) < 1e-6, \
        "a success at step T (its length, counting from 1) is worth GAMMA ** (T - 1); a failure 0"
    print("correct")
