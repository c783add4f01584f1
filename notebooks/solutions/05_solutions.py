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
# # 05 · Solutions: one-step distillation
#
# Worked solutions to the exercises of notebook 05, each followed by the self-check the
# notebook runs. Run notebook 05 first with the same `RUN_DIR`, `SCALE` and `DATA_DIR`: this
# loads its teacher and student checkpoints and reads its results file. Exercise 5.2 trains
# one more student, as long as one of notebook 05's (seconds at smoke), into the run's
# checkpoints folder under its own tag, so it is trained once. At smoke scale the models have
# trained for a few dozen steps, so the numbers only exercise the method; read them at lite or
# above.

# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"
BENCHMARKS = ["metaworld", "robosuite"]
TEMPERATURE = None
TORCH_THREADS = 2

# %% [markdown]
# ## The notebook's variables
#
# The exercises use notebook 05's first multitask dataset `name0`, its first seed `seed0`,
# that seed's teacher `teacher0` and main student (`runs[(name0, seed0, "main")]`), the
# distillation settings `cfg0`, section 3's batch `b0`, its contexts `ctx0`, the data
# branch's latents `z_data` and their statistics `branch_stats`, and the teacher's sampling
# `temperature`. They are rebuilt here as the notebook builds them.

# %%
import time

import numpy as np
import torch

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from romanflow_lite import distill, policies, series, trainer
from romanflow_lite.base import results as res
from romanflow_lite.config import DistillConfig, ILConfig
from romanflow_lite.evaluator import Evaluator
from romanflow_lite.run_folder import RunFolder
from romanflow_lite.sim.benchmarks import result_groups

folder = RunFolder("05", SCALE, SEED, RUN_DIR, DATA_DIR, BENCHMARKS, threads=TORCH_THREADS)
temperature = folder.temperature(TEMPERATURE)
name0 = next((n for n in folder.names if not folder.record(n).per_task), folder.names[0])
seed0 = folder.seeds(name0)[0]
data_of = {name0: folder.data(name0, folder.config(ILConfig, name0).val_fraction)}
data0, cfg0 = data_of[name0], folder.config(DistillConfig, name0)
teacher0 = policies.load(folder, series.NFIQL, name0, seed0)
teachers = {(name0, seed0): teacher0}
runs = {(name0, seed0, "main"): {"policy": policies.load(folder, series.STUDENT, name0, seed0, teacher=teacher0)}}

n_z = min(len(data0.train), {"smoke": 512, "lite": 4000, "full": 4000}[SCALE])
b0 = data0.train.sample(n_z, np.random.default_rng(SEED))
with torch.no_grad():
    ctx0 = teacher0.encoder(b0["obs"], b0["task"])
    z_data = distill.data_trajectory(teacher0.flow, b0["actions"], ctx0, torch.Generator().manual_seed(SEED)).z


def rms(z):  # the RMS entry of each chunk, as section 3 has it
    return z.pow(2).mean(dim=(1, 2)).sqrt().numpy()


branch_stats = {"data_rms_mean": float(rms(z_data).mean())}
print(f"{name0}, seed {seed0}: {len(b0['actions'])} chunks in section 3's batch; data-branch mean RMS "
      f"{branch_stats['data_rms_mean']:.4f}; teacher temperature {temperature}; prior T_p {cfg0.prior_temperature}")


def action_mse(x, y):
    return float((x - y).pow(2).mean())


# %% [markdown]
# ## Exercise 5.1
#
# The student is trained at $z = 0$ towards the teacher's inverse at $z = 0$ (the prior
# branch draws $z^p$ around 0) and never towards a sample at another $z$ for the same
# context, so in action space it should sit near the teacher at $z = 0$: (a) is its distance
# to that, (b) its distance to the teacher's samples at $T$, which also holds the teacher's
# own spread over $z$. The same contexts and latents as section 6.

# %%
check_batch = data0.val.sample(min(len(data0.val), 512), np.random.default_rng(SEED + 1))
with torch.no_grad():
    ctx_v = teacher0.encoder(check_batch["obs"], check_batch["task"])
    shape = (len(ctx_v), teacher0.flow_cfg.chunk, teacher0.flow_cfg.action_dim)
    z_T = temperature * torch.randn(shape, generator=torch.Generator().manual_seed(SEED + 1))
    student_0 = runs[(name0, seed0, "main")]["policy"].student(torch.zeros(shape), ctx_v).actions
    teacher_0, teacher_T = (teacher0.flow.inverse(z, ctx_v).actions for z in (torch.zeros(shape), z_T))
answer_5_1 = (action_mse(student_0, teacher_0), action_mse(student_0, teacher_T))
spread = action_mse(teacher_T, teacher_0)
print(f"student at z = 0 against the teacher at z = 0: {answer_5_1[0]:.5f}; against the teacher at z = T eps: "
      f"{answer_5_1[1]:.5f} per entry (the teacher's own spread, T eps against 0: {spread:.5f})")
print("closer to the teacher at", "z = 0" if answer_5_1[0] < answer_5_1[1] else "T")

# %%
# Exercise 5.1: the self-check of the notebook
if answer_5_1 is not None:  # self-check
    check_batch = data_of[name0].val.sample(min(len(data_of[name0].val), 512), np.random.default_rng(SEED + 1))
    with torch.no_grad():
        check_ctx = teacher0.encoder(check_batch["obs"], check_batch["task"])
        check_shape = (len(check_ctx), teacher0.flow_cfg.chunk, teacher0.flow_cfg.action_dim)
        check_zs = [torch.zeros(check_shape),
                    temperature * torch.randn(check_shape, generator=torch.Generator().manual_seed(SEED + 1))]
        student_at_0 = runs[(name0, seed0, "main")]["policy"].student(torch.zeros(check_shape), check_ctx).actions
        expected = [float((student_at_0 - teacher0.flow.inverse(z, check_ctx).actions).pow(2).mean())
                    for z in check_zs]
    assert np.allclose(answer_5_1, expected, rtol=1e-3, atol=1e-9), \
        "not what the main student and its teacher give on those contexts and latents"
    print("5.1: correct")

# %% [markdown]
# In success: the teacher acting at $z = 0$ is one more row on the same held-out layouts and
# seed, beside notebook 05's rows of the teacher at $T$ and the student at $z = 0$ (read from
# its results file). The evaluation stays in memory: nothing is written to the run folder.

# %%
evaluator = Evaluator(folder)
evaluator.evaluate_model(name0, "NF-IQL, z=0", teacher0, 0.0, seed0)
results = res.load_results(folder.paths.results / folder.notebook.results_file("results"))
benchmark = folder.record(name0).name
rows = {**results[benchmark], **evaluator.results[benchmark]}
groups = result_groups({benchmark: rows}, benchmark)
for method in (series.NF_IQL, "NF-IQL, z=0", series.ONE_STEP_Z0):
    mean = res.method_summary({str(seed0): rows[method][str(seed0)]}, groups)["Mean"]
    print(f"{method:28s} seed {seed0}: success {mean['mean']:.3f} over {mean['episodes']} episodes")
evaluator.release(name0)

# %% [markdown]
# ## Exercise 5.2
#
# At $T_p = 1$ the prior latents have the data latents' scale (an RMS entry near 1 each, so a
# ratio near 1): section 3's two histograms overlap. The prior branch then supervises the
# student where the data branch already does, and nowhere near $z = 0$, its second row, or
# near the temperature $T$, where it is deployed: the agreement with the teacher at $z = 0$ is the one that
# should suffer, the one at $z \sim \mathcal N(0, T^2 I)$ less so. Below, the ratio, then the
# student trained with $T_p = 1$ (same seed, steps and batches as the main one) against the
# main student on section 6's contexts.

# %%
answer_5_2 = float(rms(torch.randn(z_data.shape, generator=torch.Generator().manual_seed(SEED))).mean()) \
    / branch_stats["data_rms_mean"]
print(f"prior branch at T_p = 1 over the data branch, mean RMS entry: {answer_5_2:.4f} "
      f"(at the notebook's T_p = {cfg0.prior_temperature}: about {cfg0.prior_temperature / branch_stats['data_rms_mean']:.2f})")

# %%
# Exercise 5.2: the self-check of the notebook
if answer_5_2 is not None:  # self-check
    check_z = torch.randn(z_data.shape, generator=torch.Generator().manual_seed(SEED))
    expected = float(rms(check_z).mean()) / branch_stats["data_rms_mean"]
    assert abs(answer_5_2 - expected) < 1e-6, "not the ratio of the two branches' mean RMS entries"
    print("5.2: correct")

# %%
t0 = time.perf_counter()
cfg_1 = folder.config(DistillConfig, name0, prior_temperature=1.0)
learner = distill.Distiller(teacher0, distill.build_student(teacher0, cfg_1, seed0), cfg_1)
ckpt_1 = folder.checkpoint(series.STUDENT, name0, seed0, tag="_prior1")
trainer.fit(learner, data0.train, ckpt_1, seed=seed0, desc=f"distill T_p=1 {name0} s{seed0}",
            inputs=folder.inputs(name0, teacher=folder.upstream(series.NFIQL, name0, seed0)))
student_1 = distill.load_student(ckpt_1, teacher0, cfg_1).student
print(f"trained (or loaded) in {time.perf_counter() - t0:.0f} s: {ckpt_1.name}")
with torch.no_grad():
    for label, student in (("main, T_p = " + str(cfg0.prior_temperature), runs[(name0, seed0, "main")]["policy"].student),
                           ("T_p = 1", student_1)):
        at_0 = action_mse(student(torch.zeros(shape), ctx_v).actions, teacher_0)
        at_T = action_mse(student(z_T, ctx_v).actions, teacher_T)
        print(f"{label:16s} student against teacher, same z: at z = 0 {at_0:.5f}, at z = T eps {at_T:.5f}")

# %% [markdown]
# ## Exercise 5.3
#
# **(a)** The package refuses it: `alignment_errors` needs one student read-out per teacher
# state, and `Distiller` refuses a student built for another number of blocks, both in one
# line that says so. **(b)** $h^0 = \tilde a = a + \epsilon$, so $h^0 - a = \epsilon$ and its
# mean square per entry is about $\sigma^2$, the teacher's `train_noise` squared: $u^{(L)}$ and
# $\hat a$ are asked for nearly the same chunk. Dropping $u^{(L)}$ loses the least alignment.
# The action read-out is the one the deployed policy returns: without it the student would
# output $u^{(L)} \approx \tilde a$, the noised chunk, and nothing would train the
# denoising. (Dropping a state nearer $z$ instead would leave a longer stretch of the
# teacher's path unsupervised, inside the student.)

# %%
with torch.no_grad():
    states = distill.data_trajectory(teacher0.flow, b0["actions"], ctx0, torch.Generator().manual_seed(SEED)).states
    out = runs[(name0, seed0, "main")]["policy"].student(z_data, ctx0)
try:
    distill.alignment_errors(out.states[:-1], states)
except ValueError as e:
    print(f"(a) {e}")
answer_5_3 = action_mse(states[-1], b0["actions"])
print(f"(b) h^0 - a: {answer_5_3:.6f} per entry; sigma^2 = {teacher0.flow_cfg.train_noise ** 2:.6f}")

# %%
# Exercise 5.3: the self-check of the notebook
if answer_5_3 is not None:  # self-check: a~ = a + N(0, sigma^2 I), so about sigma^2 per entry
    expected = teacher0.flow_cfg.train_noise ** 2
    assert abs(answer_5_3 - expected) < 0.1 * expected, "h^0 - a is the training noise: compare with its variance"
    print("5.3: correct")
