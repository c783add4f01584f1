"""The IL stage plumbing on a tiny in-memory dataset: split, windows, train, reload, act."""
import numpy as np
import pytest
import torch

from romanflow_lite import il, stages
from romanflow_lite.config import FlowConfig, ILConfig
from romanflow_lite.sim.benchmarks import METAWORLD
from romanflow_lite.data import Dataset

from conftest import make_episode


def fake_metaworld_dataset(tasks=("reach", "push"), per_task=4, T=15, seed=0):
    rng = np.random.default_rng(seed)
    eps = [make_episode(rng, T, 39, 4, task=task, goal_id=i, seed=i, demo=f"demo_{n}")
           for n, (task, i) in enumerate((t, i) for t in tasks for i in range(per_task))]
    return Dataset(path="fake.hdf5", attrs={}, episodes=eps)

def test_stage_round_trip(tmp_path):
    data = stages.prepare(fake_metaworld_dataset(), METAWORLD, val_fraction=0.25)
    assert data.n_tasks == 50 and data.obs_dim == 39 and data.tasks == ["push", "reach"]
    val_eps = {int(e) for e in np.unique(data.val.episode)}
    assert len(val_eps) == 2  # one validation episode per task
    torch.testing.assert_close(torch.as_tensor(data.stats["mean"]),
                               torch.as_tensor(data.train.obs.mean(0)), atol=1e-5, rtol=0)
    flow_cfg = FlowConfig.at("smoke", chunk=METAWORLD.chunk, action_dim=METAWORLD.action_dim)
    assert (flow_cfg.chunk, flow_cfg.action_dim) == (5, 4)
    cfg = ILConfig.at("smoke", steps=6, ckpt_every=3, val_every=3, batch_size=8)
    for kind in il.METHODS:
        model, hist = il.train_policy(kind, data, flow_cfg, cfg, tmp_path / f"{kind}.pt", progress=False)
        again = il.load_policy(kind, data, flow_cfg, cfg, tmp_path / f"{kind}.pt")
        for p, q in zip(model.state_dict().values(), again.state_dict().values()):
            assert torch.equal(p, q)
        obs = data.val.obs[:3]
        tasks = np.array([METAWORLD.task_id("reach")] * 3)
        a1 = il.policy_fn(model, 0.5, seed=1)(obs, tasks)
        a2 = il.policy_fn(again, 0.5, seed=1)(obs, tasks)
        assert a1.shape == (3, 5, 4) and np.array_equal(a1, a2)
        assert np.isfinite(hist["val_nll"]).all()


def test_bad_kind():
    data = stages.prepare(fake_metaworld_dataset(), METAWORLD, val_fraction=0.25)
    with pytest.raises(ValueError, match="unknown policy kind 'diffusion'"):
        il.build_policy("diffusion", data, FlowConfig.at("smoke", chunk=5, action_dim=4), ILConfig.at("smoke"))
