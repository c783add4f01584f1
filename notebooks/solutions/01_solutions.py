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
# # Solutions · 01 AR-NF likelihood from scratch
#
# Worked solutions to the exercises of notebook 01, with the notebook's own self-checks. It
# loads the toy flow that notebook 01 saved in `RUN_DIR/checkpoints/` and redraws the same toy
# data, so run that notebook first at the same scale and `RUN_DIR`.

# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"  # unused here, as in notebook 01
TORCH_THREADS = 1

# %%
import dataclasses
import math

import matplotlib.pyplot as plt
import torch

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from romanflow_lite import series, toy
from romanflow_lite.base.files import load_checkpoint, run_paths
from romanflow_lite.config import FlowConfig
from romanflow_lite.flow import ARFlow
from romanflow_lite.nets import prefix_causal_mask

torch.set_num_threads(TORCH_THREADS)
# notebook 01's knobs, which fix its toy data and training length
TRAIN_STEPS = {"smoke": 60, "lite": 1500, "full": 5000}
N_TRAIN = {"smoke": 2048, "lite": 8192, "full": 32768}
BATCH = 128

task = toy.ObstacleTask()
DIMS = task.chunk * 2
data_gen = torch.Generator().manual_seed(SEED)  # drawn in notebook 01's order: train, then test
train_set = toy.sample_obstacle_paths(N_TRAIN[SCALE], task, data_gen)
test_set = toy.sample_obstacle_paths(4096, task, data_gen)
ckpt = load_checkpoint(run_paths(RUN_DIR).checkpoints / f"{series.TOY_FLOW}.pt")
flow_cfg = FlowConfig(**ckpt["flow_config"])
flow = ARFlow(flow_cfg)
flow.load_state_dict(ckpt["flow_state_dict"])
flow.eval()


@torch.no_grad()
def held_out_nats(model):
    return toy.nats_per_dim(model.log_prob(test_set.actions, test_set.context), DIMS)


@torch.no_grad()
def hit_rate(model, seed=SEED + 1):
    """Share of held-out contexts whose sampled path enters the obstacle (one draw each)."""
    draw = model.sample(test_set.context, generator=torch.Generator().manual_seed(seed))
    return toy.hits_obstacle(draw, test_set.offset, task).float().mean().item()


def train_toy_flow(cfg, desc):
    """A toy flow trained as notebook 01 trains its own: same minibatches, steps and noise."""
    model = ARFlow(cfg)

    def loss(step):
        g = torch.Generator().manual_seed(SEED * 1_000_003 + step)
        idx = torch.randint(len(train_set.actions), (BATCH,), generator=g)
        noisy = train_set.actions[idx] + cfg.train_noise * torch.randn(BATCH, task.chunk, 2, generator=g)
        return -model(noisy, train_set.context[idx]).log_prob.mean() / DIMS
    toy.fit(loss, model.parameters(), TRAIN_STEPS[SCALE], lr=1e-3, desc=desc)
    return model.eval()


nll_flow = held_out_nats(flow)
print(f"notebook 01's toy flow: {flow_cfg.n_blocks} blocks, held-out NLL {nll_flow:.3f} nats/dim, "
      f"hit rate {hit_rate(flow):.1%}")

# %% [markdown]
# ## Exercise 1.1
#
# The likelihood is $\log\pi = \log\mathcal N(\mathbf z; 0, I) - \sum_{l,j,k} s^{(l)}_{j,k}$.
# The first term is at most $-\tfrac{Hd}{2}\log 2\pi$ (at $\mathbf z = 0$), and each of the
# $L\cdot Hd$ log-scales is above $-b$, so $-\sum s < LHd\,b$. Per dimension:
# $$\frac{\log\pi(\mathbf a\mid c)}{Hd} < -\tfrac12\log 2\pi + Lb,\qquad
#   \text{NLL per dimension} > \tfrac12\log 2\pi - Lb .$$
# In words: $L$ blocks can shrink space around a chunk by at most $e^{-Lb}$ per number, so no
# density of the flow is narrower than a Gaussian of std $e^{-Lb}$ per number.

# %%
b = 0.5
answer_1_1 = 0.5 * math.log(2 * math.pi) - flow_cfg.n_blocks * b
jitter = 0.5 * math.log(2 * math.pi * math.e * task.noise ** 2)
print(f"L = {flow_cfg.n_blocks}, b = {b}: NLL per dim > {answer_1_1:.3f} nats "
      f"(narrowest std e^(-Lb) = {math.exp(-flow_cfg.n_blocks * b):.3f} task units)")
print(f"the demonstrator's jitter (std {task.noise}): {jitter:.3f} nats/dim; "
      f"notebook 01's flow (b = {flow_cfg.log_scale_bound}): {nll_flow:.3f}")

# Exercise 1.1: the notebook's self-check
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
# Each of the data's modes is a Gaussian of std `task.noise` per number, and its NLL (printed
# above) lies far below the floor at $b = 0.5$. A flow
# held above the floor cannot make each mode as narrow as the data's: the density it can
# afford is wider than the gap between the modes allows, so its mass spills into the space
# between them, which is where the obstacle is. The retraining below (notebook 01's steps at
# this scale) shows the held-out NLL stopping above the floor. At lite the quality checks on
# the NLL and on the hit rate are the ones to watch; at smoke the flow is barely trained either
# way, so only the floor is meaningful.

# %%
tight_flow = train_toy_flow(dataclasses.replace(flow_cfg, log_scale_bound=b), "AR-NF, b = 0.5")
nll_tight = held_out_nats(tight_flow)
print(f"b = {b}: held-out NLL {nll_tight:.3f} nats/dim (floor {answer_1_1:.3f}), "
      f"hit rate {hit_rate(tight_flow):.1%}; b = {flow_cfg.log_scale_bound}: {nll_flow:.3f}, "
      f"{hit_rate(flow):.1%}")
assert nll_tight > answer_1_1

# %% [markdown]
# ## Exercise 1.2
#
# Compare the mean $y$ of the two sides waypoint by waypoint, near $o = 0$ where both sides are
# common. The path bends around the obstacle over the middle of the chunk and is flat at both
# ends, so the sides are close together at the first waypoint and apart from the second on.

# %%
near = train_set.offset.abs() < 0.05
gap = (train_set.actions[near & train_set.above, :, 1].mean(0)
       - train_set.actions[near & ~train_set.above, :, 1].mean(0)).abs()
answer_1_2 = int(torch.nonzero(gap > 4 * task.noise)[0])
print("gap between the sides per waypoint (task units):", gap.numpy().round(3))
print(f"first waypoint apart by more than 4 x {task.noise}: j = {answer_1_2}")

# Exercise 1.2: the notebook's self-check
if answer_1_2 is not None:  # self-check
    near = train_set.offset.abs() < 0.05
    gap = (train_set.actions[near & train_set.above, :, 1].mean(0)
           - train_set.actions[near & ~train_set.above, :, 1].mean(0)).abs()
    assert answer_1_2 == int(torch.nonzero(gap > 4 * task.noise)[0]), \
        "compare the two sides' mean y waypoint by waypoint"
    print("correct")

# %% [markdown]
# What it means. With one natural-order block, $a_0$ is a single Gaussian given $c$, and
# $a_1$ is a single Gaussian given $(c, a_0)$. The marginal of $a_1$ can still have two modes,
# but only if $a_0$ already says which side the path takes, and at $j = 0$ the sides are
# less than two jitter standard deviations apart: the choice of side has to be read from
# noise. A reversed block, or a second block, lets the side be decided at a position where it
# is visible. Below, a one-block flow trained like notebook 01's, against it; the figure shows
# where each puts its samples at $o = 0$.

# %%
one_block = train_toy_flow(dataclasses.replace(flow_cfg, n_blocks=1), "AR-NF, 1 block")
print(f"1 block: held-out NLL {held_out_nats(one_block):.3f} nats/dim, hit rate {hit_rate(one_block):.1%}; "
      f"{flow_cfg.n_blocks} blocks: {nll_flow:.3f}, {hit_rate(flow):.1%}")
ctx0 = toy.context_of(torch.zeros(200), task)
fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True, layout="constrained")
for ax, (label, model) in zip(axes, ((f"{flow_cfg.n_blocks} blocks (notebook 01)", flow),
                                     ("1 block", one_block))):
    with torch.no_grad():
        draws = model.sample(ctx0, generator=torch.Generator().manual_seed(SEED))
    for path in draws[:60]:
        ax.plot(path[:, 0], path[:, 1], ".-", ms=2, lw=0.6, alpha=0.5, color="C0")
    ax.add_patch(plt.Circle((0, 0), task.radius, color="k", alpha=0.3))
    ax.set(title=f"{label}: samples at o = 0", xlabel="x (task units)", xlim=(-0.9, 0.9),
           ylim=(-0.75, 0.75), aspect="equal")
axes[0].set_ylabel("y (task units)")
fig.suptitle(f"Where a flow can split the modes ({SCALE}, {TRAIN_STEPS[SCALE]} training steps)")
plt.show()

# %% [markdown]
# ## Exercise 1.3
#
# Without the shift, position $j$'s parameters come from tokens $\mathbf h_0..\mathbf h_j$:
# $\boldsymbol\mu_j$ and $\mathbf s_j$ now depend on $\mathbf h_j$ itself. The first assertion
# to break is the very first comparison with the package, `assert_close(h_next, h_pkg)` at
# block 0: the package's block feeds the start token and the shifted prefix, so the two no
# longer compute the same function. (The check on `out.states[0]` before it compares the
# input, the chunk itself, and still passes.) The map is no longer the affine map of eq. 4:
# $\partial h^{(l)}_j/\partial h^{(l-1)}_j = e^{-s_j} - (h_j - \mu_j)e^{-s_j}\,\partial s_j/\partial h_j
# - e^{-s_j}\,\partial\mu_j/\partial h_j$, so the diagonal differs from $e^{-s}$, and
# $\log|\det|$ differs from $-\sum s$: the likelihood the flow would report is wrong. (The
# Jacobian stays triangular, so the map could still be invertible, but not position by
# position in closed form.) The cells below make the change and show both.

# %%
def leaky_block_by_hand(block, h_in, context):
    """block_by_hand of notebook 01 without the shift: position j sees h_0..h_j."""
    H, n_ctx, bound = h_in.shape[1], context.shape[1], block.bound
    x = h_in.flip(1) if block.reverse else h_in
    ctx_tokens = block.context_in(context) + block.context_pos
    mu, s = [], []
    for j in range(H):
        tokens = block.action_in(x[:, : j + 1]) + block.action_pos[: j + 1]
        out_j = block.transformer(torch.cat([ctx_tokens, tokens], 1), prefix_causal_mask(n_ctx, j + 1))[:, -1]
        mu_j, raw_s = block.head(out_j).chunk(2, dim=-1)
        mu.append(mu_j)
        s.append(bound * torch.tanh(raw_s / bound))
    mu, s = torch.stack(mu, 1), torch.stack(s, 1)
    if block.reverse:
        mu, s = mu.flip(1), s.flip(1)
    return (h_in - mu) * torch.exp(-s), s


block0 = flow.blocks[0]
a_ex, c_ex = test_set.actions[:64], test_set.context[:64]
with torch.no_grad():
    h_pkg, _ = block0(a_ex, c_ex)
    h_leak, s_leak = leaky_block_by_hand(block0, a_ex, c_ex)
try:
    torch.testing.assert_close(h_leak, h_pkg, atol=1e-5, rtol=1e-5)
    broke = None
except AssertionError as e:
    broke = str(e).splitlines()[0]
print(f"block 0, leaky vs package: max gap {(h_leak - h_pkg).abs().max():.2e}; assert_close: {broke}")
assert broke is not None, "the leaky block should not match the package"

a1, c1 = a_ex[:1], c_ex[:1]
J = torch.autograd.functional.jacobian(
    lambda v: leaky_block_by_hand(block0, v.reshape(a1.shape), c1)[0].reshape(-1), a1.reshape(-1))
with torch.no_grad():
    s1 = leaky_block_by_hand(block0, a1, c1)[1].reshape(-1)
diag_gap = (torch.diagonal(J) - torch.exp(-s1)).abs().max().item()
logdet_gap = abs(torch.linalg.slogdet(J)[1].item() + s1.sum().item())
print(f"leaky block: max |diag J - exp(-s)| = {diag_gap:.2e}, |log|det J| - (-sum s)| = {logdet_gap:.2e}")
