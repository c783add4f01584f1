"""Tests of romanflow_lite.toy against brute-force computations."""
import math

import pytest
import torch

from romanflow_lite import toy
from romanflow_lite.toy import GaussianMLP, ObstacleTask

TASK = ObstacleTask()


def test_samples_have_the_documented_shapes_and_ranges():
    g = torch.Generator().manual_seed(0)
    b = toy.sample_obstacle_paths(500, TASK, g)
    assert b.context.shape == (500, 1, 1)
    assert b.actions.shape == (500, TASK.chunk, 2)
    assert b.offset.shape == b.above.shape == (500,)
    assert b.context.abs().max() <= 1.0
    assert b.actions.abs().max() < 1.0
    # the context is the offset, rescaled
    torch.testing.assert_close(b.context.reshape(-1) * TASK.offset_range, b.offset)


def test_side_frequency_follows_the_sigmoid():
    g = torch.Generator().manual_seed(1)
    b = toy.sample_obstacle_paths(40_000, TASK, g)
    edges = torch.linspace(-TASK.offset_range, TASK.offset_range, 6)
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (b.offset >= lo) & (b.offset < hi)
        expected = toy.p_above(b.offset[sel], TASK).mean()
        observed = b.above[sel].float().mean()
        se = math.sqrt(expected * (1 - expected) / sel.sum()) + 1e-3
        assert abs(observed - expected) < 5 * se, (lo, hi, observed, expected)
    # an obstacle shifted up is passed below more often, and vice versa
    assert b.above[b.offset > 0.15].float().mean() < 0.2
    assert b.above[b.offset < -0.15].float().mean() > 0.8


def test_same_seed_same_data():
    a = toy.sample_obstacle_paths(10, TASK, torch.Generator().manual_seed(3))
    b = toy.sample_obstacle_paths(10, TASK, torch.Generator().manual_seed(3))
    torch.testing.assert_close(a.actions, b.actions)


def _brute_force_clearance(path, offset, k=2001):
    """Distance from (0, offset) to many points spread along every segment."""
    t = torch.linspace(0, 1, k)[:, None]
    pts = torch.cat([p0 + t * (p1 - p0) for p0, p1 in zip(path[:-1], path[1:])])
    return (pts - torch.tensor([0.0, float(offset)])).norm(dim=-1).min()


def test_path_clearance_matches_dense_sampling_of_the_polyline():
    g = torch.Generator().manual_seed(2)
    paths = torch.rand(6, 5, 2, generator=g) * 2 - 1
    offsets = torch.rand(6, generator=g) - 0.5
    got = toy.path_clearance(paths, offsets)
    for i in range(6):
        assert abs(got[i] - _brute_force_clearance(paths[i], offsets[i])) < 1e-3


def test_demonstrator_modes_clear_the_obstacle_and_their_average_does_not():
    offsets = torch.linspace(-0.05, 0.05, 11)
    up = toy.mode_paths(offsets, torch.ones(11, dtype=torch.bool), TASK)
    down = toy.mode_paths(offsets, torch.zeros(11, dtype=torch.bool), TASK)
    assert not toy.hits_obstacle(up, offsets, TASK).any()
    assert not toy.hits_obstacle(down, offsets, TASK).any()
    # the mean of the two modes is the straight-through path
    assert toy.hits_obstacle(0.5 * (up + down), offsets, TASK).all()


def test_gaussian_log_prob_matches_torch_distributions():
    torch.manual_seed(0)
    model = GaussianMLP(context_numel=1, chunk=4, action_dim=3, width=16, depth=2)
    ctx = torch.randn(7, 1, 1)
    a = torch.randn(7, 4, 3)
    mean, log_std = model(ctx)
    ref = torch.distributions.Normal(mean, log_std.exp()).log_prob(a).sum(dim=(1, 2))
    torch.testing.assert_close(model.log_prob(a, ctx), ref)


def test_gaussian_fit_puts_its_mean_between_two_modes():
    """The maximum-likelihood diagonal Gaussian of a two-point mixture has the mixture's mean."""
    torch.manual_seed(0)
    model = GaussianMLP(context_numel=1, chunk=1, action_dim=1, width=16, depth=1)
    ctx = torch.zeros(512, 1, 1)
    a = torch.where(torch.rand(512, 1, 1) < 0.5, -0.5, 0.5) + 0.01 * torch.randn(512, 1, 1)
    toy.fit(lambda step: -model.log_prob(a, ctx).mean(), model.parameters(), steps=400,
            lr=1e-2, desc="gauss")
    mean, log_std = model(ctx[:1])
    assert abs(mean.item() - a.mean().item()) < 0.05
    assert abs(log_std.exp().item() - a.std().item()) < 0.05


def test_gaussian_rejects_wrong_action_shape():
    model = GaussianMLP(1, 4, 2)
    with pytest.raises(ValueError, match=r"\(B, 4, 2\)"):
        model.log_prob(torch.zeros(3, 4, 3), torch.zeros(3, 1, 1))
    with pytest.raises(ValueError, match="context"):
        model(torch.zeros(3, 1, 2))


def test_fit_reduces_a_quadratic_and_stops_on_nan():
    w = torch.nn.Parameter(torch.tensor([3.0]))
    losses, evals = toy.fit(lambda step: ((w - 1) ** 2).sum(), [w], steps=300, lr=0.1,
                            evaluate=lambda: abs(w.item() - 1), eval_every=100)
    assert len(losses) == 300 and losses[-1] < 1e-3 < losses[0]
    assert [step for step, _ in evals] == [0, 100, 200, 300]
    assert evals[0][1] == pytest.approx(2.0) and evals[-1][1] < 0.05
    with pytest.raises(FloatingPointError, match="step 0"):
        toy.fit(lambda step: w.sum() * float("nan"), [w], steps=5)


def test_nats_per_dim():
    assert toy.nats_per_dim(torch.tensor([-4.0, -8.0]), 2) == pytest.approx(3.0)


def test_bad_task_and_inputs_are_named():
    with pytest.raises(ValueError, match="chunk"):
        ObstacleTask(chunk=1)
    with pytest.raises(ValueError, match="radius"):
        ObstacleTask(radius=0)
    with pytest.raises(ValueError, match=r"\(B, H, 2\)"):
        toy.path_clearance(torch.zeros(2, 3), torch.zeros(2))
    with pytest.raises(ValueError, match="offsets"):
        toy.path_clearance(torch.zeros(2, 3, 2), torch.zeros(3))
