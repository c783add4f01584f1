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
# # 01 · AR-NF likelihood from scratch
#
# **Prerequisites:** none in the series (the toy data is made here); probability densities
# and the Gaussian, the chain rule, PyTorch tensors and autograd.
#
# **Time:** smoke under 1 min, lite about 1.9 min, reference mode not measured yet on the 2-core CPU
#
# RoMAN-Flow's policy is an **autoregressive normalizing flow** (AR-NF): an invertible map
# $F_\theta$ from an action chunk $\mathbf a \in \mathbb R^{H\times d}$ to a Gaussian latent
# $\mathbf z$, conditioned on context tokens $\mathbf C$. This notebook builds its likelihood up
# from one dimension, checks every step numerically, and ends with the one property that shapes
# the rest of the course: the likelihood is one parallel pass, sampling is $H \cdot L$ sequential
# steps.
#
# **What you will learn**
#
# - the change-of-variables formula for an affine map, and why the log-determinant is just
#   $-\sum s$;
# - why an *autoregressive* affine map has a triangular Jacobian (checked with autograd);
# - why exact likelihood lets a flow fit a multimodal action distribution that a Gaussian policy
#   averages into a collision;
# - that the package's `ARFlow` computes exactly the equations written here, on the same weights;
# - how the sequential inverse scales with chunk length $H$ and number of blocks $L$.
#
# **Why it matters later.** Notebook 02 trains the flow by maximising $\log\pi_\theta(\mathbf a
# \mid c)$ on demonstration chunks (eq. 6). Notebook 03 (NF-IQL) *weights* that
# same $\log\pi_\theta$ by $\exp(\beta A)$ (`nf_iql_policy`): no sampling is needed, only the
# exact, parallel likelihood of dataset chunks. Acting, though, needs the inverse
# $F_\theta^{-1}$, which is sequential; notebook 05 distils it into a one-step student and
# notebook 06 times the two.

# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"  # unused here: the toy data is generated in memory
# Notebook knobs, one value per scale.
TRAIN_STEPS = {"smoke": 60, "lite": 1500, "full": 5000}   # gradient steps per toy model
N_TRAIN = {"smoke": 2048, "lite": 8192, "full": 32768}    # toy demonstrations
BATCH = 128
TIMING_REPEATS = {"smoke": 5, "lite": 15, "full": 31}     # timed calls per cell (median)
# Small models on a shared CPU: one thread avoids oversubscription (measured here: 2 threads
# were ~10x slower than 1 with other jobs running). The timing table records the count.
TORCH_THREADS = 1

# %%
import math

import matplotlib.pyplot as plt
import matplotlib.ticker
import numpy as np
import torch
from torch.distributions import Normal
from tqdm.auto import tqdm

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before anything else could import mujoco)
from romanflow_lite import series, toy
from romanflow_lite.base.files import load_checkpoint, run_paths, save_checkpoint, write_csv
from romanflow_lite.base.timer import time_calls
from romanflow_lite.config import FlowConfig, check_scale
from romanflow_lite.flow import ARFlow
from romanflow_lite.tools.plots import save_figure

check_scale(SCALE)
torch.manual_seed(SEED)
torch.set_num_threads(TORCH_THREADS)
paths = run_paths(RUN_DIR)
LITE_OR_BIGGER = SCALE != "smoke"   # quality claims are asserted only when training is long enough
print(f"scale={SCALE} seed={SEED} run_dir={paths.root} torch threads={torch.get_num_threads()}")


def show_figure(fig, name):
    """Save a figure as RUN_DIR/figures/01_<name>.png (atomically) and show it."""
    print("saved", save_figure(fig, paths.figures / f"01_{name}.png"))
    plt.show()


# %% [markdown]
# ## 1. Change of variables in one dimension
#
# Take one action number $a$ and a context-free affine map to a latent
# $$z = (a - \mu)\, e^{-s}, \qquad z \sim \mathcal N(0, 1).$$
# The map is invertible, $a = \mu + e^{s} z$. Probability mass is conserved:
# $p(a)\,|da| = p_0(z)\,|dz|$, so
# $$\log p(a) = \log p_0(z) + \log\left|\frac{dz}{da}\right| = \log\mathcal N(z; 0, 1) - s .$$
# $\mu$ shifts the density, $s$ is a log-scale: $e^{s}$ is the standard deviation in action
# units, and $-s$ is how much the map stretches (for $s < 0$) or squeezes space. Below we check
# three things: the density integrates to one, it equals `torch.distributions.Normal(mu, e^s)`,
# and it matches a histogram of samples pushed through the inverse.

# %%
mu, s = 0.3, -0.7


def log_p_affine(a, mu, s):
    """log p(a) for z = (a - mu) exp(-s), z ~ N(0, 1): the change of variables."""
    z = (a - mu) * math.exp(-s)
    return Normal(0.0, 1.0).log_prob(z) - s


grid = torch.linspace(-3.0, 3.0, 60_001, dtype=torch.float64)
density = log_p_affine(grid, mu, s).exp()
mass = torch.trapezoid(density, grid).item()
reference = Normal(torch.tensor(mu, dtype=torch.float64), math.exp(s)).log_prob(grid)
max_gap = (log_p_affine(grid, mu, s) - reference).abs().max().item()

gen = torch.Generator().manual_seed(SEED)
samples = mu + math.exp(s) * torch.randn(200_000, generator=gen)   # the inverse map
counts, edges = np.histogram(samples.numpy(), bins=80, range=(-1.0, 1.6), density=True)
centres = torch.tensor(0.5 * (edges[:-1] + edges[1:]))
hist_gap = np.abs(counts - log_p_affine(centres, mu, s).exp().numpy()).max()

print(f"integral of p(a) over the grid = {mass:.8f}")
print(f"max |log p - Normal(mu, e^s).log_prob| = {max_gap:.2e}")
print(f"max |histogram - p| = {hist_gap:.3f} (peak density {density.max():.3f})")
assert abs(mass - 1) < 1e-6
assert max_gap < 1e-10
assert hist_gap < 0.05 * density.max().item()

# %%
fig, (ax_z, ax_a) = plt.subplots(1, 2, figsize=(10, 3.6), layout="constrained")
zg = torch.linspace(-4, 4, 400)
ax_z.plot(zg, Normal(0.0, 1.0).log_prob(zg).exp(), color="C0")
ax_z.set(title="latent: $p_0(z)=\\mathcal{N}(0,1)$", xlabel="latent z (standard units)",
         ylabel="density (1 / standard unit)")
ax_a.bar(centres, counts, width=edges[1] - edges[0], alpha=0.35, color="C1",
         label="histogram of $a=\\mu+e^{s}z$")
ax_a.plot(grid, density, color="C1", label="$\\exp(\\log\\mathcal{N}(z)-s)$")
ax_a.set(title=f"action: $\\mu={mu}$, $s={s}$", xlabel="action a (task units)",
         ylabel="density (1 / task unit)", xlim=(-1.0, 1.6))
ax_a.legend(fontsize=8)
fig.suptitle("Change of variables: the density of an affine map")
show_figure(fig, "change_of_variables")

# %% [markdown]
# ## 2. Two positions, autoregressively
#
# An action chunk has several positions. An **autoregressive** affine flow transforms position
# $j$ with parameters that may depend on the context and on the *earlier* positions only:
# $$z_1 = (a_1 - \mu_1(c))\, e^{-s_1(c)}, \qquad
#   z_2 = (a_2 - \mu_2(c, a_1))\, e^{-s_2(c, a_1)} .$$
# Because $z_1$ does not depend on $a_2$, the Jacobian is lower triangular:
# $$\frac{\partial \mathbf z}{\partial \mathbf a} =
#   \begin{pmatrix} e^{-s_1} & 0 \\ \partial z_2/\partial a_1 & e^{-s_2}\end{pmatrix},
#   \qquad \log\left|\det \frac{\partial \mathbf z}{\partial \mathbf a}\right| = -(s_1 + s_2).$$
# The off-diagonal entry can be anything: $\mu_2$ and $s_2$ may be arbitrarily complicated
# (a transformer, in RoMAN-Flow) and the determinant stays the product of the diagonal.
# So $\log p(\mathbf a\mid c) = \log\mathcal N(\mathbf z; 0, I) - s_1 - s_2$ costs one pass.
# The inverse is different: $a_1 = \mu_1 + e^{s_1} z_1$ first, and only then can $\mu_2(c, a_1)$
# be computed to get $a_2$. That is the sequential inverse, in miniature.

# %%
def two_position_params(a1, c):
    """(mu_1, s_1) from the context only; (mu_2, s_2) from the context and a_1 (any functions)."""
    mu1, s1 = 0.4 * c, -0.5 + 0.3 * c
    mu2 = torch.sin(2.5 * a1) + 0.2 * c
    s2 = -1.0 + 0.5 * torch.tanh(2.0 * a1 * c)
    return mu1, s1, mu2, s2


def two_position_forward(a, c):
    """a = (a_1, a_2) -> z and the log-scales (s_1, s_2)."""
    mu1, s1, mu2, s2 = two_position_params(a[..., 0], c)
    z = torch.stack([(a[..., 0] - mu1) * torch.exp(-s1), (a[..., 1] - mu2) * torch.exp(-s2)], -1)
    return z, torch.stack([s1 * torch.ones_like(s2), s2], -1)


def two_position_log_prob(a, c):
    z, s_all = two_position_forward(a, c)
    return Normal(0.0, 1.0).log_prob(z).sum(-1) - s_all.sum(-1)


def two_position_inverse(z, c):
    """Sequential: a_1 first, then a_2 from parameters that need a_1."""
    mu1, s1, _, _ = two_position_params(torch.zeros_like(z[..., 0]), c)
    a1 = mu1 + torch.exp(s1 * torch.ones_like(z[..., 0])) * z[..., 0]
    _, _, mu2, s2 = two_position_params(a1, c)
    return torch.stack([a1, mu2 + torch.exp(s2) * z[..., 1]], -1)


c0 = torch.tensor(0.8, dtype=torch.float64)
a0 = torch.tensor([0.3, -0.2], dtype=torch.float64)
J = torch.autograd.functional.jacobian(lambda a: two_position_forward(a, c0)[0], a0)
z0, s0 = two_position_forward(a0, c0)
print("Jacobian dz/da (autograd):\n", J.numpy().round(4))
print("diagonal exp(-s):", torch.exp(-s0).numpy().round(4))
print(f"log|det J| = {torch.logdet(J).item():.6f}   -sum(s) = {-s0.sum().item():.6f}")
assert J[0, 1] == 0, "z_1 must not depend on a_2"
assert J[1, 0] != 0, "z_2 should depend on a_1 (otherwise the example teaches nothing)"
torch.testing.assert_close(torch.diagonal(J), torch.exp(-s0))
torch.testing.assert_close(torch.logdet(J), -s0.sum())

# The density of the two-position flow integrates to one over the plane (grid sum) ...
ax = torch.linspace(-5, 5, 2001, dtype=torch.float64)
A1, A2 = torch.meshgrid(ax, ax, indexing="ij")
p_grid = two_position_log_prob(torch.stack([A1, A2], -1), c0).exp()
mass_2d = (p_grid.sum() * (ax[1] - ax[0]) ** 2).item()
# ... and the sequential inverse undoes the forward pass.
z_test = torch.randn(1000, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(SEED))
roundtrip = (two_position_forward(two_position_inverse(z_test, c0), c0)[0] - z_test).abs().max()
print(f"2-D integral of p(a | c) = {mass_2d:.6f};  max |F(F^-1(z)) - z| = {roundtrip:.1e}")
assert abs(mass_2d - 1) < 1e-4
assert roundtrip < 1e-10

# %%
fig, (ax_p, ax_j) = plt.subplots(1, 2, figsize=(10, 4.2), layout="constrained",
                                gridspec_kw=dict(width_ratios=[1.4, 1]))
im = ax_p.contourf(A1.numpy(), A2.numpy(), p_grid.numpy(), levels=30, cmap="viridis")
fig.colorbar(im, ax=ax_p, label="density (1 / task unit$^2$)")
draws = two_position_inverse(z_test[:300], c0)
ax_p.scatter(draws[:, 0], draws[:, 1], s=3, color="white", alpha=0.6, label="inverse samples")
ax_p.set(title=f"two-position AR flow, c = {c0.item()}", xlabel="$a_1$ (task units)",
         ylabel="$a_2$ (task units)", xlim=(-1.5, 1.5), ylim=(-2, 2))
ax_p.legend(loc="upper left", fontsize=8)
ax_j.imshow(J.numpy(), cmap="coolwarm", vmin=-abs(J).max(), vmax=abs(J).max())
for (i, k), v in np.ndenumerate(J.numpy()):
    ax_j.text(k, i, f"{v:.3f}", ha="center", va="center")
ax_j.set(title="Jacobian $\\partial z / \\partial a$ (autograd)", xticks=[0, 1], yticks=[0, 1],
         xticklabels=["$a_1$", "$a_2$"], yticklabels=["$z_1$", "$z_2$"],
         xlabel="input position", ylabel="output position")
fig.suptitle("A triangular Jacobian: log det = $-(s_1+s_2)$")
show_figure(fig, "two_position_flow")

# %% [markdown]
# ## 3. A multimodal action problem: pass the obstacle above or below
#
# A point travels left to right through $H = 8$ waypoints; the action chunk is the $8\times 2$
# array of waypoints $(x_j, y_j)$. A round obstacle of radius $r$ sits at $(0, o)$ and the context
# is its offset $o$ (one context token, scaled to $[-1, 1]$). The demonstrator goes **over** it
# with probability $\sigma(-o/T)$ and **under** it otherwise: an obstacle shifted up is usually
# passed below, but near $o = 0$ both sides are about equally likely. So $\pi(\mathbf a\mid c)$
# is bimodal, with context-dependent mode weights.
#
# Two policies, both trained by maximum likelihood on the same chunks:
#
# - a **Gaussian MLP**: $\pi(\mathbf a\mid c) = \mathcal N(\mathbf a; m(c), \mathrm{diag}\,
#   \sigma(c)^2)$, the classic unimodal policy head;
# - the package **AR-NF** `ARFlow`: $L$ blocks of the autoregressive affine map of section 2,
#   with a prefix-causal transformer producing $(\mu_j, s_j)$ and alternating time order.
#
# The loss is the negative log-likelihood per action number, in **nats per dimension**:
# $-\frac{1}{Hd}\log\pi(\mathbf a\mid c)$ (eq. 6 divided by $Hd = 16$). As in the package, a small
# Gaussian noise of standard deviation `FlowConfig.train_noise` is added to training actions (here
# equal to the demonstrator's own jitter). We add it in `minibatch` rather than through
# `flow(a, c, noise=True)` so that both models see exactly the same noisy chunks.

# %%
task = toy.ObstacleTask()
DIMS = task.chunk * 2
data_gen = torch.Generator().manual_seed(SEED)
train_set = toy.sample_obstacle_paths(N_TRAIN[SCALE], task, data_gen)
test_set = toy.sample_obstacle_paths(4096, task, data_gen)   # held out: fresh offsets and sides
print(f"train {tuple(train_set.actions.shape)}, test {tuple(test_set.actions.shape)}; "
      f"passes above in train: {train_set.above.float().mean():.2f}")
assert not toy.hits_obstacle(test_set.actions, test_set.offset, task).any(), \
    "the demonstrator itself should never touch the obstacle"

# The toy flow is smaller than the MetaWorld policy: 16 numbers per chunk, two modes.
TOY_FLOW = {"smoke": dict(n_blocks=2, width=32, depth=1, heads=2),
            "lite": dict(n_blocks=4, width=64, depth=1, heads=4),
            "full": dict(n_blocks=6, width=64, depth=2, heads=4)}
flow_cfg = FlowConfig.at(SCALE, action_dim=2, chunk=task.chunk, context_dim=1, n_context=1,
                         train_noise=task.noise, **TOY_FLOW[SCALE])
flow = ARFlow(flow_cfg)
gauss = toy.GaussianMLP(context_numel=1, chunk=task.chunk, action_dim=2, width=64, depth=2)
print(flow_cfg)
print(f"flow parameters: {sum(p.numel() for p in flow.parameters()):,}; "
      f"Gaussian MLP parameters: {sum(p.numel() for p in gauss.parameters()):,}")


def minibatch(step):
    """A training minibatch that depends only on (SEED, step), so both models see the same."""
    g = torch.Generator().manual_seed(SEED * 1_000_003 + step)
    idx = torch.randint(len(train_set.actions), (BATCH,), generator=g)
    noisy = train_set.actions[idx] + flow_cfg.train_noise * torch.randn(BATCH, task.chunk, 2,
                                                                          generator=g)
    return noisy, train_set.context[idx]


@torch.no_grad()
def held_out_nats(log_prob_fn):
    """Held-out NLL in nats per dimension (no training noise)."""
    return toy.nats_per_dim(log_prob_fn(test_set.actions, test_set.context), DIMS)


def flow_loss(step):
    a, c = minibatch(step)
    return -flow(a, c).log_prob.mean() / DIMS


def gauss_loss(step):
    a, c = minibatch(step)
    return -gauss.log_prob(a, c).mean() / DIMS


# %% [markdown]
# Training (or loading the checkpoint written by an earlier run of this notebook into the same
# `RUN_DIR`). The checkpoint holds both models' weights, the flow's `FlowConfig` and the curves.
# The training curve lies above the held-out one because training chunks carry the extra
# `train_noise`; held-out chunks are scored as they are.

# %%
ckpt_path = paths.checkpoints / f"{series.TOY_FLOW}.pt"
steps = TRAIN_STEPS[SCALE]
if ckpt_path.exists():
    ckpt = load_checkpoint(ckpt_path)
    for key in ("flow_state_dict", "flow_config", "gauss_state_dict", "curves"):
        if key not in ckpt:
            raise KeyError(f"{ckpt_path}: checkpoint has no {key!r}; delete it to retrain")
    want = flow_cfg.to_dict()
    differ = {k: (ckpt["flow_config"].get(k), v) for k, v in want.items()
              if ckpt["flow_config"].get(k) != v}
    if differ:
        raise ValueError(f"{ckpt_path}: its flow_config differs from this notebook's in "
                         f"(checkpoint, notebook) = {differ}; delete the file or use another "
                         "RUN_DIR")
    flow.load_state_dict(ckpt["flow_state_dict"])
    gauss.load_state_dict(ckpt["gauss_state_dict"])
    curves = ckpt["curves"]
    print(f"loaded {ckpt_path} (trained {len(curves['flow_train'])} steps)")
else:
    every = max(steps // 20, 1)
    flow_train, flow_eval = toy.fit(flow_loss, flow.parameters(), steps, lr=1e-3, desc="AR-NF",
                                    evaluate=lambda: held_out_nats(flow.log_prob),
                                    eval_every=every)
    gauss_train, gauss_eval = toy.fit(gauss_loss, gauss.parameters(), steps, lr=1e-3,
                                      desc="Gaussian MLP",
                                      evaluate=lambda: held_out_nats(gauss.log_prob),
                                      eval_every=every)
    curves = dict(flow_train=flow_train, flow_eval=flow_eval,
                  gauss_train=gauss_train, gauss_eval=gauss_eval)
    save_checkpoint(dict(flow_state_dict=flow.state_dict(), flow_config=flow_cfg.to_dict(),
                         gauss_state_dict=gauss.state_dict(), curves=curves,
                         task=dict(vars(task)), seed=SEED, scale=SCALE), ckpt_path)
    print("saved", ckpt_path)
flow.eval()
gauss.eval()

# %%
nll_flow = held_out_nats(flow.log_prob)
nll_gauss = held_out_nats(gauss.log_prob)
print(f"held-out NLL: AR-NF {nll_flow:.3f} nats/dim, Gaussian MLP {nll_gauss:.3f} nats/dim")
assert math.isfinite(nll_flow) and math.isfinite(nll_gauss)
if LITE_OR_BIGGER:
    assert nll_flow < nll_gauss - 0.1, "the flow should model the two modes the Gaussian averages"

fig, ax = plt.subplots(figsize=(7, 3.8))
for name, color in (("flow", "C0"), ("gauss", "C3")):
    label = "AR-NF" if name == "flow" else "Gaussian MLP"
    train_curve = np.asarray(curves[f"{name}_train"])
    window = max(len(train_curve) // 50, 1)   # running mean: minibatch losses are noisy
    smooth = np.convolve(train_curve, np.ones(window) / window, mode="valid")
    ax.plot(np.arange(len(smooth)) + window - 1, smooth, color=color, alpha=0.5,
            label=f"{label}, train (running mean of {window})")
    ev = np.asarray(curves[f"{name}_eval"])
    ax.plot(ev[:, 0], ev[:, 1], "o-", ms=3, color=color, label=f"{label}, held out")
ax.set(title="Toy obstacle task: negative log-likelihood", xlabel="gradient step",
       ylabel="NLL (nats per action dimension)")
ax.legend(fontsize=8)
show_figure(fig, "training_curves")

# %% [markdown]
# ### Where do the samples go?
#
# The likelihood is one number; the picture explains it. For three obstacle offsets we draw
# 200 chunks from each policy (flow: $\mathbf z\sim\mathcal N(0, I)$ through the inverse) and
# plot them over the demonstrations at nearby offsets. The Gaussian's mean (dashed) runs
# between the two modes, which near $o = 0$ means straight through the obstacle.

# %%
def passes_above(actions, offset):
    """Which side of the obstacle a path is on where it passes it (the middle waypoints)."""
    mid = actions[:, task.chunk // 2 - 1: task.chunk // 2 + 1, 1].mean(1)
    return mid > offset


show_offsets = [-0.15, 0.0, 0.15]
sample_gen = torch.Generator().manual_seed(SEED + 1)
fig, axes = plt.subplots(1, 3, figsize=(14, 4.4), sharey=True, layout="constrained")
for ax, o in zip(axes, show_offsets):
    near = (train_set.offset - o).abs() < 0.02
    ctx = toy.context_of(torch.full((200,), o), task)
    with torch.no_grad():
        a_flow = flow.sample(ctx, generator=sample_gen)
        a_gauss = gauss.sample(ctx, generator=sample_gen)
        mean_path = gauss(ctx[:1])[0][0]
    for i, path in enumerate(train_set.actions[near][:60]):
        ax.plot(path[:, 0], path[:, 1], color="0.55", lw=3, alpha=0.25,
                label="demonstrations" if i == 0 else None)
    for name, draws, color in (("Gaussian MLP", a_gauss, "C3"), ("AR-NF", a_flow, "C0")):
        for i, path in enumerate(draws[:40]):
            ax.plot(path[:, 0], path[:, 1], ".-", ms=2, lw=0.6, color=color, alpha=0.5,
                    label=f"{name} samples" if i == 0 else None)
    ax.plot(mean_path[:, 0], mean_path[:, 1], "--", color="darkred", lw=2, label="Gaussian mean")
    ax.add_patch(plt.Circle((0, o), task.radius, color="k", alpha=0.3, label="obstacle"))
    hit_f = toy.hits_obstacle(a_flow, torch.full((200,), o), task).float().mean()
    hit_g = toy.hits_obstacle(a_gauss, torch.full((200,), o), task).float().mean()
    ax.set(title=f"obstacle offset o = {o:+.2f}\nhit rate: AR-NF {hit_f:.0%}, Gaussian {hit_g:.0%}",
           xlabel="x (task units)", xlim=(-0.9, 0.9), ylim=(-0.75, 0.75), aspect="equal")
axes[0].set_ylabel("y (task units)")
axes[0].legend(fontsize=7, loc="lower left")
fig.suptitle("Samples over the demonstrations (grey): the Gaussian averages the two modes",
             y=1.06)
show_figure(fig, "toy_samples")

# %% [markdown]
# Now over the whole held-out set: one sampled chunk per held-out context. We count how often
# a path enters the obstacle disc (segments between waypoints included), look at the height at
# which paths pass the obstacle, and, binned by offset, how often they pass above, against the
# demonstrator's $\sigma(-o/T)$. Note what the last panel alone would hide: a Gaussian whose mean
# sits between the modes also puts roughly the right share of samples on each side. Its problem
# is the mass in between, which the height histogram and the hit rate show.

# %%
with torch.no_grad():
    flow_draw = flow.sample(test_set.context, generator=sample_gen)
    gauss_draw = gauss.sample(test_set.context, generator=sample_gen)
    gauss_mean = gauss(test_set.context)[0]
hit_rate = {name: toy.hits_obstacle(a, test_set.offset, task).float().mean().item()
            for name, a in (("AR-NF samples", flow_draw), ("Gaussian samples", gauss_draw),
                            ("Gaussian mean", gauss_mean), ("demonstrations", test_set.actions))}
for name, rate in hit_rate.items():
    print(f"obstacle hit rate, {name:17s}: {rate:6.1%}")

bins = torch.linspace(-task.offset_range, task.offset_range, 11)
which = torch.bucketize(test_set.offset, bins[1:-1])
centres_o = 0.5 * (bins[:-1] + bins[1:])
above_flow = torch.stack([passes_above(flow_draw, test_set.offset)[which == k].float().mean()
                          for k in range(10)])
above_gauss = torch.stack([passes_above(gauss_draw, test_set.offset)[which == k].float().mean()
                           for k in range(10)])
above_true = torch.stack([toy.p_above(test_set.offset[which == k], task).mean()
                          for k in range(10)])
mode_gap = (above_flow - above_true).abs().max().item()
print(f"max over offset bins |P_flow(above) - P_demo(above)| = {mode_gap:.3f}")
assert flow_draw.shape == gauss_draw.shape == test_set.actions.shape
assert torch.isfinite(flow_draw).all() and torch.isfinite(gauss_draw).all()
if LITE_OR_BIGGER:
    assert hit_rate["AR-NF samples"] < 0.5 * hit_rate["Gaussian mean"], hit_rate
    assert hit_rate["AR-NF samples"] < 0.5 * hit_rate["Gaussian samples"], hit_rate
    assert mode_gap < 0.15, "the flow should also get the context-dependent mode weights right"

x_mid = toy.waypoint_x(task)[task.chunk // 2]
half_chord = math.sqrt(max(task.radius**2 - x_mid.item() ** 2, 0.0))   # obstacle half-height there
fig, (ax_hist, ax_p) = plt.subplots(1, 2, figsize=(12, 3.8), layout="constrained")
height_bins = np.linspace(-0.6, 0.6, 61)
for name, a, color in (("demonstrations", test_set.actions, "0.4"),
                       ("AR-NF samples", flow_draw, "C0"),
                       ("Gaussian MLP samples", gauss_draw, "C3")):
    height = a[:, task.chunk // 2 - 1: task.chunk // 2 + 1, 1].mean(1) - test_set.offset
    ax_hist.hist(height.numpy(), bins=height_bins, density=True, histtype="step", lw=1.5,
                 color=color, label=name)
ax_hist.axvspan(-half_chord, half_chord, color="k", alpha=0.15, label="inside the obstacle")
ax_hist.set(title="Height of the path where it passes the obstacle",
            xlabel="mean y of the two middle waypoints minus o (task units)",
            ylabel="density (1 / task unit)")
ax_hist.legend(fontsize=8)
o_fine = torch.linspace(-task.offset_range, task.offset_range, 200)
ax_p.plot(o_fine, toy.p_above(o_fine, task), color="k", label="demonstrator $\\sigma(-o/T)$")
ax_p.plot(centres_o, above_flow, "o-", color="C0", label="AR-NF samples")
ax_p.plot(centres_o, above_gauss, "s-", color="C3", label="Gaussian MLP samples")
ax_p.plot(centres_o, above_true, "x", color="k", label="demonstrator, same bins")
ax_p.set(title="Which side? Mode weights as a function of the context",
         xlabel="obstacle offset o (task units)", ylabel="P(pass above) (fraction)",
         ylim=(-0.05, 1.05))
ax_p.legend(fontsize=8)
fig.suptitle("Held-out contexts, one sampled chunk each")
show_figure(fig, "mode_probability")

# %% [markdown]
# ### The sampling temperature
#
# Every sample above drew $\mathbf z\sim\mathcal N(0, I)$ and inverted the flow (eq. 7). The
# policies of notebooks 02-06 sample at a *temperature* $T_z$ (the slider's T): $\mathbf z\sim\mathcal
# N(0, T_z^2 I)$, so $T_z = 0$ is one deterministic chunk per context and $T_z = 1$ the
# flow's own distribution (not to be confused with the demonstrator's side temperature in
# $\sigma(-o/T)$). Move the slider: for each $T_z$ of a grid the same draw of $\mathbf z$ is
# scaled by $T_z$ and inverted, once, before the slider appears, so moving it only picks
# precomputed samples. Watch where each mode goes: at $T_z = 0$ each offset gets one path on
# one side, and the other mode's share of the demonstrations is lost; as $T_z$ grows the
# second mode fills in, and above 1 the paths spread past the demonstrations towards the
# obstacle. The right panel follows the share passing above and the hit rate over the grid.

# %%
from IPython.display import display

from romanflow_lite.tools import widgets

T_GRID = [round(0.05 * k, 2) for k in range(31)]  # 0 to 1.5
per_offset = 200
ctx_T = toy.context_of(torch.tensor(show_offsets).repeat_interleave(per_offset), task)
z_T = torch.randn(len(ctx_T), task.chunk, 2, generator=torch.Generator().manual_seed(SEED + 2))
with torch.no_grad():  # one draw of z for every T_z (only its scale changes), in one batched inverse
    sampled = flow.inverse(torch.cat([T_z * z_T for T_z in T_GRID]), ctx_T.repeat(len(T_GRID), 1, 1)).actions
paths_T = {T_z: a.reshape(len(show_offsets), per_offset, task.chunk, 2).numpy()
           for T_z, a in zip(T_GRID, sampled.split(len(ctx_T)))}
demos_T = [train_set.actions[(train_set.offset - o).abs() < 0.02].numpy() for o in show_offsets]
temperature_explorer = widgets.TemperatureExplorer(
    paths_T, show_offsets, task, toy.p_above(torch.tensor(show_offsets), task).numpy(), demos_T, temperature=1.0)
display(temperature_explorer.widget)
for T_z in (0.0, 0.5, 1.0, 1.5):  # the numbers behind the slider, for papermill
    st = temperature_explorer.stats[T_z]
    print(f"T_z {T_z:.1f}: P(above) " + ", ".join(f"o {o:+.2f}: {p:.2f}" for o, p in zip(show_offsets, st["p_above"]))
          + f"; hit rate {st['hit_rate'].mean():.3f}; spread within a side {st['spread'].mean():.4f}")

# %% [markdown]
# ## 4. The package `ARFlow` is exactly this math
#
# `romanflow_lite.flow.ARFlow` stacks $L$ blocks. Block $l$ maps $\mathbf h^{(l-1)}$ to
# $\mathbf h^{(l)}$ with (eq. 3-4)
# $$(\boldsymbol\mu_j, \mathbf s_j) = T_l(\mathbf C, \mathbf h^{(l-1)}_{<j}), \qquad
#   \mathbf h^{(l)}_j = (\mathbf h^{(l-1)}_j - \boldsymbol\mu_j)\odot e^{-\mathbf s_j},$$
# and the likelihood is (eq. 5)
# $$\log\pi_\theta(\mathbf a\mid c) = \log\mathcal N(\mathbf z; 0, I) - \sum_{l=1}^{L}\sum_{j=1}^{H}
#   \sum_{k=1}^{d} s^{(l)}_{j,k}.$$
# How $T_l$ sees only $\mathbf h_{<j}$: the action tokens are **shifted right by one**, token
# $j$ carries $\mathbf h_{j-1}$ and token 0 carries a learned start token, and a prefix-causal
# mask lets token $j$ attend to the context and to tokens $\le j$. Position 0 therefore gets
# $(\mu_0, s_0)$ from the context alone. Odd blocks work on the time-reversed chunk, so that
# every position can depend on every other one somewhere in the stack. The log-scale is soft
# clipped, $s = b \tanh(\tilde s / b)$ with $b$ = `log_scale_bound`.
#
# Below, `block_by_hand` recomputes a block from its own weights **without the mask**: for
# position $j$ it feeds the transformer only the prefix it is allowed to see
# $[\mathbf C; \text{start}, \mathbf h_0, \dots, \mathbf h_{j-1}]$, so it cannot leak the future
# by construction. It must reproduce the block's parallel, masked output, the per-block
# log-scales, and `log_prob`.

# %%
from romanflow_lite.nets import prefix_causal_mask  # noqa: E402  (the mask of the context rows)


def block_by_hand(block, h_in, context):
    """One flow block, position by position, from the prefix each position may see."""
    H, n_ctx, bound = h_in.shape[1], context.shape[1], block.bound
    x = h_in.flip(1) if block.reverse else h_in          # the block's own time order
    ctx_tokens = block.context_in(context) + block.context_pos
    mu, s = [], []
    for j in range(H):
        # shift right by one: token 0 is the start token, token i carries x_{i-1}
        prev = block.action_in(x[:, :j])
        start = block.start.expand(len(x), 1, -1)
        tokens = torch.cat([start, prev], 1) + block.action_pos[: j + 1]
        seq = torch.cat([ctx_tokens, tokens], 1)
        # only the context rows need a mask (context never attends to actions); the prefix
        # itself contains nothing from position j or later
        out_j = block.transformer(seq, prefix_causal_mask(n_ctx, j + 1))[:, -1]
        mu_j, raw_s = block.head(out_j).chunk(2, dim=-1)
        mu.append(mu_j)
        s.append(bound * torch.tanh(raw_s / bound))
    mu, s = torch.stack(mu, 1), torch.stack(s, 1)
    if block.reverse:
        mu, s = mu.flip(1), s.flip(1)
    return (h_in - mu) * torch.exp(-s), s


a_ex, c_ex = test_set.actions[:64], test_set.context[:64]
with torch.no_grad():
    out = flow(a_ex, c_ex)
    h, log_det_by_hand = a_ex, torch.zeros(len(a_ex))
    for l, block in enumerate(flow.blocks):
        torch.testing.assert_close(h, out.states[l], atol=1e-5, rtol=1e-5)
        h_pkg, s_pkg = block(h, c_ex)
        h_next, s_hand = block_by_hand(block, h, c_ex)
        torch.testing.assert_close(h_next, h_pkg, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(s_hand, out.log_scales[l], atol=1e-5, rtol=1e-5)
        log_det_by_hand -= s_hand.sum(dim=(1, 2))
        print(f"block {l} ({'reversed' if block.reverse else 'natural'} order): "
              f"max |by hand - package| = {(h_next - h_pkg).abs().max():.1e}, "
              f"|s| up to {s_hand.abs().max():.2f}")
        h = h_next
    log_prob_by_hand = Normal(0.0, 1.0).log_prob(h).sum(dim=(1, 2)) + log_det_by_hand
torch.testing.assert_close(h, out.z, atol=1e-5, rtol=1e-5)
torch.testing.assert_close(log_prob_by_hand, out.log_prob, atol=1e-4, rtol=1e-5)
print(f"log_prob by hand vs package: max gap {(log_prob_by_hand - out.log_prob).abs().max():.1e}")

# %% [markdown]
# The same facts through autograd: the Jacobian of one block, flattened to
# $(Hd)\times(Hd)$, is triangular (lower in natural order, upper for a reversed block) with
# diagonal $e^{-s}$, and the log-determinant of the whole flow's Jacobian is $-\sum s$.
# Within one position the $d\times d$ sub-block is diagonal: $\mu_j$ and $s_j$ do not see
# $\mathbf h_j$ at all, so no dimension of position $j$ depends on another one.

# %%
a1, c1 = a_ex[:1], c_ex[:1]
shape = a1.shape


def flat_block(l, h_in):
    """h^{l-1} -> h^l for one example, flattened to a vector (for autograd's jacobian)."""
    return flow.blocks[l](h_in.reshape(shape), c1)[0].reshape(-1)


def flat_flow(a):
    return flow(a.reshape(shape), c1).z.reshape(-1)


pos = torch.arange(DIMS) // 2          # chunk position of each flattened entry
same = pos[:, None] == pos[None, :]
jacobians = []
for l in range(min(2, flow_cfg.n_blocks)):
    h_in = out.states[l][:1]
    Jl = torch.autograd.functional.jacobian(lambda v: flat_block(l, v), h_in.reshape(-1))
    s_l = out.log_scales[l][:1].reshape(-1)
    allowed = (pos[None, :] > pos[:, None]) if flow.blocks[l].reverse else \
        (pos[None, :] < pos[:, None])                        # rows: outputs, columns: inputs
    allowed = allowed | torch.eye(DIMS, dtype=torch.bool)
    assert Jl[~allowed].abs().max() == 0, f"block {l}: an output sees a position it must not"
    torch.testing.assert_close(torch.diagonal(Jl), torch.exp(-s_l), atol=1e-5, rtol=1e-4)
    jacobians.append(Jl)
J_flow = torch.autograd.functional.jacobian(flat_flow, a1.reshape(-1))
sign, logabsdet = torch.linalg.slogdet(J_flow)
print(f"whole flow: log|det dz/da| (autograd) = {logabsdet:.5f}, "
      f"-sum s = {-sum(s[:1].sum() for s in out.log_scales):.5f}")
torch.testing.assert_close(logabsdet, -sum(s[:1].sum() for s in out.log_scales),
                           atol=1e-3, rtol=1e-4)

# %%
fig, axes = plt.subplots(1, len(jacobians), figsize=(5.5 * len(jacobians), 4.6),
                         layout="constrained")
for l, (ax, Jl) in enumerate(zip(np.atleast_1d(axes), jacobians)):
    lim = Jl.abs().max().item()
    im = ax.imshow(Jl.numpy(), cmap="coolwarm", vmin=-lim, vmax=lim)
    order = "reversed order" if flow.blocks[l].reverse else "natural order"
    ax.set(title=f"block {l} ({order}): $\\partial h^{{{l + 1}}} / \\partial h^{{{l}}}$",
           xlabel="input entry (position x 2 + dim)", ylabel="output entry (position x 2 + dim)")
    ax.set(xticks=range(0, DIMS, 2), yticks=range(0, DIMS, 2))
    fig.colorbar(im, ax=ax, fraction=0.046, label="derivative (dimensionless)")
fig.suptitle("Jacobians of trained flow blocks are triangular (autograd)")
show_figure(fig, "block_jacobians")

# %% [markdown]
# Finally the inverse: blocks in reverse order, positions one at a time within each block.
# `decode="fast"` (the default) keeps a key-value cache of the context and the recovered
# positions, so each step feeds one new token (`decode.FastCache`, a CPU-tuned twin of the
# few-line `nets.KVCache` that `decode="reference"` uses); `decode="naive"` recomputes the whole
# prefix at every step. Both must return the original chunk and the same intermediate states as
# the forward pass.

# %%
with torch.no_grad():
    inv_cached = flow.inverse(out.z, c_ex, decode="fast")
    inv_naive = flow.inverse(out.z, c_ex, decode="naive")
a_cached, states_cached = inv_cached.actions, inv_cached.states
a_naive, states_naive = inv_naive.actions, inv_naive.states
gap_rt = (a_cached - a_ex).abs().max().item()
gap_cn = (a_cached - a_naive).abs().max().item()
print(f"max |F^-1(F(a)) - a| = {gap_rt:.1e};  max |cached - naive| = {gap_cn:.1e}")
assert gap_rt < 1e-4 and gap_cn < 1e-4
for l in range(flow_cfg.n_blocks):
    torch.testing.assert_close(states_cached[l], out.states[l], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(states_naive[l], out.states[l], atol=1e-4, rtol=1e-4)

# %% [markdown]
# ## 5. The price of sampling: the sequential inverse
#
# The forward pass (likelihood) is one masked transformer pass per block: $L$ passes, however
# long the chunk. The inverse needs $\mu_j$ before it can recover $\mathbf h_j$, so it makes
# $H$ sequential steps in each of the $L$ blocks: $H\cdot L$ steps, each one a (small)
# transformer call. With the cache a step costs one token's work; without it, step $j$
# reprocesses the whole prefix. We time the three at batch 1 (one robot, one decision) on the
# MetaWorld-sized policy of this scale ($d = 4$, two context tokens of width 64, the
# `FlowConfig` preset), untrained: the time does not depend on the weights. Medians over repeats,
# after warm-up; the three are timed in interleaved rounds so that load from other processes
# hits them alike.

# %%
CHUNKS, BLOCKS = (2, 4, 8, 16), (1, 2, 4, 8)
H_FIXED, L_FIXED = 8, 4
repeats = TIMING_REPEATS[SCALE]
threads = torch.get_num_threads()
timing_gen = torch.Generator().manual_seed(SEED)
cells = sorted({(H, L_FIXED) for H in CHUNKS} | {(H_FIXED, L) for L in BLOCKS})
rows = []
for H, L in tqdm(cells, desc="timing (H, L) cells"):
    cfg = FlowConfig.at(SCALE, chunk=H, n_blocks=L)
    f = ARFlow(cfg).eval()
    with torch.no_grad():
        for block in f.blocks:   # leave the identity init: give cached and naive work to agree on
            torch.nn.init.normal_(block.head.weight, std=0.05, generator=timing_gen)
        ctx = torch.randn(1, cfg.n_context, cfg.context_dim, generator=timing_gen)
        z = torch.randn(1, H, cfg.action_dim, generator=timing_gen)
        a_c, a_n = f.inverse(z, ctx, "fast").actions, f.inverse(z, ctx, "naive").actions
        assert (a_c - a_n).abs().max() < 1e-4, f"cached and naive inverse disagree at H={H}, L={L}"
        t = time_calls({"forward": lambda: f(a_c, ctx), "cached": lambda: f.inverse(z, ctx, "fast"),
                        "naive": lambda: f.inverse(z, ctx, "naive")}, repeats)
    rows.append(dict(chunk=H, n_blocks=L, sequential_steps=H * L, forward_ms=t["forward"]["median_ms"],
                     inverse_cached_ms=t["cached"]["median_ms"], inverse_naive_ms=t["naive"]["median_ms"],
                     batch=1, threads=threads, repeats=repeats, width=cfg.width,
                     depth=cfg.depth, action_dim=cfg.action_dim))

write_csv(paths.tables / "01_inverse_timing.csv",
          [{k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in r.items()} for r in rows])
print(f"threads={threads}, batch=1, median of {repeats}; "
      f"saved {paths.tables / '01_inverse_timing.csv'}")
print((paths.tables / "01_inverse_timing.csv").read_text())

# %%
def cell(H, L):
    return next(r for r in rows if r["chunk"] == H and r["n_blocks"] == L)


fig, (ax_h, ax_l) = plt.subplots(1, 2, figsize=(11, 4), sharey=True, layout="constrained")
for ax, sweep, fixed, xlabel in ((ax_h, [(H, L_FIXED) for H in CHUNKS], f"L = {L_FIXED} blocks",
                                  "chunk length H (positions)"),
                                 (ax_l, [(H_FIXED, L) for L in BLOCKS], f"H = {H_FIXED}",
                                  "number of blocks L")):
    xs = [H if ax is ax_h else L for H, L in sweep]
    for key, label, style in (("forward_ms", "forward (log-likelihood)", "o-"),
                              ("inverse_cached_ms", "inverse, KV cache", "s-"),
                              ("inverse_naive_ms", "inverse, naive recompute", "^-")):
        ax.plot(xs, [cell(H, L)[key] for H, L in sweep], style, label=label)
    ax.set(xscale="log", yscale="log", title=f"{fixed}, batch 1, {threads} thread(s)",
           xlabel=xlabel)
    ax.xaxis.set_major_locator(matplotlib.ticker.FixedLocator(xs))
    ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
ax_h.set_ylabel("median wall time (ms)")
ax_h.legend(fontsize=8)
fig.suptitle(f"Sampling is H*L sequential steps; the likelihood is L parallel passes "
             f"({SCALE} FlowConfig, width {rows[0]['width']})")
show_figure(fig, "inverse_timing")

big = cell(max(CHUNKS), L_FIXED)
per_step = [r["inverse_cached_ms"] / r["sequential_steps"] for r in rows]
print(f"H={big['chunk']}, L={big['n_blocks']}: inverse (cached) / forward = "
      f"{big['inverse_cached_ms'] / big['forward_ms']:.1f}x, "
      f"naive / cached = {big['inverse_naive_ms'] / big['inverse_cached_ms']:.2f}x")
print(f"cached inverse cost per sequential step: median {np.median(per_step):.3f} ms "
      f"(range {min(per_step):.3f}-{max(per_step):.3f})")
assert all(math.isfinite(r[k]) and r[k] > 0 for r in rows
           for k in ("forward_ms", "inverse_cached_ms", "inverse_naive_ms"))
# H*L = 64 one-token steps against 4 passes: even a noisy shared CPU keeps this ordering
assert big["inverse_cached_ms"] > 2 * big["forward_ms"], big

# %% [markdown]
# **Reading the timings** (the numbers depend on the machine and its load; the assertion above
# only checks the ordering). The forward pass hardly grows with $H$: one pass handles all
# positions at once. Both inverses grow with $H\cdot L$. At batch 1 a call into a small
# transformer is dominated by fixed per-call cost (Python, operator dispatch), not arithmetic, so
# one sequential step costs about as much as a whole block's forward pass, and the key-value
# cache gains little here: it saves arithmetic on a prefix of at most `n_context` $+ H$ tokens.
# It pays off for longer sequences, wider models and larger batches (notebook 06 measures it).
# Either way the $H\cdot L$ sequential steps remain; only a model that outputs the whole chunk
# in one pass, the one-step student of notebook 05, removes them.

# %% [markdown]
# ## Summary
#
# - For an affine map $z = (a-\mu)e^{-s}$ the change of variables gives
#   $\log p(a) = \log\mathcal N(z) - s$; checked by integration, against
#   `torch.distributions`, and against a histogram.
# - An autoregressive affine map has a triangular Jacobian whose diagonal is $e^{-s}$, so
#   $\log|\det| = -\sum s$ however complicated $\mu$ and $s$ are; checked with autograd on a
#   two-position flow, on trained package blocks, and on the whole flow.
# - With exact likelihood an AR-NF learns a *bimodal* conditional action distribution
#   (over or under the obstacle, with the right context-dependent odds), where a Gaussian
#   policy trained on the same data averages the modes and its mean path drives into the
#   obstacle. At `lite` scale the notebook asserts a lower held-out NLL and a much lower hit
#   rate for the flow.
# - The package `ARFlow` reproduces the inline equations on its own weights (shift-by-one with a
#   start token, prefix-causal mask, soft-clipped $s$, alternating time order), and its cached
#   and naive inverses recover the chunk and the forward pass's intermediate states.
# - The likelihood costs $L$ parallel passes; sampling costs $H\cdot L$ sequential steps. This is
#   why NF-IQL (notebook 03) is built to need only the likelihood of dataset chunks, and why
#   notebook 05 distils the inverse into a one-step student.

# %% [markdown]
# **Check your understanding**
#
# **Q1.** Why is the log-determinant of an autoregressive affine block $-\sum_j \mathbf 1^\top
# \mathbf s_j$, however complicated the networks that produce $\boldsymbol\mu_j$ and
# $\mathbf s_j$ are?
#
# <details><summary>Answer</summary>
#
# Position $j$'s output depends on $\mathbf h_j$ only through $(\mathbf h_j - \boldsymbol\mu_j)
# e^{-\mathbf s_j}$, and $\boldsymbol\mu_j, \mathbf s_j$ see only the earlier positions. So the
# Jacobian is triangular with $e^{-\mathbf s}$ on its diagonal, and a triangular matrix's
# determinant is the product of its diagonal. The networks only fill the off-diagonal part,
# which the determinant never reads (section 2 checks it with autograd).
#
# </details>
#
# **Q2.** Why does the likelihood of a chunk take $L$ parallel passes while drawing a chunk
# takes $H\cdot L$ sequential steps?
#
# <details><summary>Answer</summary>
#
# Scoring a dataset chunk knows every $\mathbf h^{(l-1)}_j$ in advance, so one masked pass
# computes all $(\boldsymbol\mu_j, \mathbf s_j)$ of a block at once. Sampling runs the map
# backwards: $\mathbf h^{(l-1)}_j = \boldsymbol\mu_j + e^{\mathbf s_j}\mathbf h^{(l)}_j$ needs
# $\boldsymbol\mu_j$, which needs $\mathbf h^{(l-1)}_{<j}$, the positions being recovered. So
# each block recovers its $H$ positions one after the other, and the $L$ blocks one after the
# other (section 5 times it).
#
# </details>
#
# **Q3.** The Gaussian MLP is trained by maximum likelihood on the two-mode obstacle data.
# Where does its mean path go, and why do its *samples* hit the obstacle so often although
# they land on both sides in roughly the right proportions?
#
# <details><summary>Answer</summary>
#
# The maximum-likelihood mean of a unimodal Gaussian is the average of the two modes: a path
# through the middle, into the obstacle near $o = 0$. To cover both modes its variance grows
# to span them, so much of its mass lies between them, where the obstacle is; sampling that
# density often lands inside. The side proportions can look right while the mass in between
# is wrong (section 3's height histogram shows it).
#
# </details>

# %% [markdown]
# ## Exercises
#
# Worked solutions: `notebooks/solutions/01_solutions.ipynb`. Each code cell below checks
# your answer once you replace `None` by it.
#
# **Exercise 1.1** Every block soft-clips its log-scale to $|s| < b$ (`log_scale_bound`). Show
# that a flow of $L$ blocks then has $\log\pi(\mathbf a\mid c)/(Hd) < -\tfrac12\log 2\pi + Lb$,
# whatever its weights, and give the lowest NLL per dimension (nats) that this scale's toy flow
# (`flow_cfg.n_blocks` blocks) could reach with $b = 0.5$. Compare it with the NLL the
# demonstrator's own jitter implies (a Gaussian of std `task.noise` per number:
# $\tfrac12\log(2\pi e\sigma^2)$) and with `nll_flow`: why does a tight bound hurt a two-mode
# fit? (Lite: retrain with `log_scale_bound=0.5` in a fresh `RUN_DIR` and see which quality
# checks fail.)

# %%
# Exercise 1.1: your answer
answer_1_1 = None
if answer_1_1 is not None:  # self-check
    import dataclasses
    tight = ARFlow(dataclasses.replace(flow_cfg, log_scale_bound=0.5))
    with torch.no_grad():  # the flow at its limit: mu = 0 and s = -b everywhere, scored at a = 0
        for block in tight.blocks:
            block.head.weight.zero_()
            d = flow_cfg.action_dim  # the head's outputs: d shifts mu, then d raw log-scales
            block.head.bias.copy_(torch.cat([torch.zeros(d), torch.full((d,), -1e4)]))
        floor = -tight(torch.zeros(1, task.chunk, d), test_set.context[:1]).log_prob.item() / DIMS
    assert abs(answer_1_1 - floor) < 1e-4, "bound log N(z) per number and each block's -s"
    print("correct")

# %% [markdown]
# **Exercise 1.2** With a single block (`n_blocks=1`, natural time order) the first waypoint
# is one Gaussian given the context, and every later one is Gaussian given the earlier ones.
# Such a flow can only tell the two modes apart from earlier waypoints that already differ.
# From the training demonstrations with $|o| < 0.05$, find the first waypoint index $j$ at
# which the mean $y$ of the paths that pass above and that of the paths that pass below differ
# by more than 4 × `task.noise`. What does that mean for where a one-block flow can put two
# modes? (Lite: train the one-block flow and compare its samples and hit rate with section 3's.)

# %%
# Exercise 1.2: your answer
answer_1_2 = None
if answer_1_2 is not None:  # self-check
    near = train_set.offset.abs() < 0.05
    gap = (train_set.actions[near & train_set.above, :, 1].mean(0)
           - train_set.actions[near & ~train_set.above, :, 1].mean(0)).abs()
    assert answer_1_2 == int(torch.nonzero(gap > 4 * task.noise)[0]), \
        "compare the two sides' mean y waypoint by waypoint"
    print("correct")

# %% [markdown]
# **Exercise 1.3** In `block_by_hand`, feed position $j$ the prefix *including*
# $\mathbf h_j$ (drop the shift by one: no start token, tokens $\mathbf h_0..\mathbf h_j$).
# Which assertion of section 4 breaks first, and what happens to the block's Jacobian diagonal
# and to $\log|\det| = -\sum s$?
