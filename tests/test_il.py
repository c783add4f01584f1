"""The IL stage plumbing on a tiny in-memory dataset: split, windows, train, reload, act."""
import numpy as np
import pytest
import torch

from romanflow_lite import il, prepare
from romanflow_lite.config import FlowConfig, ILConfig
from romanflow_lite.sim.benchmarks import METAWORLD, ROBOSUITE
from romanflow_lite.datasets import Dataset
from romanflow_lite.base.files import load_checkpoint, save_checkpoint

from conftest import make_episode


def fake_metaworld_dataset(tasks=("reach", "push"), per_task=4, T=15, seed=0):
    rng = np.random.default_rng(seed)
    eps = [make_episode(rng, T, 39, 4, task=task, goal_id=i, seed=i, demo=f"demo_{n}")
           for n, (task, i) in enumerate((t, i) for t in tasks for i in range(per_task))]
    return Dataset(path="fake.hdf5", attrs={}, episodes=eps)

def test_stage_round_trip(tmp_path):
    data = prepare.prepare(fake_metaworld_dataset(), METAWORLD, val_fraction=0.25)
    assert data.n_tasks == 50 and data.obs_dim == 39 and data.tasks == ["push", "reach"]
    val_eps = {int(e) for e in np.unique(data.val.episode)}
    assert len(val_eps) == 2  # one validation episode per task
    torch.testing.assert_close(torch.as_tensor(data.stats["mean"]),
                               torch.as_tensor(data.train.obs.mean(0)), atol=1e-5, rtol=0)
    flow_cfg = FlowConfig.at("smoke", chunk=METAWORLD.chunk, action_dim=METAWORLD.action_dim)
    assert (flow_cfg.chunk, flow_cfg.action_dim) == (5, 4)
    cfg = ILConfig.at("smoke", steps=6, ckpt_every=3, val_every=3, batch_size=8)
    for kind in il.KINDS:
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
    data = prepare.prepare(fake_metaworld_dataset(), METAWORLD, val_fraction=0.25)
    with pytest.raises(ValueError, match="unknown policy kind 'diffusion'"):
        il.build_policy("diffusion", data, FlowConfig.at("smoke", chunk=5, action_dim=4), ILConfig.at("smoke"))


def fake_robosuite_dataset(per_task=4, T=15, seed=0):
    rng = np.random.default_rng(seed)
    eps = [make_episode(rng, T, 19, 7, task="Lift", goal_id=i, seed=i, demo=f"demo_{i}",
                        env="robosuite") for i in range(per_task)]
    return Dataset(path="fake_lift.hdf5", attrs={}, episodes=eps)


SMOKE_IL = ILConfig.at("smoke", steps=2, ckpt_every=2, val_every=2, batch_size=8)


def trained(tmp_path, kind, name, data=None, flow_cfg=None):
    data = data or prepare.prepare(fake_metaworld_dataset(), METAWORLD, val_fraction=0.25)
    flow_cfg = flow_cfg or FlowConfig.at("smoke", chunk=5, action_dim=4)
    il.train_policy(kind, data, flow_cfg, SMOKE_IL, tmp_path / name, progress=False)
    return data, tmp_path / name


def refused(kind, data, flow_cfg, il_cfg, path) -> str:
    with pytest.raises(ValueError) as e:
        il.load_policy(kind, data, flow_cfg, il_cfg, path)
    message = str(e.value)
    assert "\n" not in message and len(message) < 300, message  # one short line
    return message


def test_a_smoke_checkpoint_into_a_lite_model_names_the_sizes(tmp_path):
    data, path = trained(tmp_path, "flow", "02_il_flow_metaworld.pt")
    message = refused("flow", data, FlowConfig.at("lite", chunk=5, action_dim=4), ILConfig.at("lite"), path)
    assert message == (f"{path}: made with ILConfig.encoder_hidden 64, this model has 256 (also "
                       "differ: FlowConfig.n_blocks, FlowConfig.width, FlowConfig.depth, FlowConfig.heads)")


def test_a_robosuite_checkpoint_into_a_metaworld_model_names_the_shapes(tmp_path):
    lift = prepare.prepare(fake_robosuite_dataset(), ROBOSUITE, val_fraction=0.25)
    _, path = trained(tmp_path, "bc", "02_il_bc_robosuite_lift.pt", lift,
                      FlowConfig.at("smoke", chunk=10, action_dim=7))
    metaworld = prepare.prepare(fake_metaworld_dataset(), METAWORLD, val_fraction=0.25)
    message = refused("bc", metaworld, FlowConfig.at("smoke", chunk=5, action_dim=4), SMOKE_IL, path)
    assert message == (f"{path}: made with obs_dim 19, this model has 39 (also differ: n_tasks, "
                       "FlowConfig.chunk, FlowConfig.action_dim)")


def test_a_bc_checkpoint_loaded_as_a_flow_is_named(tmp_path):
    data, path = trained(tmp_path, "bc", "bc.pt")
    message = refused("flow", data, FlowConfig.at("smoke", chunk=5, action_dim=4), SMOKE_IL, path)
    assert message == f"{path} is a 'bc' checkpoint, asked to load a 'flow'"


def test_same_shapes_another_log_scale_bound_is_refused(tmp_path):
    data, path = trained(tmp_path, "flow", "flow.pt")
    other = FlowConfig.at("smoke", chunk=5, action_dim=4, log_scale_bound=3.0)
    message = refused("flow", data, other, SMOKE_IL, path)
    assert message == f"{path}: made with FlowConfig.log_scale_bound 5.0, this model has 3.0"
    # a BC does not depend on the flow's sizes: another flow ablation still loads the BC
    _, bc_path = trained(tmp_path, "bc", "bc.pt", data)
    il.load_policy("bc", data, FlowConfig.at("smoke", chunk=5, action_dim=4, n_blocks=3), SMOKE_IL,
                   bc_path)


def test_weights_that_do_not_fit_their_record_fail_in_one_line(tmp_path):
    """A record that matches the model but weights that do not (a hand-edited file): torch's
    error, first line only. A checkpoint without a record is refused by name."""
    data, path = trained(tmp_path, "flow", "edited.pt")
    lite_flow, lite_il = FlowConfig.at("lite", chunk=5, action_dim=4), ILConfig.at("lite")
    state = load_checkpoint(path)
    state["model_config"] = il.policy_config(il.build_policy("flow", data, lite_flow, lite_il))
    save_checkpoint(state, path)
    message = refused("flow", data, lite_flow, lite_il, path)
    assert message.startswith(f"{path}: the weights do not fit a 'flow' policy of these settings: ")
    del state["model_config"]
    save_checkpoint(state, path)
    with pytest.raises(KeyError, match="no 'model_config' record"):
        il.load_policy("flow", data, lite_flow, lite_il, path)


def test_train_policy_records_its_inputs(tmp_path):
    data = prepare.prepare(fake_metaworld_dataset(), METAWORLD, val_fraction=0.25)
    flow_cfg = FlowConfig.at("smoke", chunk=5, action_dim=4)
    inputs = {"dataset_sha256": "abc"}
    il.train_policy("bc", data, flow_cfg, SMOKE_IL, tmp_path / "bc.pt", progress=False, inputs=inputs)
    state = load_checkpoint(tmp_path / "bc.pt")
    assert state["inputs"] == inputs
    assert state["model_config"] == {"kind": "bc", "obs_dim": 39, "n_tasks": 50,
                                     "ILConfig": {"encoder_hidden": 64},
                                     "FlowConfig": {"chunk": 5, "action_dim": 4, "n_context": 2,
                                                    "context_dim": 64}}
    il.train_policy("bc", data, flow_cfg, SMOKE_IL, tmp_path / "bc.pt", progress=False,
                    inputs={"dataset_sha256": "abd"})
    assert (tmp_path / "bc.stale.pt").exists()
    assert load_checkpoint(tmp_path / "bc.pt")["inputs"] == {"dataset_sha256": "abd"}


def test_gaussian_bc_reads_mu_and_log_sigma_out_in_fp32_under_bf16_autocast():
    from romanflow_lite.policy import GaussianBC

    torch.manual_seed(0)
    bc = GaussianBC(obs_dim=6, n_tasks=2, chunk=3, action_dim=2, context_dim=8, hidden=16)
    obs, task = torch.randn(5, 6), torch.tensor([0, 1, 0, 1, 1])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mu, log_std = bc.mean_log_std(obs, task)
        hidden = bc.head[:-1](bc.encoder(obs, task).flatten(1))
    assert mu.dtype == log_std.dtype == torch.float32
    # the last layer ran in fp32 on the (bf16) hidden features, not in bf16
    out = bc.head[-1](hidden.float()).view(5, 3, 4)
    torch.testing.assert_close(mu, out[..., :2], rtol=0, atol=0)
    plain_mu, _ = bc.mean_log_std(obs, task)                 # and outside autocast: plain fp32
    assert plain_mu.dtype == torch.float32
