"""Likelihood training (eq. 6): policies' log-densities, the schedule, exact resume, NaN stops."""
import math

import numpy as np
import pytest
import torch

from romanflow_lite import trainer
from romanflow_lite.config import FlowConfig, ILConfig
from romanflow_lite.data import ChunkDataset
from romanflow_lite.il import NLLLearner
from romanflow_lite.policy import ContextEncoder, FlowPolicy, GaussianBC
from romanflow_lite.trainer import NonFiniteError, lr_factor
from romanflow_lite.tools.files import load_checkpoint, save_checkpoint, sha256_file

from conftest import make_episode

OBS_DIM, ACT_DIM, H = 5, 2, 3


def toy_episodes(n=6, T=12, seed=0):
    """Actions that follow the state (so the NLL can fall), two tasks."""
    rng = np.random.default_rng(seed)

    def follow(obs, rng):
        return np.tanh(obs[:-1, :ACT_DIM] + 0.1 * rng.normal(size=(T, ACT_DIM)))
    return [make_episode(rng, T, OBS_DIM, ACT_DIM, task=f"t{i % 2}", operator="x", goal_id=i, seed=i,
                         actions=follow) for i in range(n)]

def toy_data():
    eps = toy_episodes()
    index = {"t0": 0, "t1": 1}
    return ChunkDataset(eps[:4], H, ["state"], index), ChunkDataset(eps[4:], H, ["state"], index)


FLOW = FlowConfig(action_dim=ACT_DIM, chunk=H, context_dim=8, n_context=2, n_blocks=2, width=16,
                  depth=1, heads=2)
CFG = ILConfig.at("smoke", steps=12, batch_size=16, warmup=3, val_every=4, ckpt_every=4,
                  val_batches=1)


def fit(model, train, val, cfg, ckpt_path, seed=0, **kw):
    return trainer.fit(NLLLearner(model, cfg, val), train, ckpt_path, seed=seed, **kw)


def make_policy(kind="flow"):
    torch.manual_seed(0)
    if kind == "flow":
        return FlowPolicy(OBS_DIM, 2, FLOW, hidden=16)
    return GaussianBC(OBS_DIM, 2, H, ACT_DIM, n_context=2, context_dim=8, hidden=16)


def test_lr_factor_by_hand():
    assert lr_factor(0, 4, 14, 0.1) == pytest.approx(0.25)
    assert lr_factor(3, 4, 14, 0.1) == pytest.approx(1.0)
    assert lr_factor(4, 4, 14, 0.1) == pytest.approx(1.0)  # cosine starts at its top
    assert lr_factor(9, 4, 14, 0.1) == pytest.approx(0.1 + 0.9 * 0.5)  # half way: cos(pi/2) = 0
    assert lr_factor(14, 4, 14, 0.1) == pytest.approx(0.1)
    assert lr_factor(99, 4, 14, 0.1) == pytest.approx(0.1)


def test_gaussian_bc_log_prob_matches_torch_distributions():
    bc = make_policy("bc").double()
    obs = torch.randn(4, OBS_DIM, dtype=torch.float64)
    task = torch.tensor([0, 1, 1, 0])
    a = torch.rand(4, H, ACT_DIM, dtype=torch.float64) * 2 - 1
    mu, log_std = bc.mean_log_std(obs, task)
    ref = torch.distributions.Normal(mu, log_std.exp()).log_prob(a).sum(dim=(1, 2))
    torch.testing.assert_close(bc.log_prob(obs, task, a), ref, rtol=0, atol=1e-10)


def test_flow_policy_log_prob_is_the_flow_on_encoded_context():
    policy = make_policy("flow")
    obs, task = torch.randn(3, OBS_DIM), torch.tensor([1, 0, 1])
    a = torch.rand(3, H, ACT_DIM) * 2 - 1
    ctx = policy.encoder(obs, task)
    assert ctx.shape == (3, FLOW.n_context, FLOW.context_dim)
    torch.testing.assert_close(policy.log_prob(obs, task, a), policy.flow.log_prob(a, ctx))
    chunk = policy.act(obs.numpy(), task.numpy(), temperature=0.5,
                       generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (3, H, ACT_DIM) and np.abs(chunk).max() <= 1


def test_encoder_normalises_and_rejects_bad_input():
    enc = ContextEncoder(OBS_DIM, 2, 2, 8, hidden=16)
    enc.set_normalization(np.full(OBS_DIM, 3.0), np.full(OBS_DIM, 2.0))
    a = enc(torch.full((1, OBS_DIM), 3.0), torch.tensor([0]))
    b = ContextEncoder(OBS_DIM, 2, 2, 8, hidden=16)
    b.load_state_dict(enc.state_dict())  # normalisation travels with the weights
    b.set_normalization(np.zeros(OBS_DIM), np.ones(OBS_DIM))
    torch.testing.assert_close(a, b(torch.zeros(1, OBS_DIM), torch.tensor([0])))
    with pytest.raises(ValueError, match=r"obs: expected shape \(B, 5\), got \(1, 4\)"):
        enc(torch.zeros(1, 4), torch.tensor([0]))
    with pytest.raises(ValueError, match=r"task: ids must lie in \[0, 2\)"):
        enc(torch.zeros(1, OBS_DIM), torch.tensor([2]))
    with pytest.raises(ValueError, match="mean/std of shape"):
        enc.set_normalization(np.zeros(3), np.ones(3))


@pytest.mark.parametrize("kind", ["flow", "bc"])
def test_training_lowers_nll(tmp_path, kind):
    train, val = toy_data()
    policy = make_policy(kind)
    hist = fit(policy, train, val, ILConfig.at("smoke", steps=60, batch_size=32, warmup=5,
                                               val_every=20, ckpt_every=60, lr=3e-3),
               tmp_path / "ckpt.pt", progress=False)
    assert hist["step"] == [20, 40, 60]
    assert all(math.isfinite(v) for v in hist["val_nll"] + hist["train_nll"])
    assert hist["train_nll"][-1] < hist["train_nll"][0]


def test_resume_gives_the_uninterrupted_result(tmp_path):
    train, val = toy_data()
    straight = make_policy()
    h1 = fit(straight, train, val, CFG, tmp_path / "a.pt", progress=False)

    resumed = make_policy()
    fit(resumed, train, val, CFG, tmp_path / "b.pt", stop_after=6, progress=False)  # "killed"
    fresh = make_policy()  # a new process: new model object, same init, state from the file
    h2 = fit(fresh, train, val, CFG, tmp_path / "b.pt", progress=False)
    assert h1 == h2
    for (name, p), q in zip(straight.state_dict().items(), fresh.state_dict().values()):
        assert torch.equal(p, q), name
    # running again when already finished changes nothing
    h3 = fit(fresh, train, val, CFG, tmp_path / "b.pt", progress=False)
    assert h3 == h1


def test_non_finite_loss_names_step_and_term(tmp_path):
    train, val = toy_data()
    policy = make_policy()
    calls = {"n": 0}
    real = policy.log_prob

    def sometimes_nan(*args, **kw):
        calls["n"] += 1
        out = real(*args, **kw)
        return out * float("nan") if calls["n"] == 3 else out

    policy.log_prob = sometimes_nan
    with pytest.raises(NonFiniteError, match=r"step 2: the NLL loss is not finite"):
        fit(policy, train, val, CFG, tmp_path / "c.pt", progress=False)


def test_resume_refuses_changed_settings(tmp_path):
    train, val = toy_data()
    fit(make_policy(), train, val, CFG, tmp_path / "d.pt", stop_after=4, progress=False)
    with pytest.raises(ValueError, match=r"d.pt: cannot resume.*lr: checkpoint 0.0003, now 0.001"):
        fit(make_policy(), train, val, ILConfig.at("smoke", **{**CFG.to_dict(), "lr": 1e-3}),
            tmp_path / "d.pt", progress=False)
    with pytest.raises(ValueError, match="seed: checkpoint 0, now 1"):
        fit(make_policy(), train, val, CFG, tmp_path / "d.pt", seed=1, progress=False)
    with pytest.raises(ValueError, match=r"d.pt is a 'flow' checkpoint, asked to load a 'bc'$"):
        fit(make_policy("bc"), train, val, CFG, tmp_path / "d.pt", progress=False)
    torch.manual_seed(0)
    other = FlowPolicy(OBS_DIM, 2, FlowConfig(**{**FLOW.to_dict(), "log_scale_bound": 3.0}), hidden=16)
    with pytest.raises(ValueError, match=r"d.pt: made with FlowConfig.log_scale_bound 5.0, "
                                         r"this model has 3.0$"):
        fit(other, train, val, CFG, tmp_path / "d.pt", progress=False)


def test_weights_that_do_not_fit_are_named_in_one_line(tmp_path):
    """A checkpoint recording no model_config (an older one): torch's error, first line only."""
    train, val = toy_data()
    fit(make_policy(), train, val, CFG, tmp_path / "g.pt", stop_after=4, progress=False)
    state = load_checkpoint(tmp_path / "g.pt")
    del state["model_config"]
    save_checkpoint(state, tmp_path / "g.pt")
    with pytest.raises(ValueError, match="g.pt: the checkpoint's weights do not fit") as e:
        fit(make_policy("bc"), train, val, CFG, tmp_path / "g.pt", progress=False)
    assert "\n" not in str(e.value) and len(str(e.value)) < 200


def test_checkpoint_is_flat_and_an_old_one_is_refused_by_name(tmp_path):
    train, val = toy_data()
    policy = make_policy()
    fit(policy, train, val, CFG, tmp_path / "e.pt", progress=False)
    state = load_checkpoint(tmp_path / "e.pt")
    assert {"model", "optimizer", "schedule", *trainer.LOOP_KEYS} <= set(state)
    assert state["settings"]["val_seed"] == 0 and state["settings"]["seed"] == 0
    del state["settings"]
    save_checkpoint(state, tmp_path / "e.pt")
    with pytest.raises(ValueError, match=r"e.pt: no 'settings' key"):
        fit(make_policy(), train, val, CFG, tmp_path / "e.pt", progress=False)


def test_a_non_finite_gradient_norm_is_named(tmp_path):
    train, val = toy_data()
    policy = make_policy("bc")
    for p in policy.parameters():  # the loss stays finite, its gradient does not
        p.register_hook(lambda g: g * float("inf"))
    with pytest.raises(NonFiniteError, match=r"step 0: the gradient norm of the NLL loss"):
        fit(policy, train, val, CFG, tmp_path / "f.pt", progress=False)


A, B = {"dataset_sha256": "aaa"}, {"dataset_sha256": "bbb"}


def test_same_inputs_resume_bit_identically(tmp_path):
    train, val = toy_data()
    plain = make_policy()
    h0 = fit(plain, train, val, CFG, tmp_path / "plain.pt", progress=False)
    fit(make_policy(), train, val, CFG, tmp_path / "r.pt", stop_after=6, progress=False, inputs=A)
    resumed = make_policy()
    h1 = fit(resumed, train, val, CFG, tmp_path / "r.pt", progress=False, inputs=dict(A))
    assert h1 == h0  # recording the inputs changes nothing in the run
    for (name, p), q in zip(plain.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(p, q), name
    assert load_checkpoint(tmp_path / "r.pt")["inputs"] == A
    assert not (tmp_path / "r.stale.pt").exists()
    # no inputs given: not checked, and the record stays
    fit(make_policy(), train, val, CFG, tmp_path / "r.pt", progress=False)
    assert load_checkpoint(tmp_path / "r.pt")["inputs"] == A


def test_a_changed_input_retrains_and_keeps_the_stale_file(tmp_path, capsys):
    train, val = toy_data()
    h0 = fit(make_policy(), train, val, CFG, tmp_path / "plain.pt", progress=False)
    ckpt, stale = tmp_path / "s.pt", tmp_path / "s.stale.pt"
    fit(make_policy(), train, val, CFG, ckpt, stop_after=6, progress=False, inputs=A)
    made_with_a = sha256_file(ckpt)
    capsys.readouterr()
    policy = make_policy()
    h1 = fit(policy, train, val, CFG, ckpt, progress=False, inputs=B)
    out = capsys.readouterr().out.strip().splitlines()
    assert out == [f"{ckpt}: stale (input dataset_sha256 changed); moved to s.stale.pt, "
                   "training afresh"]
    assert h1 == h0 and load_checkpoint(ckpt)["step"] == CFG.steps  # a whole fresh run
    assert load_checkpoint(ckpt)["inputs"] == B
    assert sha256_file(stale) == made_with_a  # the old run, untouched
    made_with_b = sha256_file(ckpt)
    # a further change replaces the older .stale
    fit(make_policy(), train, val, CFG, ckpt, progress=False, inputs=A)
    assert sha256_file(stale) == made_with_b
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain.pt", "s.pt", "s.stale.pt"]


def test_a_checkpoint_without_recorded_inputs_is_stale_when_inputs_are_given(tmp_path, capsys):
    train, val = toy_data()
    fit(make_policy(), train, val, CFG, tmp_path / "o.pt", progress=False)
    fit(make_policy(), train, val, CFG, tmp_path / "o.pt", progress=False, inputs=A)
    assert "stale (it records no inputs)" in capsys.readouterr().out
    assert (tmp_path / "o.stale.pt").exists() and load_checkpoint(tmp_path / "o.pt")["inputs"] == A


def test_file_sha256(tmp_path):
    import hashlib
    (tmp_path / "x.bin").write_bytes(b"abc" * 1000)
    assert sha256_file(tmp_path / "x.bin") == hashlib.sha256(b"abc" * 1000).hexdigest()
    with pytest.raises(FileNotFoundError, match="y.bin: file not found"):
        sha256_file(tmp_path / "y.bin")
