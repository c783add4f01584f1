# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 01 · AR-NF likelihood from scratch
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
# \mid c)$ on demonstration chunks (eq. 6). Notebook 03 (NF-IQL) *weights* that same
# $\log\pi_\theta$ by $\exp(\beta A)$ (eq. 12): no sampling is needed, only the exact, parallel
# likelihood of dataset chunks. Acting, though, needs the inverse $F_\theta^{-1}$, which is
# sequential; notebook 05 distils it into a one-step student and notebook 06 times the two.

# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"  # unused here: the toy data is generated in memory
# Notebook knobs, one value per scale.
TRAIN_STEPS = {"smoke": 60, "lite": 2500, "full": 6000}   # gradient steps per toy model
N_TRAIN = {"smoke": 2048, "lite": 8192, "full": 32768}    # toy demonstrations
TIMING_REPEATS = {"smoke": 3, "lite": 15, "full": 31}     # timed calls per cell (median)

# %%
import math

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import torch
from torch.distributions import Normal

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before anything else could import mujoco)
from romanflow_lite import toy
from romanflow_lite.config import FlowConfig, check_scale
from romanflow_lite.flow import ARFlow
from romanflow_lite.io import load_checkpoint, run_paths, save_checkpoint, write_text

check_scale(SCALE)
torch.manual_seed(SEED)
paths = run_paths(RUN_DIR)
LITE_OR_BIGGER = SCALE != "smoke"   # quality claims are asserted only when training is long enough
print(f"scale={SCALE} seed={SEED} run_dir={paths.root} torch threads={torch.get_num_threads()}")


def save_figure(fig, name):
    """Save a figure as RUN_DIR/figures/01_<name>.png (atomically) and show it."""
    target = paths.figures / f"01_{name}.png"
    from romanflow_lite.io import atomic_path
    with atomic_path(target) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    print("saved", target)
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
fig, (ax_z, ax_a) = plt.subplots(1, 2, figsize=(10, 3.4))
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
save_figure(fig, "change_of_variables")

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
fig, (ax_p, ax_j) = plt.subplots(1, 2, figsize=(10, 4), gridspec_kw=dict(width_ratios=[1.4, 1]))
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
save_figure(fig, "two_position_flow")
