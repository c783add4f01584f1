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
# # Solutions · 00 Offline data
#
# Worked solutions to the exercises of notebook 00, with the notebook's own self-checks. It
# reads the MetaWorld dataset that notebook 00 writes to `DATA_DIR/<SCALE>/`, so run that
# notebook first at the same scale.

# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"

# %%
import numpy as np

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from romanflow_lite.datasets import load_dataset
from romanflow_lite.hubl import mc_returns
from romanflow_lite.sim import collect
from romanflow_lite.sim.benchmarks import METAWORLD

mw = load_dataset(collect.existing_dataset(DATA_DIR, SCALE, METAWORLD.name), progress=False)
GAMMA = 0.99  # notebook 00's discount for the returns of section 4
print(f"{len(mw.episodes)} MetaWorld episodes, {mw.num_steps} steps")

# %% [markdown]
# ## Exercise 0.1
#
# Filtered BC trains on the steps of the successful episodes only. Count them and divide by
# all steps. Successful episodes stop at their first success, failures run to the time limit,
# so a success is shorter on average than a failure and the kept share of *steps* is smaller
# than the share of *episodes*: the filter throws away more of the data than the success rate
# suggests.

# %%
lengths = np.array([len(ep) for ep in mw.episodes])
succeeded = np.array([ep.succeeded for ep in mw.episodes])
answer_0_1 = lengths[succeeded].sum() / lengths.sum()
print(f"filtered BC keeps {answer_0_1:.1%} of the steps and {succeeded.mean():.1%} of the episodes; "
      f"mean length: successes {lengths[succeeded].mean():.0f} steps, "
      f"failures {lengths[~succeeded].mean() if (~succeeded).any() else float('nan'):.0f}")

# Exercise 0.1: the notebook's self-check
if answer_0_1 is not None:  # self-check
    kept = sum(len(ep) for ep in mw.episodes if ep.succeeded)
    assert abs(answer_0_1 - kept / sum(len(ep) for ep in mw.episodes)) < 1e-9, \
        "count the steps (len(ep)) of the successful episodes, over the steps of all episodes"
    print("correct")

# %% [markdown]
# ## Exercise 0.2
#
# The reward is 1 at the success step only and the episode ends there, so the discounted sum
# from step 0 has one term: $G_0 = \gamma^{T-1}$ for an episode of $T$ steps that succeeds at
# its last one. A failure collects no reward, $G_0 = 0$. The mean over all episodes weighs
# the success rate by how fast the successes come.

# %%
answer_0_2 = float(np.mean(np.where(succeeded, GAMMA ** (lengths - 1.0), 0.0)))
print(f"mean G_0 = {answer_0_2:.4f} (success rate {succeeded.mean():.3f}: a success at step T "
      f"counts {GAMMA}^(T-1))")

# Exercise 0.2: the notebook's self-check
if answer_0_2 is not None:  # self-check
    expected = np.mean([mc_returns(ep.rewards, ep.dones, GAMMA)[0] for ep in mw.episodes])
    assert abs(answer_0_2 - expected) < 1e-6, \
        "a success at step T (its length, counting from 1) is worth GAMMA ** (T - 1); a failure 0"
    print("correct")
