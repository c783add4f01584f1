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
# # 05 · One-step distillation
#
# **Prerequisites:** notebook 01 (the AR-NF, its blocks and its sequential inverse) and
# notebook 03 (NF-IQL, whose flow is the teacher here); a transformer layer (self-attention,
# pre-LN); the run folder of notebooks 00-03 at the same scale.
#
# **Time:** smoke under 1 min, lite about 101 min, reference mode not measured yet on the 2-core CPU
#
# **Reference mode** (`REFERENCE = True`, or `pipeline --reference`): the notebook starts from the
# committed reference's shipped teacher and student (`data/reference/`) instead of distilling,
# without the ablations, replays the first tenth of each evaluation's episodes at stage seed 0 and
# says how many outcomes equal the reference's evaluation log.
#
# Stage III of RoMAN-Flow's Algorithm 1 makes the NF-IQL policy of notebook 03 fast to run.
# The AR-NF computes its likelihood in one parallel pass, but **sampling is sequential**: the
# inverse undoes the blocks one after another ($f_L^{-1}$ first), and inside each block the
# affine map of position $j$ needs the positions before it, $(\mu_j, s_j) = T_l(C, h_{<j})$.
# A chunk of $H$ actions through $L$ blocks is $H \cdot L$ transformer steps that cannot run
# side by side. The **student** $g_\psi$ replaces that loop with one bidirectional transformer
# pass from the latent $z$ to the action chunk; the teacher's context encoder stays.
#
# **What you will learn**
#
# - why the inverse is sequential, and what one parallel pass costs instead (timed below);
# - hidden-state alignment (BiFlow-style): the student reads out the teacher's intermediate
#   states $h^{L-1}, \dots, h^0$ at successive depths, instead of learning only $z \mapsto a$;
# - the two branches of the objective: latents of dataset chunks (data) and samples of the
#   prior (what the deployed policy actually feeds in), and what each covers;
# - how to check a distillation: per-stage errors during training, teacher against student on
#   the same $z$ and context, success on the same held-out layouts and seeds, and ablations.
#
# **The equations** (teacher $F_{\theta^*}$ frozen, $L$ blocks, context tokens $C$):
#
# $$(u^{(1)}, \dots, u^{(L)}, \hat a) = g_\psi(z; C), \qquad u^{(r)} \approx h^{(L-r)}
#   \qquad\text{(14)}$$
# $$\tilde a = a + \epsilon,\ (z, h^0, \dots, h^{L-1}) = F_{\theta^*}(\tilde a; C):\quad
#   \mathcal L_\text{data} = \frac{\lambda_s}{L}\sum_{r=1}^{L}\|u^{(r)} - h^{(L-r)}\|^2
#   + \lambda_a \|\hat a - a\|^2 \qquad\text{(15)}$$
# $$z^p \sim \mathcal N(0, T^2 I),\ (a^p, h^{p,0}, \dots) = F_{\theta^*}^{-1}(z^p; C):\quad
#   \mathcal L_\text{prior} = \text{eq. 15 with } h^{p,\cdot},\ a^p \qquad\text{(16)}$$
# $$\mathcal L_\text{distill} = \mathcal L_\text{data} + \lambda_p \mathcal L_\text{prior}
#   \qquad\text{(17)}$$
#
# In the data branch the last target is the **clean** chunk $a$ while the student starts from
# the latent of the noised $\tilde a$: the student also learns to remove the training noise.
#
# **Pseudocode** (`romanflow_lite/distill.py`: `Distiller.update` is one pass of the loop body,
# `trainer.fit` the loop, shared with notebooks 02 and 03):
#
# ```
# load the NF-IQL flow F (notebook 03) and freeze it; init g_psi and its EMA copy
# repeat N times:  batch (c, a) -> C = encoder(c)
#                  data:  F(a + eps; C) -> z, states; g_psi(z; C) vs states and a   (eq. 15)
#                  prior: z^p ~ N(0, T^2 I); F^{-1}(z^p; C) -> a^p, states; the same (eq. 16)
#                  Adam step on eq. 17; EMA of psi
# deploy: a = g_psi_ema(z; encoder(c)), z ~ N(0, T^2 I), in one pass (and z = 0 as a second row)
# ```

# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"
BENCHMARKS = ["metaworld", "robosuite"]  # which benchmarks this run distils and evaluates
TEMPERATURE = None       # AR-NF sampling temperature; None: ILConfig default (same as notebooks 02-03)
TORCH_THREADS = 2
REFERENCE = False        # True: the reference's shipped models, not trained here (romanflow_lite/shipped.py)

# %%
import copy
import hashlib
import math

import matplotlib.pyplot as plt
import numpy as np
import torch

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from romanflow_lite import distill, policies, series, trainer
from romanflow_lite.base import results as res
from romanflow_lite.base.timer import time_calls
from romanflow_lite.config import DistillConfig, ILConfig
from romanflow_lite.evaluator import Evaluator
from romanflow_lite.run_folder import RunFolder
from romanflow_lite.tools.report import replay
from romanflow_lite.sim.benchmarks import result_groups
from romanflow_lite.student import parameter_counts
from romanflow_lite.tools import plots
from romanflow_lite.tools.plots import save_figure

# Operations knobs (which seeds, keep rows already evaluated) are run options of the stage
# layer, set with `pipeline --option`; see romanflow_lite/stages.py.
folder = RunFolder("05", SCALE, SEED, RUN_DIR, DATA_DIR, BENCHMARKS, threads=TORCH_THREADS, reference=REFERENCE)
evaluator = Evaluator(folder)
paths = folder.paths
d_cfg = {name: folder.config(DistillConfig, name) for name in folder.names}
il_cfg = {name: folder.config(ILConfig, name) for name in folder.names}
temperature = folder.temperature(TEMPERATURE)
ABLATION_SEEDS = 1  # the ablations train on the first seeds of each dataset only (cost: 3 more students each)
for name, cfg in d_cfg.items():
    print(f"{name}: {cfg.steps} steps, batch {cfg.batch_size}, lr {cfg.lr}, student width {cfg.width} x "
          f"{cfg.depth} layer(s) per stage, lambda_s {cfg.lambda_s}, lambda_a {cfg.lambda_a}, "
          f"lambda_p {cfg.lambda_p}, prior T {cfg.prior_temperature}, EMA decay "
          f"{distill.ema_decay(cfg.steps, cfg.ema_horizon):.4f}; seeds {folder.seeds(name)}")
print(f"scale {SCALE}: teacher sampling temperature {temperature}; threads {torch.get_num_threads()}")

# %% [markdown]
# ## 1 · The teachers and the data
#
# The teacher of seed $s$ is the AR-NF actor of notebook 03's NF-IQL run of seed $s$ (its
# checkpoint holds the critics too; only the flow is loaded). The student trains on the same
# training episodes as notebooks 02-03 (the same split, seed `SEED`); the validation episodes
# give held-out contexts for section 6.

# %%
for name in folder.names:  # the upstream checkpoints first: a wrong RUN_DIR fails here, at once
    for seed in folder.seeds(name):
        folder.upstream(series.IL_FLOW, name, seed), folder.upstream(series.NFIQL, name, seed)
data_of = {name: folder.data(name, il_cfg[name].val_fraction) for name in folder.names}
teachers = {(name, seed): policies.load(folder, series.NFIQL, name, seed)
            for name in folder.names for seed in folder.seeds(name)}


def state_sha256(module):
    """A fingerprint of every weight and buffer: equal before and after means untouched."""
    digest = hashlib.sha256()
    for key, value in sorted(module.state_dict().items()):
        digest.update(key.encode())
        digest.update(value.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


teacher_hash = {key: state_sha256(t) for key, t in teachers.items()}
counts_of = {}
for name, data in data_of.items():
    teacher = teachers[(name, folder.seeds(name)[0])]
    counts_of[name] = parameter_counts(teacher, distill.build_student(teacher, d_cfg[name]))
    c, f = counts_of[name], teacher.flow_cfg
    print(f"{name}: {len(data.train)} training and {len(data.val)} validation windows; teacher L={f.n_blocks} "
          f"blocks, H={f.chunk}, d={f.action_dim}; parameters: encoder {c['encoder']:,}, flow {c['flow']:,}, "
          f"student {c['student']:,} ({c['ratio']:.2f} of the flow)")

# %% [markdown]
# ## 2 · Why the inverse is sequential, and what the student replaces
#
# Time both ways of producing a chunk for the same contexts: the teacher's inverse (with its
# key-value cache, the fastest sequential decode in the package) and one pass of a student of
# the size trained below. The teacher's loop has $H \cdot L$ dependent steps; the student has
# $L + 1$ stages of `DistillConfig.depth` layers, all positions at once. This project times
# CPUs only: how the gap of these small models compares with large ones on an accelerator is
# not measured here. The step count is the point: it grows with the chunk length for the
# teacher and not for the student.

# %%
timing = {}
repeats = {"smoke": 3, "lite": 10, "full": 10}[SCALE]
for name, data in data_of.items():
    teacher = teachers[(name, folder.seeds(name)[0])]
    student = distill.build_student(teacher, d_cfg[name])
    batch = data.val.sample(64, np.random.default_rng(SEED))
    with torch.no_grad():
        ctx = teacher.encoder(batch["obs"], batch["task"])
        z = torch.zeros(len(ctx), teacher.flow_cfg.chunk, teacher.flow_cfg.action_dim)
        t = time_calls({"teacher": lambda: teacher.flow.inverse(z, ctx), "student": lambda: student(z, ctx)},
                       repeats, warmup=1)
        t_teacher, t_student = t["teacher"]["median_ms"] / 1e3, t["student"]["median_ms"] / 1e3
    f = teacher.flow_cfg
    timing[name] = dict(batch=len(ctx), teacher_ms=1e3 * t_teacher, student_ms=1e3 * t_student,
                        speedup=t_teacher / t_student, teacher_steps=f.chunk * f.n_blocks,
                        student_stages=f.n_blocks + 1)
    print(f"{name}: teacher inverse {1e3 * t_teacher:.1f} ms ({f.chunk} x {f.n_blocks} = "
          f"{f.chunk * f.n_blocks} sequential steps), student {1e3 * t_student:.1f} ms "
          f"({f.n_blocks + 1} stages, one pass): {t_teacher / t_student:.1f}x, batch of {len(ctx)}")

# %% [markdown]
# ## 3 · Two branches: where the student is asked to be right
#
# The student is a function of $z$, and it can only be trusted where it was trained. The
# **data branch** feeds it the teacher's latents of (noised) dataset chunks: real behaviour,
# with the teacher's states along the way. The **prior branch** feeds it $z^p \sim
# \mathcal N(0, T^2 I)$ and the teacher's own samples. They cover different regions: if the
# teacher fits the data, data latents look like $\mathcal N(0, I)$, and in $H d$ dimensions
# their norm concentrates near $\sqrt{Hd}$ (an RMS entry near 1). The deployed student runs
# at the teacher's temperature (RMS near $T$) or at $z = 0$ (RMS 0): regions no data latent
# visits. The prior branch is what supervises the student there.

# %%
name0 = next((n for n in folder.names if not folder.record(n).per_task), folder.names[0])  # multitask, if run
data0, seed0 = data_of[name0], folder.seeds(name0)[0]
teacher0, cfg0 = teachers[(name0, seed0)], d_cfg[name0]
n_z = min(len(data0.train), {"smoke": 512, "lite": 4000, "full": 4000}[SCALE])
b0 = data0.train.sample(n_z, np.random.default_rng(SEED))
gen = torch.Generator().manual_seed(SEED)
with torch.no_grad():
    ctx0 = teacher0.encoder(b0["obs"], b0["task"])
    z_data = distill.data_trajectory(teacher0.flow, b0["actions"], ctx0, gen).z
    z_prior = distill.prior_trajectory(teacher0.flow, ctx0, cfg0.prior_temperature, gen).z
rms = lambda z: z.pow(2).mean(dim=(1, 2)).sqrt().numpy()  # noqa: E731  (RMS entry per chunk)
branch_stats = {"data_rms_mean": float(rms(z_data).mean()), "prior_rms_mean": float(rms(z_prior).mean()),
                "data_std_per_entry": float(z_data.std()), "prior_std_per_entry": float(z_prior.std())}
print(f"{name0}, seed {seed0} teacher: {branch_stats}")

fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
axes[0].scatter(z_data[:, 0, 0], z_data[:, 0, 1], s=4, alpha=0.4, label="z of dataset chunks (data branch)")
axes[0].scatter(z_prior[:, 0, 0], z_prior[:, 0, 1], s=4, alpha=0.4,
                label=f"z ~ N(0, {cfg0.prior_temperature}² I) (prior branch)")
axes[0].scatter([0], [0], marker="x", color="k", s=80, label="z = 0 (the student's mode)")
axes[0].set(title=f"{name0}: latents, first step, action dims 0 and 1", xlabel="z[0, 0] (latent units)",
            ylabel="z[0, 1] (latent units)")
axes[0].legend(fontsize=8)
bins = np.linspace(0, max(2.0, float(rms(z_data).max())), 60)
axes[1].hist(rms(z_data), bins=bins, histtype="step", density=True, label="data branch")
axes[1].hist(rms(z_prior), bins=bins, histtype="step", density=True, label="prior branch")
axes[1].axvline(0, color="k", ls="--", lw=0.8, label="z = 0")
axes[1].axvline(temperature, color="grey", ls=":", lw=1, label=f"teacher temperature {temperature}")
axes[1].set(title=f"{name0}: where each branch puts z (H d = {z_data[0].numel()} entries)",
            xlabel="RMS entry of z per chunk (latent units)", ylabel="density")
axes[1].legend(fontsize=8)
fig.tight_layout()
save_figure(fig, paths.figures / "05_branches.png")
plt.show()

# %% [markdown]
# ### Eq. 14-17 by hand, on a real batch, equal to the package
#
# Before any training, the stage's four equations rebuilt from their parts on eight training
# windows of `name0` and set against what `student.py` and `distill.py` compute. A fresh
# student (seed `SEED`) is used: any weights do for the arithmetic.
#
# - **Eq. 14**, the student's reverse trajectory $(u^{(1)}, \dots, u^{(L)}, \hat a) =
#   g_\psi(z; C)$: `student_by_hand` is the student's pass in numpy from its own weights. The
#   tokens are $[C; z]$ (context, then one token per chunk position), then $L + 1$ stages of
#   pre-LN layers whose attention has **no mask** (every token sees every token, where the
#   teacher's blocks are prefix-causal), and after stage $r$ a read-out of the latent tokens:
#   $u^{(r)}$, and after the last stage $\hat a$.
# - **Eq. 15**, the data branch: $\tilde a = a + \epsilon$ with $\epsilon \sim \mathcal N(0,
#   \sigma^2 I)$ drawn here ($\sigma$ = the teacher's `train_noise`), the teacher's forward pass
#   of $\tilde a$ (adding no noise of its own), and $\mathcal L_\text{data}$ written out:
#   $u^{(r)}$ against $h^{(L-r)}$ (the flow lists its states $h^0, \dots, h^{L-1}$, so the
#   student's first read-out meets the last state), $\hat a$ against the **clean** $a$. Each
#   $\|\cdot\|^2$ is a mean over the batch and the chunk's entries: the paper's squared norm
#   divided by $Hd$, so $\lambda_s$ and $\lambda_a$ weigh the same at every chunk size.
# - **Eq. 16**, the prior branch's teacher trajectory: $z^p$ drawn here, at the prior
#   temperature $T_p$ (`prior_temperature`; the paper writes $\mathcal N(0, I)$, which is
#   $T_p = 1$), decoded by `inverse_by_hand`: block by block from $f_L$ down, position by
#   position, $h_j = \text{out}_j\, e^{s_j} + \mu_j$ (eq. 4 solved for its input), with
#   $(\mu_j, s_j)$ read off the block's own forward pass over the positions already decoded.
# - **Eq. 17**, the objective $\mathcal L_\text{distill} = \mathcal L_\text{data} + \lambda_p
#   \mathcal L_\text{prior}$: one `Distiller.update` on a copy of the student, against the sum
#   by hand from the same random draws (the update takes the data branch's noise, then $z^p$
#   for the first `prior_count` contexts, from one generator).

# %%
def as_np(t):
    return t.detach().double().numpy()


def linear(x, lin):
    return x @ as_np(lin.weight).T + as_np(lin.bias)


def layer_norm(x, ln):
    mean, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)  # biased variance, as torch's
    return (x - mean) / np.sqrt(var + ln.eps) * as_np(ln.weight) + as_np(ln.bias)


def gelu(x):  # nn.GELU's exact form
    return 0.5 * x * (1 + np.vectorize(math.erf)(x / math.sqrt(2)))


def attention(x, attn):
    """Multi-head self-attention without a mask: every token attends to every token."""
    head_dim = x.shape[-1] // attn.heads
    q, k, v = np.split(linear(x, attn.qkv), 3, axis=-1)
    y = np.zeros_like(x)
    for head in range(attn.heads):
        cols = slice(head * head_dim, (head + 1) * head_dim)
        scores = q[..., cols] @ k[..., cols].transpose(0, 2, 1) / math.sqrt(head_dim)
        p = np.exp(scores - scores.max(-1, keepdims=True))
        y[..., cols] = (p / p.sum(-1, keepdims=True)) @ v[..., cols]
    return linear(y, attn.proj)


def student_by_hand(student, z, C):
    """Eq. 14 in numpy: ([u^(1), ..., u^(L)], a-hat) of g_psi(z; C) from the student's weights."""
    x = np.concatenate([linear(as_np(C), student.context_in) + as_np(student.context_pos),
                        linear(as_np(z), student.latent_in) + as_np(student.latent_pos)], axis=1)
    reads = []
    for stage, (norm, out) in zip(student.stages, student.heads):
        for layer in stage:
            x = x + attention(layer_norm(x, layer.ln1), layer.attn)
            up, _, down = layer.mlp
            x = x + linear(gelu(linear(layer_norm(x, layer.ln2), up)), down)
        reads.append(linear(layer_norm(x[:, C.shape[1]:], norm), out))  # the latent tokens only
    return reads[:-1], reads[-1]


def inverse_by_hand(flow, z, C):
    """Eq. 16's decode (a^p, [h^0, ..., h^{L-1}]) = F^{-1}(z; C) from the blocks' forward passes
    alone. A block maps h_j to (h_j - mu_j) exp(-s_j) with (mu_j, s_j) from the positions before
    j in its own time order, so once those are decoded h_j = out_j exp(s_j) + mu_j (the zeros
    standing in for the positions still to come are what position j cannot see)."""
    h, states = z, []
    for block in reversed(flow.blocks):
        out, h_in = h, torch.zeros_like(h)
        order = range(h.shape[1] - 1, -1, -1) if block.reverse else range(h.shape[1])
        for j in order:
            h_out, s = block(h_in, C)
            mu = h_in - h_out * torch.exp(s)
            h_in = h_in.clone()
            h_in[:, j] = out[:, j] * torch.exp(s[:, j]) + mu[:, j]
        h = h_in
        states.append(h)
    return h, states[::-1]


def branch_loss_by_hand(reads, h, target, lambda_s, lambda_a):
    """Eq. 15's form on one trajectory: lambda_s / L sum_r ||u^(r) - h^(L-r)||^2 + lambda_a
    ||a-hat - target||^2, h = [h^0, ..., h^{L-1}]; (loss, per-stage errors)."""
    u, a_hat = reads
    L = len(h)
    errors = [float(np.mean((u[r - 1] - h[L - r]) ** 2)) for r in range(1, L + 1)]
    return lambda_s / L * sum(errors) + lambda_a * float(np.mean((a_hat - target) ** 2)), errors


hand_batch = data0.train.sample(8, np.random.default_rng(SEED + 3))
hand_student = distill.build_student(teacher0, cfg0, SEED)
sigma, T_p = teacher0.flow_cfg.train_noise, cfg0.prior_temperature
hand_a = hand_batch["actions"]
with torch.no_grad():
    hand_ctx = teacher0.encoder(hand_batch["obs"], hand_batch["task"])
    # eq. 15's trajectory, with the noise drawn here
    a_tilde = hand_a + sigma * torch.randn(hand_a.shape, generator=torch.Generator().manual_seed(SEED))
    fwd = teacher0.flow(a_tilde, hand_ctx)
    data_pkg = distill.data_trajectory(teacher0.flow, hand_a, hand_ctx, torch.Generator().manual_seed(SEED))
    # eq. 14 on that trajectory's latent
    reads_hand = student_by_hand(hand_student, fwd.z, hand_ctx)
    out_pkg = hand_student(data_pkg.z, hand_ctx)
    loss_hand, errors_hand = branch_loss_by_hand(reads_hand, [as_np(s) for s in fwd.states], as_np(hand_a),
                                                 cfg0.lambda_s, cfg0.lambda_a)
    loss_pkg, errors_pkg, _ = distill.trajectory_loss(out_pkg, data_pkg, cfg0.lambda_s, cfg0.lambda_a)
    # eq. 16
    z_p = T_p * torch.randn(hand_a.shape, generator=torch.Generator().manual_seed(SEED + 1))
    a_p_hand, states_p_hand = inverse_by_hand(teacher0.flow, z_p, hand_ctx)
    prior_pkg = distill.prior_trajectory(teacher0.flow, hand_ctx, T_p, torch.Generator().manual_seed(SEED + 1))

# eq. 17: one update on a copy (the draws of its generator, in its order, are repeated by hand)
hand_update = distill.Distiller(teacher0, copy.deepcopy(hand_student), cfg0).update(
    hand_batch, 0, torch.Generator().manual_seed(SEED + 2))
with torch.no_grad():
    g = torch.Generator().manual_seed(SEED + 2)
    a_tilde2 = hand_a + sigma * torch.randn(hand_a.shape, generator=g)
    n_p = distill.prior_count(len(hand_ctx), cfg0.prior_fraction)
    fwd2 = teacher0.flow(a_tilde2, hand_ctx)
    l_data, _ = branch_loss_by_hand(student_by_hand(hand_student, fwd2.z, hand_ctx), [as_np(s) for s in fwd2.states],
                                    as_np(hand_a), cfg0.lambda_s, cfg0.lambda_a)
    l_prior = 0.0
    if cfg0.lambda_p > 0:  # the update skips the prior branch, and its draw, at lambda_p = 0
        z_p2 = T_p * torch.randn((n_p, *hand_a.shape[1:]), generator=g)
        inv2 = teacher0.flow.inverse(z_p2, hand_ctx[:n_p])
        l_prior, _ = branch_loss_by_hand(student_by_hand(hand_student, z_p2, hand_ctx[:n_p]),
                                         [as_np(s) for s in inv2.states], as_np(inv2.actions),
                                         cfg0.lambda_s, cfg0.lambda_a)
l_distill = l_data + cfg0.lambda_p * l_prior

hand_check = {
    "eq14_max_abs_diff": max(float(np.abs(x - as_np(y)).max())
                             for x, y in zip(reads_hand[0] + [reads_hand[1]], out_pkg.states + [out_pkg.actions])),
    "eq15": (loss_hand, float(loss_pkg)),
    "eq16_max_abs_diff": max([float((a_p_hand - prior_pkg.actions).abs().max())] + [
        float((s - t).abs().max()) for s, t in zip(reversed(states_p_hand), prior_pkg.states)]),
    "eq17": (l_distill, float(hand_update["loss"])),
}
L0 = teacher0.flow_cfg.n_blocks
print(f"{name0}: batch of {len(hand_ctx)}, L = {L0}, sigma = {sigma}, T_p = {T_p}, {n_p} prior contexts")
print(f"eq. 14: student read-outs by hand vs package, max |diff| {hand_check['eq14_max_abs_diff']:.1e}")
print(f"eq. 15: per-stage errors u(r) vs h(L-r) by hand {np.round(errors_hand, 6)}, package "
      f"{np.round(errors_pkg.numpy(), 6)}; L_data by hand {loss_hand:.6f}, package {float(loss_pkg):.6f}")
print(f"eq. 16: z^p drawn here is the package's: {torch.equal(z_p, prior_pkg.z)}; a^p and states by hand vs "
      f"package, max |diff| {hand_check['eq16_max_abs_diff']:.1e}")
print(f"eq. 17: L_data + {cfg0.lambda_p} L_prior by hand {l_data:.6f} + {cfg0.lambda_p} x {l_prior:.6f} = "
      f"{l_distill:.6f}; Distiller.update's loss {float(hand_update['loss']):.6f}")
assert torch.equal(fwd.states[0], a_tilde) and torch.equal(data_pkg.z, fwd.z), "h^0 must be the noised chunk a~"
assert torch.equal(data_pkg.actions, hand_a), "a-hat's data target must be the clean chunk"
assert hand_check["eq14_max_abs_diff"] < 1e-5
assert np.allclose(errors_hand, errors_pkg.numpy(), rtol=1e-5, atol=1e-7)
assert math.isclose(*hand_check["eq15"], rel_tol=1e-5)
assert torch.equal(z_p, prior_pkg.z) and hand_check["eq16_max_abs_diff"] < 1e-4
assert math.isclose(l_data, float(hand_update["data/loss"]), rel_tol=1e-5)
assert math.isclose(*hand_check["eq17"], rel_tol=1e-5)

# %% [markdown]
# ## 4 · Train the student, and the ablations
#
# Per seed, the student of that seed's teacher (the one notebooks 06 and 07 load, from
# `checkpoints/05_student_<dataset>_s<seed>.pt`). On the first seed, three ablations with
# the same steps, batches and initial weights:
#
# - **no state alignment** ($\lambda_s = 0$): only $\hat a$ is supervised, the output-only
#   distillation. The stages' read-outs are still logged, so the notebook can show how far the
#   student's inside then drifts from the teacher's trajectory;
# - **no prior branch** ($\lambda_p = 0$): dataset latents only;
# - **no learned denoising**: the data branch's last target is the teacher's $h^0 = \tilde a$
#   (the noised chunk) instead of the clean $a$ (`Distiller(..., denoise=False)`).
#
# The ablations are evaluated as the main student is, sampled at the teacher's temperature.
#
# Checkpoints resume; a finished run is loaded instead of retrained. The trained student is
# read back with `distill.load_student` (its EMA weights), the same call later notebooks use.

# %%
VARIANTS = {  # key: (checkpoint stem, DistillConfig changes, denoise, row name)
    "main": (series.STUDENT, {}, True, series.one_step_at(temperature)),
    "no_state": (series.STUDENT_NO_STATE, dict(lambda_s=0.0), True,
                 series.one_step_at(temperature, series.ONE_STEP_NO_STATE)),
    "no_prior": (series.STUDENT_NO_PRIOR, dict(lambda_p=0.0), True,
                 series.one_step_at(temperature, series.ONE_STEP_NO_PRIOR)),
    "no_denoise": (series.STUDENT_NO_DENOISE, {}, False, series.one_step_at(temperature, series.ONE_STEP_NO_DENOISE)),
}


def ablated(benchmark):  # run option ablation_benchmarks: None trains the ablations everywhere
    return folder.options.ablation_benchmarks is None or benchmark in folder.options.ablation_benchmarks


runs = {}
for name, data in data_of.items():
    for seed in folder.seeds(name):
        teacher, t_ckpt = teachers[(name, seed)], folder.upstream(series.NFIQL, name, seed)
        ablation_seed = seed in folder.run_seeds(name)[:ABLATION_SEEDS]
        for variant, (stem, changes, denoise, _) in VARIANTS.items():
            if variant != "main" and (not ablation_seed or not ablated(folder.record(name).name)):
                continue
            cfg = folder.config(DistillConfig, name, **changes)
            learner = distill.Distiller(teacher, distill.build_student(teacher, cfg, seed), cfg, denoise=denoise)
            ckpt = folder.checkpoint(stem, name, seed)
            h = trainer.fit(learner, data.train, ckpt, seed=seed, desc=f"distill {variant} {name} s{seed}",
                            inputs=folder.inputs(name, teacher=t_ckpt))
            policy = distill.load_student(ckpt, teacher, cfg)
            assert all(torch.equal(p, q) for p, q in zip(policy.student.parameters(), learner.ema.parameters()))
            runs[(name, seed, variant)] = dict(history=h, policy=policy, cfg=cfg)
            L = teacher.flow_cfg.n_blocks
            print(f"{name} seed {seed} {variant}: loss {h['loss'][-1]:.4f}; data branch: action "
                  f"{h['data/action'][-1]:.4f}, states {[round(h[f'data/u{r}'][-1], 4) for r in range(1, L + 1)]}"
                  + (f"; prior branch: action {h['prior/action'][-1]:.4f}" if "prior/action" in h else ""))
            assert all(np.isfinite(h[key][-1]) for key in h if key != "step")
        assert state_sha256(teacher) == teacher_hash[(name, seed)], f"{name} seed {seed}: the teacher changed"
print("every teacher is bit for bit what notebook 03 saved")

# %% [markdown]
# ## 5 · Per-stage alignment error during training
#
# Each curve is one read-out $u^{(r)}$ against its target $h^{(L-r)}$ (mean squared error per
# entry, eq. 15), logged by the `Distiller` as means over each log interval, for the data and
# the prior branch: $u^{(1)}$ is one teacher block away from $z$, $u^{(L)}$ is $L$ blocks away,
# and the action read-out comes last. Right: the final per-stage errors of each variant.
# Without state alignment ($\lambda_s = 0$) nothing ties the inside of the student to the
# teacher, so its read-outs there are unconstrained: the alignment is a choice of *path*, not
# only of end point.

# %%
fig, axes = plt.subplots(len(folder.names), 3, figsize=(18, 3.8 * len(folder.names)), squeeze=False)
for row, name in zip(axes, folder.names):
    seed = folder.seeds(name)[0]
    L = teachers[(name, seed)].flow_cfg.n_blocks
    h = runs[(name, seed, "main")]["history"]
    for ax, branch in zip(row[:2], ("data", "prior")):
        for r in range(1, L + 1):
            ax.semilogy(h["step"], h[f"{branch}/u{r}"], label=f"u({r}) vs h({L - r})")
        ax.semilogy(h["step"], h[f"{branch}/action"], "k--", label="a-hat vs its target")
        ax.set(title=f"{name}, seed {seed}: {branch} branch", xlabel="gradient step",
               ylabel="squared error per entry (action units²)")
        ax.legend(fontsize=7)
    labels = [f"u({r})" for r in range(1, L + 1)] + ["a-hat"]
    x = np.arange(L + 1)
    done = [v for v in VARIANTS if (name, seed, v) in runs]
    for j, v in enumerate(done):
        hv = runs[(name, seed, v)]["history"]
        final = [hv[f"data/u{r}"][-1] for r in range(1, L + 1)] + [hv["data/action"][-1]]
        row[2].bar(x + j * 0.8 / len(done), final, 0.8 / len(done), label=v)
    row[2].set_yscale("log")
    row[2].set_xticks(x + 0.4 - 0.4 / len(done), labels)
    row[2].set(title=f"{name}, seed {seed}: final data-branch errors per variant", xlabel="read-out",
               ylabel="squared error per entry (action units²)")
    row[2].legend(fontsize=7)
fig.tight_layout()
save_figure(fig, paths.figures / "05_alignment.png")
plt.show()

# %% [markdown]
# ## 6 · Teacher against student on the same $z$ and context
#
# On contexts of held-out (validation) episodes, give the teacher's inverse and the student the
# same $z$: $z = 0$ (the student's mode) and $z \sim \mathcal N(0, T^2 I)$ at the teacher's
# temperature (how the student is deployed). A perfect student puts every point on the diagonal. The numbers are
# the mean squared and mean absolute differences per action entry, before the clamp to
# $[-1, 1]$ that both policies apply when they act.

# %%
agreement = {}
max_d = max(teachers[(n, folder.seeds(n)[0])].flow_cfg.action_dim for n in folder.names)
fig, axes = plt.subplots(len(folder.names), max_d, figsize=(3.2 * max_d, 3.4 * len(folder.names)), squeeze=False)
for row, name in zip(axes, folder.names):
    data, seed = data_of[name], folder.seeds(name)[0]
    teacher = teachers[(name, seed)]
    f = teacher.flow_cfg
    vb = data.val.sample(min(len(data.val), 512), np.random.default_rng(SEED + 1))
    g = torch.Generator().manual_seed(SEED + 1)
    with torch.no_grad():
        ctx = teacher.encoder(vb["obs"], vb["task"])
        zs = {"z = 0": torch.zeros(len(ctx), f.chunk, f.action_dim),
              f"z ~ N(0, {temperature}² I)": temperature * torch.randn(len(ctx), f.chunk, f.action_dim, generator=g)}
        teacher_a = {k: teacher.flow.inverse(z, ctx).actions for k, z in zs.items()}
        student_a = {}
        for variant in VARIANTS:
            if (name, seed, variant) not in runs:
                continue
            student = runs[(name, seed, variant)]["policy"].student
            for k, z in zs.items():
                a = student(z, ctx).actions
                assert torch.isfinite(a).all(), f"{name} {variant}: non-finite student actions"
                diff = a - teacher_a[k]
                agreement[f"{name}/s{seed}/{variant}/{k}"] = dict(mse=float(diff.pow(2).mean()),
                                                                  mae=float(diff.abs().mean()))
                if variant == "main":
                    student_a[k] = a
    for dim, ax in enumerate(row):  # teacher (x) against the main student (y), per action dimension
        if dim >= f.action_dim:
            ax.axis("off")
            continue
        for k, size in zip(reversed(zs), (3, 8)):  # z = 0 last, on top
            mae = agreement[f"{name}/s{seed}/main/{k}"]["mae"]
            ax.scatter(teacher_a[k][..., dim].flatten(), student_a[k][..., dim].flatten(), s=size, alpha=0.5,
                       label=f"{k} (mean |diff| {mae:.3f})")
        ax.plot([-1, 1], [-1, 1], "k--", lw=0.8)
        ax.set(title=f"{name} s{seed}: action dim {dim}", xlabel="teacher action (normalised units)",
               ylabel="student action (normalised)" if dim == 0 else "")
        if dim == 0:
            ax.legend(fontsize=6)
fig.suptitle("teacher inverse against the one-step student on held-out contexts (same z, same context)",
             fontsize=10)
fig.tight_layout()
save_figure(fig, paths.figures / "05_teacher_vs_student.png")
plt.show()
for key, v in agreement.items():
    print(f"{key}: mean squared {v['mse']:.5f}, mean absolute {v['mae']:.4f} per entry")

# %% [markdown]
# **Does the student use $z$?** A small action error can hide a student that ignores the latent:
# the MSE is dominated by how actions change with the context, and the part that changes with
# $z$ is a small share of it. So give each of 64 held-out contexts the same $K = 16$ latents
# $z \sim \mathcal N(0, T^2 I)$ for both models, take each model's deviation from its own mean
# over the $K$ latents (its $z$-dependent part), and regress the student's on the teacher's per
# action dimension (`distill.z_response`). Slope 1: the student moves with $z$ as the teacher
# does; slope 0: it acts like the teacher's mean over $z$ at every $z$, which on a task where
# the teacher needs its sampling (robosuite Can: the teacher at $z = 0$ fails) cannot work.

# %%
from romanflow_lite.tools.jacobi_table import response_against_teacher  # noqa: E402

K_LATENTS, N_CONTEXTS = 16, 64
z_resp = {}
for name in folder.names:
    seed = folder.run_seeds(name)[0]  # the run's first seed (a cluster job of another seed skips this)
    if (name, seed, "main") not in runs:
        continue
    vb = data_of[name].val.sample(min(len(data_of[name].val), N_CONTEXTS), np.random.default_rng(SEED + 2))
    # each context repeated K times, the same z ~ N(0, T^2 I) for the teacher's exact inverse and
    # the student, then distill.z_response on the (contexts, K, H, d) actions of both
    z_resp[f"{name}/s{seed}"] = response_against_teacher(
        teachers[(name, seed)], lambda z, c: runs[(name, seed, "main")]["policy"].student(z, c).actions,
        vb["obs"], vb["task"], temperature, K_LATENTS, SEED + 2)
    print(f"{name} s{seed}, z ~ N(0, {temperature}² I), per action dim:")
    for k, v in z_resp[f"{name}/s{seed}"].items():
        print(f"  {k:15s} " + " ".join(f"{x:+.3f}" for x in v))
    assert all(np.isfinite(v).all() for v in z_resp[f"{name}/s{seed}"].values()), name

# %% [markdown]
# ### The bound a parallel decoder can reach without training: Jacobi sweeps
#
# The student replaces the teacher's sequential inverse by one pass. There is a decoder of the
# teacher itself that is parallel too and needs no training (`romanflow_lite/jacobi.py`): in each
# block, start from $x^{(0)} = h_\text{out}$ and update every position at once from the previous
# estimate,
#
# $$x^{(n+1)}_j = h_{\text{out},j}\, e^{s_j(C,\, x^{(n)}_{<j})} + \mu_j(C,\, x^{(n)}_{<j}),$$
#
# one masked pass of the block per sweep, the pass its likelihood uses. Position $j$ reads only
# positions before it, so after $k$ sweeps the first $k$ positions of each block's order are
# exact, and after $H$ sweeps the whole block is the sequential inverse (eq. 7). $k$ sweeps cost
# $kL$ passes against the student's one; a student is worth training only where it beats
# Jacobi-$k$ on the speed-success plane (notebook 06's figure). Below, every decoder gets the
# same contexts and latents as above, and its slope per action dimension is that of its
# $z$-dependent part on the exact inverse's; the teacher is slope 1 by definition. Section 7
# evaluates Jacobi-$k$ on the held-out episodes of the first seed.

# %%
from romanflow_lite import jacobi  # noqa: E402  (the training-free decoder)

# k below H: k = H is the teacher itself (jacobi's test checks it to 1e-10 in float64)
jacobi_sweeps = {name: [k for k in jacobi.SWEEPS if k < folder.flow_config(name).chunk] for name in folder.names}
decoder_resp = {}
for name in folder.names:
    seed = folder.run_seeds(name)[0]
    if (name, seed) not in teachers:  # a cluster job of another seed: the first seed's job measures it
        continue
    teacher = teachers[(name, seed)]
    vb = data_of[name].val.sample(min(len(data_of[name].val), N_CONTEXTS), np.random.default_rng(SEED + 2))
    decoders = {f"Jacobi-{k}": (lambda z, c, k=k: jacobi.jacobi_inverse(teacher.flow, z, c, k).actions)
                for k in jacobi_sweeps[name]}
    for variant in VARIANTS:
        if (name, seed, variant) in runs:
            decoders[f"student ({variant})"] = (lambda z, c, v=variant: runs[(name, seed, v)]["policy"].student(z, c).actions)
    decoder_resp[f"{name}/s{seed}"] = {
        label: response_against_teacher(teacher, decode, vb["obs"], vb["task"], temperature, K_LATENTS, SEED + 2)["slope"]
        for label, decode in decoders.items()}
    if (name, seed, "main") in runs:  # the same contexts and latents as the cell above
        assert decoder_resp[f"{name}/s{seed}"]["student (main)"] == z_resp[f"{name}/s{seed}"]["slope"]

fig, axes = plt.subplots(1, max(1, len(decoder_resp)), figsize=(6.2 * max(1, len(decoder_resp)), 3.8), squeeze=False)
if not decoder_resp:
    axes[0, 0].text(0.5, 0.5, "measured by the run's first stage seed", ha="center", transform=axes[0, 0].transAxes)
for ax, (key, slopes) in zip(axes[0], decoder_resp.items()):
    width = max(len(v) for v in slopes.values())
    ax.axhline(1.0, color="k", lw=1.2, label="teacher (exact inverse)")
    for label, v in slopes.items():
        ax.plot(range(len(v)), v, "s--" if label.startswith("Jacobi") else "o-", label=label)
    ax.set_xticks(range(width))
    ax.set(title=f"{key}: response to z, per action dimension", xlabel="action dimension",
           ylabel="slope on the teacher's z-dependent part")
    ax.legend(fontsize=7)
fig.suptitle(f"how much of the teacher's response to z each decoder keeps (z ~ N(0, {temperature:g}² I), "
             f"{N_CONTEXTS} held-out contexts x {K_LATENTS} latents)", fontsize=10)
fig.tight_layout()
save_figure(fig, paths.figures / "05_z_response.png")
plt.show()
for key, slopes in decoder_resp.items():
    for label, v in slopes.items():
        print(f"{key} {label:22s} slope per dim " + " ".join(f"{x:+.3f}" for x in v))
        assert np.isfinite(v).all(), (key, label)

# %% [markdown]
# ## 7 · Evaluation on held-out goal variations
#
# The same protocol, layouts and seeds as notebooks 02-03: the IL flow (notebook 02) and the
# teacher (NF-IQL, notebook 03) sample at the temperature $T$, and so does the student's main
# row (`One-Step, T=...`): $z \sim \mathcal N(0, T^2 I)$, the teacher's own sampling, so that the
# student is judged doing what its teacher does. A second row acts at $z = 0$ (`One-Step,
# z = 0`), the student's mode, to separate "what the student learned" from "how it is
# decoded". Both are this project's choices: the paper samples its flows from $\mathcal N(0, I)$
# and names no temperature for the student. The ablations sample at $T$ as the main row does.
# On the first seed, the teacher decoded by $k$ Jacobi sweeps per block (section 6's
# training-free decoder, `NF-IQL, Jacobi decoder k=...`) samples at $T$ too. The evaluation log
# records each row's wall time (most of it is the simulator, the same for every policy).

# %%
Z0_ROW = series.ONE_STEP_Z0


for name, data in data_of.items():
    for seed in folder.seeds(name):
        # IL and the teacher are notebook 03's checkpoints: 03's evaluations of them are reused
        evaluator.evaluate_model(name, series.IL, policies.load(folder, series.IL_FLOW, name, seed), temperature,
                                 seed, (folder.upstream(series.IL_FLOW, name, seed), "policy"))
        evaluator.evaluate_model(name, series.NF_IQL, teachers[(name, seed)], temperature, seed,
                                 (folder.upstream(series.NFIQL, name, seed), "flow"))
        evaluator.evaluate_model(name, VARIANTS["main"][3], runs[(name, seed, "main")]["policy"], temperature, seed)
        evaluator.evaluate_model(name, Z0_ROW, runs[(name, seed, "main")]["policy"], 0.0, seed)
        for variant, (_, _, _, method) in VARIANTS.items():
            if variant != "main" and (name, seed, variant) in runs:
                evaluator.evaluate_model(name, method, runs[(name, seed, variant)]["policy"], temperature, seed)
        if seed == folder.run_seeds(name)[0]:  # the run's first seed, as the ablations
            for k in jacobi_sweeps[name]:
                evaluator.evaluate_model(name, series.jacobi_row(k), jacobi.JacobiPolicy(teachers[(name, seed)], k),
                                         temperature, seed)
    evaluator.release(name)
eval_log = list(evaluator.eval_log)  # save_results empties it
results = evaluator.save_results()  # merged with other runs' rows (other seeds)
if folder.reference:  # a replay of the reference's first episodes: how many outcomes match
    replayed = replay.check_run_folder(folder)

# %% [markdown]
# ## 8 · Tables, and the student against its teacher
#
# Cells pool the seeds' episodes, with Wilson 95% intervals (the mean over groups: a normal
# interval). The student's share of its teacher's success is computed **per seed** (the
# student of seed $s$ against the teacher of seed $s$, same layouts, same seed) on the mean over
# groups, with a Student-t 95% interval over seeds; the paired difference comes the same way.
# With one seed (smoke) there is no interval.

# %%
TEACHER, STUDENT = series.NF_IQL, VARIANTS["main"][3]
order = ([series.IL, TEACHER, STUDENT, Z0_ROW] + [VARIANTS[v][3] for v in VARIANTS if v != "main"]
         + [series.jacobi_row(k) for k in sorted({k for ks in jacobi_sweeps.values() for k in ks})])
# rows an older version of this notebook wrote into the same run folder acted at z = 0
OLDER_Z0 = (series.ONE_STEP_Z0_BEFORE, series.ONE_STEP_NO_STATE, series.ONE_STEP_NO_PRIOR, series.ONE_STEP_NO_DENOISE)


def table_header(b):
    older = [m for m in results.get(b.name, {}) if m in OLDER_Z0]
    return (f"One-step distillation, {b.title}, scale {SCALE}: flows sample at temperature {temperature}, the "
            f"one-step students too (row 'z = 0': the student's mode); student {d_cfg[folder.names[0]].steps} "
            f"steps, " + (f"ablations on the first {ABLATION_SEEDS} seed(s)" if ablated(b.name)
                          else "no ablations (run option ablation_benchmarks)")
            + (f"; rows {', '.join(repr(m) for m in older)} come from an older version and acted at z = 0"
               if older else ""))


folder.write_tables(results, table_header, order)


summary = {"scale": SCALE, "seed": SEED, "seeds": {name: folder.seeds(name) for name in folder.names},
           "temperature": temperature, "ablation_seeds": ABLATION_SEEDS,
           "distill_config": {name: cfg.to_dict() for name, cfg in d_cfg.items()},
           "parameter_counts": counts_of, "timing": timing, "branches": {name0: branch_stats},
           "agreement": agreement, "z_response": z_resp, "z_response_decoders": decoder_resp,
           "jacobi_sweeps": jacobi_sweeps, "benchmarks": folder.summaries(results),
           "inputs": folder.consumed}
for benchmark, entry in summary["benchmarks"].items():
    if not {TEACHER, STUDENT} <= set(results[benchmark]):
        continue
    groups = result_groups(results, benchmark)
    if not res.paired_seeds(results[benchmark][STUDENT], results[benchmark][TEACHER], groups):
        print(f"{benchmark}: no seed has every task yet (a cluster part): no student / teacher ratio here")
        continue
    ratio = res.seed_ratio(results[benchmark][STUDENT], results[benchmark][TEACHER], groups)
    diff = res.seed_difference(results[benchmark][STUDENT], results[benchmark][TEACHER], groups)
    entry[series.CLAIM["One-Step / NF-IQL"].summary] = ratio
    entry[series.CLAIM["One-Step - NF-IQL"].summary] = diff
    print(f"{benchmark}: student / teacher success per seed {[round(r, 3) for r in ratio['values']]} "
          f"(undefined where the teacher has 0 successes: seeds {ratio['undefined_seeds']}): mean {ratio['mean']:.3f}, 95% t-interval "
          f"[{ratio['ci'][0]:.3f}, {ratio['ci'][1]:.3f}]; student - teacher {diff['mean']:+.3f}, "
          f"[{diff['ci'][0]:+.3f}, {diff['ci'][1]:+.3f}] over {len(ratio['seeds'])} seed(s)")

# %%
fig = plots.success_figure(results, order)
save_figure(fig, paths.figures / "05_success.png")
plt.show()

# %% [markdown]
# ## 9 · What we measured, and checks
#
# - **speed**: section 2's time per chunk of the teacher's inverse and of one student pass, and
#   the sequential step counts ($H L$ against $L + 1$ stages);
# - **fidelity**: the per-stage alignment errors (section 5), the teacher-student action
#   difference on held-out contexts at $z = 0$ and at $T$, and how much of the teacher's
#   response to $z$ the student, its ablations and the Jacobi-$k$ decoders keep (section 6);
# - **behaviour**: success of IL, the teacher, the student at $T$ (the main row) and at $z = 0$,
#   the ablations and the teacher's Jacobi-$k$ decodes, on the same held-out layouts and seeds;
#   the student/teacher ratio per seed.
#
# At smoke the models train for a few steps: every number above only proves the code path.
# The ablation rows come from the first seed(s) only: compare them with the main student's
# row of the same seed, not with a pooled one.

# %%
summary["stage_wall_s"] = folder.wall_s
# None: an evaluation reused from an earlier stage's file (its eval log says which), not timed here
summary["eval_wall_s"] = {f"{e['dataset']}/{e['method']}/s{e['seed']}": None if "reused_from" in e else e["wall_s"]
                          for e in eval_log}
summary["train"] = {f"{n}/s{s}/{v}": {k: r["history"][k][-1] for k in r["history"] if k != "step"}
                    for (n, s, v), r in runs.items()}
summary["checkpoints"] = {f"{n}/s{s}": str(folder.checkpoint(series.STUDENT, n, s).name)
                          for (n, s, v) in runs if v == "main"}
# keep what a parallel run (other seeds) recorded
summary = folder.save_summary(summary,
                             keep=("train", "agreement", "z_response", "z_response_decoders", "jacobi_sweeps", "timing",
                                   "parameter_counts", "eval_wall_s"))
print(f"stage wall time {summary['stage_wall_s'] / 60:.1f} min")
for key, t in teachers.items():
    assert state_sha256(t) == teacher_hash[key], f"{key}: the teacher changed"
for benchmark, methods in results.items():
    for m, per_seed in methods.items():
        assert all(c["episodes"] > 0 for counts in per_seed.values() for c in counts.values()), m
assert all(folder.checkpoint(series.STUDENT, n, s).exists() for n in folder.names for s in folder.seeds(n))

# %% [markdown]
# ## What the reference found, and why
#
# The cell below reads the committed lite reference (`data/reference/lite/`: its files and the
# probes measured on it) and prints the rows this notebook compares and the findings, in the
# words the report code writes from those numbers (`romanflow_lite/tools/report/findings.py`).
# The student's response to $z$ (section 6's slope per action dimension) comes from the
# reference's `distill_summary.json` where notebook 05 recorded it there, and from the probe
# otherwise; the printout says which. How to read them:
#
# - **The student's share of its teacher's success**, sampled at the teacher's temperature (the
#   main row) and at $z = 0$, is a ratio per seed, set beside the paper's. (A reference written
#   before the main row sampled at $T$ holds the same two rows; the report reads both.)
# - **A slope well below 1** means the student moves with $z$ less than its teacher does: sampled
#   at $T$ it acts like its teacher sampled at a lower temperature, and at $z = 0$ like the
#   teacher's mode. That costs success exactly where the teacher needs its sampling, which the
#   teacher's own success at $z = 0$ shows (where the probe measured it). Sampling such a student
#   at a higher temperature is the test of that explanation: if its success rises towards the
#   teacher's, the missing response to $z$ was what cost it.
# - **What it does not explain.** A task where the gap stays at every temperature is lost to
#   the student's remaining action error, not to its response to $z$.

# %%
from romanflow_lite.tools import report
from romanflow_lite.tools.report import findings


def z_panel(ax, ref, b):  # how much of the teacher's response to z the student keeps
    response = findings.z_response(ref, b, probes)
    if response is None:
        ax.set_axis_off()
        return
    for dataset, slopes in response["slopes"].items():
        ax.plot(range(len(slopes)), slopes, "o-", label=dataset)
    dims = ((response["probe"] or {}).get("action_dims") or {}).get(b)
    width = max(len(s) for s in response["slopes"].values())
    ax.set_xticks(range(width), dims if dims and len(dims) == width else range(width), fontsize=8)
    ax.axhline(1.0, color="grey", lw=0.8, ls=":")
    source = "a probe" if response["probe"] is not None else "notebook 05"
    ax.set(title=f"{b}: how much of the teacher's response to z the student keeps ({source})",
           xlabel="action dimension", ylabel="slope of student on teacher (1: all of it)", ylim=(0, 1.1))
    ax.legend(fontsize=8)


# the committed lite reference at any SCALE of this notebook: its files, never this run's
shown, probes = report.show_stage_findings("distill")
if shown:
    fig = report.stage_findings_figure(shown, "distill", z_panel)
    save_figure(fig, paths.figures / "05_reference_findings.png")
    plt.show()

# %% [markdown]
# ## Summary
#
# - The AR-NF's inverse is $H \cdot L$ dependent steps; the student is one parallel pass of
#   $L + 1$ stages, with the teacher's encoder in front (a deployment keeps both).
# - The student reads out the teacher's states $h^{L-1}, \dots, h^0$ at successive depths
#   (eq. 14-15). Without that alignment only the end point is supervised, and the student's
#   inside is free to take any path (section 5's right panel).
# - The data branch supervises the student on latents of real behaviour, which sit at an RMS
#   near 1; the prior branch supervises it near $z = 0$ and at the temperature, where it is
#   deployed (section 3). The ablation without it shows what that region is worth.
# - A small action error is not enough: the student must also move with $z$ as the teacher
#   does (section 6's slope). A student that keeps only part of that response acts like a
#   teacher sampled at a lower temperature, which costs success wherever the teacher needs
#   its sampling.
# - The last data target is the clean chunk, so the student learns to remove the training
#   noise; whether that (or acting at $z = 0$ instead of sampling) changes success is what the
#   no-denoising row and the "z = 0" row of section 7 measure.
# - Eq. 14-17 rebuilt by hand on a real batch (the student's pass in numpy, the teacher's
#   inverse position by position, both losses and their sum written out) give the package's
#   numbers (section 3).

# %% [markdown]
# **Check your understanding**
#
# 1. The teacher computes the likelihood of a chunk in one parallel pass per block, yet needs
#    $H \cdot L$ dependent steps to sample one. Why the difference?
#
# <details><summary>Answer</summary>
#
# In the forward direction every input $h^{(l-1)}$ is known, so all positions' $(\mu_j, s_j) =
# T_l(C, h^{(l-1)}_{<j})$ come out of one masked pass. In the inverse, $h^{(l-1)}_{<j}$ are the
# outputs being computed: position $j$ can only be decoded once the positions before it are,
# and block $l - 1$ only once block $l$ is done: $H$ steps per block, $L$ blocks.
#
# </details>
#
# 2. The student starts from the latent of the **noised** chunk $\tilde a$, but its last
#    read-out is trained towards the **clean** $a$. What does the student learn from that, and
#    which read-out does get $\tilde a$ as its target?
#
# <details><summary>Answer</summary>
#
# It learns to remove the training noise while it inverts the flow: $\hat a$ maps the latent
# of $\tilde a$ to $a$. The read-out $u^{(L)}$ gets $h^0 = \tilde a$ (the flow's first state is
# its noised input, checked by hand in section 3), so the last stage turns $\tilde a$ into $a$.
#
# </details>
#
# 3. The student's second row acts at $z = 0$. Which branch of eq. 17 trains it there, and why
#    would the data branch alone not?
#
# <details><summary>Answer</summary>
#
# The prior branch: $z^p \sim \mathcal N(0, T_p^2 I)$ puts latents near 0 and at the
# temperature. Latents of dataset chunks look like draws of $\mathcal N(0, I)$ if the teacher
# fits the data, so in $Hd$ dimensions their RMS entry concentrates near 1 (section 3's
# histogram): the data branch almost never shows the student a $z$ near 0.
#
# </details>
#
# 4. The student's action error against the teacher is small. Why is that not yet evidence
#    that it samples like the teacher?
#
# <details><summary>Answer</summary>
#
# The error is dominated by how actions change with the context; the part that changes with
# $z$ can be a small share of it. A student that ignores $z$ and returns the teacher's mean
# over $z$ can have a small error and still lose the teacher's sampling. Section 6's slope of
# the student's $z$-dependent part on the teacher's measures that part alone.
#
# </details>

# %% [markdown]
# ## Exercises
#
# Each numeric exercise has a cell to fill in: set `answer_5_k` and run the cell; the check
# under it compares your answer with one computed from this notebook's own variables (it does
# nothing while the answer is `None`). Worked solutions are in
# `notebooks/solutions/05_solutions.ipynb`.
#
# **Exercise 5.1** Is the student at $z = 0$ closer to its teacher at $z = 0$ or to its
# teacher sampled at the temperature $T$? Measure it in action space on section 6's held-out
# contexts and latents for `name0`: the contexts of
# `data_of[name0].val.sample(min(len(data_of[name0].val), 512), np.random.default_rng(SEED + 1))`
# and $z = T\epsilon$ with $\epsilon$ drawn by `torch.randn(..., generator=torch.Generator().manual_seed(SEED + 1))`.
# Compute the mean squared difference per action entry between the main student of `seed0`
# at $z = 0$ and (a) the teacher's inverse at $z = 0$, (b) the teacher's inverse at those
# latents, and set `answer_5_1 = (a, b)`. With a lite run, ask the same in success: evaluate
# the teacher at $z = 0$ too (`evaluator.evaluate_model(name, "NF-IQL, z=0", teacher, 0.0, seed)`)
# and set its row beside the student's.

# %%
# Exercise 5.1: your answer, (mean squared difference to the teacher at z = 0, to the teacher at z = T eps)
answer_5_1 = None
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
# **Exercise 5.2** Set `prior_temperature` to 1.0, the paper's $\mathcal N(0, I)$. First the
# latents: draw $z^p \sim \mathcal N(0, I)$ for section 3's contexts, `z_data.shape` entries
# with `torch.Generator().manual_seed(SEED)`, and set `answer_5_2` to the ratio of their mean
# RMS entry per chunk (`rms` of section 3) to the data branch's (`branch_stats["data_rms_mean"]`).
# Section 3's two histograms now overlap. Then train that student
# (`folder.config(DistillConfig, name0, prior_temperature=1.0)`, checkpoint
# `folder.checkpoint(series.STUDENT, name0, seed0, tag="_prior1")`) and redo section 6's
# agreement at $z = 0$ and at $T$: which one changes, and why? (At smoke the solution shows the
# method; the comparison means something from lite on.)

# %%
# Exercise 5.2: your answer, the prior branch's mean RMS at T_p = 1 over the data branch's
answer_5_2 = None
if answer_5_2 is not None:  # self-check
    check_z = torch.randn(z_data.shape, generator=torch.Generator().manual_seed(SEED))
    expected = float(rms(check_z).mean()) / branch_stats["data_rms_mean"]
    assert abs(answer_5_2 - expected) < 1e-6, "not the ratio of the two branches' mean RMS entries"
    print("5.2: correct")

# %% [markdown]
# **Exercise 5.3** Give the student one stage fewer than the teacher has blocks. (a) What does
# the package do with $L - 1$ state read-outs against $L$ teacher states (try
# `distill.alignment_errors`)? (b) If one alignment target had to go, $u^{(L)} \approx h^0$
# would be the natural one: $h^0 = \tilde a$, which differs from $\hat a$'s target $a$ only by
# the training noise. Measure that: the mean squared difference per entry between $h^0$ and
# $a$ on section 3's batch (`distill.data_trajectory(teacher0.flow, b0["actions"], ctx0,
# torch.Generator().manual_seed(SEED))`; a trajectory's `states[-1]` is $h^0$), and set
# `answer_5_3`. Which number of the teacher's config should it be close to, and why is the
# action read-out not the one to drop?

# %%
# Exercise 5.3: your answer, the mean squared difference per entry between h^0 and the clean chunk
answer_5_3 = None
if answer_5_3 is not None:  # self-check: a~ = a + N(0, sigma^2 I), so about sigma^2 per entry
    expected = teacher0.flow_cfg.train_noise ** 2
    assert abs(answer_5_3 - expected) < 0.1 * expected, "h^0 - a is the training noise: compare with its variance"
    print("5.3: correct")
