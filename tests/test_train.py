"""Likelihood training (eq. 6): policies' log-densities, the schedule, exact resume, NaN stops."""
import math

import numpy as np
import pytest
import torch

from romanflow_lite import trainer
from romanflow_lite.config import FlowConfig, ILConfig
from romanflow_lite.chunks import ChunkDataset
from romanflow_lite.il import NLLLearner
from romanflow_lite.policy import ContextEncoder, FlowPolicy, GaussianBC
from romanflow_lite.trainer import NonFiniteError, lr_factor
from romanflow_lite.base.files import load_checkpoint, save_checkpoint, sha256_file

from conftest import make_episode

OBS_DIM, ACT_DIM, H = 5, 2, 3


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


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
    """A model_config that matches the model but weights that do not (a hand-edited file):
    torch's error, first line only."""
    train, val = toy_data()
    fit(make_policy(), train, val, CFG, tmp_path / "g.pt", stop_after=4, progress=False)
    state = load_checkpoint(tmp_path / "g.pt")
    state["model_config"] = NLLLearner(make_policy("bc"), CFG, val).model_config()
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
    with pytest.raises(ValueError, match=r"e.pt: no 'settings' key \(not a checkpoint of trainer.fit\?\)"):
        fit(make_policy(), train, val, CFG, tmp_path / "e.pt", progress=False)
    del state["model_config"]
    save_checkpoint(state, tmp_path / "e.pt")
    with pytest.raises(ValueError, match=r"e.pt: no 'settings', 'model_config' keys"):
        fit(make_policy(), train, val, CFG, tmp_path / "e.pt", progress=False)


def test_every_checkpoint_records_its_format_and_one_without_it_is_refused(tmp_path):
    """base.files writes "format": CHECKPOINT_FORMAT into every checkpoint; load_checkpoint (so
    fit and every loader) refuses one without it or with an older one, naming the file and how
    to make it again (the notebook's number is the name's prefix)."""
    from romanflow_lite.base import files

    train, val = toy_data()
    path = tmp_path / "02_il_flow_metaworld.pt"
    fit(make_policy(), train, val, CFG, path, stop_after=4, progress=False)
    state = load_checkpoint(path)
    assert state["format"] == files.CHECKPOINT_FORMAT == 2
    assert torch.load(files.save_checkpoint({"x": 1}, tmp_path / "x.pt"))["format"] == 2
    del state["format"]
    torch.save(state, path)  # as the kit wrote checkpoints before they had a format
    with pytest.raises(ValueError) as e:
        load_checkpoint(path)
    assert str(e.value) == (f"{path}: records no checkpoint format (written by an older version "
                            "of the kit); regenerate it: rerun notebook 02, which makes it, with "
                            "--fresh: ./run.sh pipeline --only 02 --fresh (with the run's --scale)")
    with pytest.raises(ValueError, match=r"02_il_flow_metaworld.pt: records no checkpoint format"):
        fit(make_policy(), train, val, CFG, path, progress=False)  # not resumed, not retrained
    torch.save({**state, "format": 1}, path)
    with pytest.raises(ValueError, match=r"02_il_flow_metaworld.pt: has checkpoint format 1, older "
                                         r"than this version's 2; .*--only 02 --fresh"):
        load_checkpoint(path)
    torch.save(state, tmp_path / "old.pt")  # a name without a notebook number: the general hint
    with pytest.raises(ValueError, match=r"old.pt: records no checkpoint format.*rerun the notebook "
                                         r"that makes it with --fresh, e\.g\. \./run\.sh pipeline "
                                         r"--only 02 --fresh"):
        load_checkpoint(tmp_path / "old.pt")
    with pytest.raises(ValueError, match=r"a checkpoint's 'format' key is the file format \(2\), got 1"):
        files.save_checkpoint({**state, "format": 1}, tmp_path / "y.pt")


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
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain.cost.json", "plain.pt", "s.cost.json", "s.pt",
                                                            "s.stale.pt"]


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


# ----------------------------------------------------------------------------- precision

def at_precision(precision, cfg=CFG):
    return ILConfig.at("smoke", **{**cfg.to_dict(), "precision": precision})


FP32, BF16 = at_precision("fp32"), at_precision("bf16")


def same_weights(a, b) -> bool:
    return all(torch.equal(p, q) for p, q in zip(a.state_dict().values(), b.state_dict().values()))


def plain_fp32_training(model, train, cfg, seed=0):
    """The IL update as it was before precisions existed, written out: no autocast, Adam,
    clipping, warm-up and cosine. The fp32 path must be this, bit for bit."""
    rng, gen = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_factor(s, cfg.warmup, cfg.steps, cfg.lr_floor))
    model.train()
    for _ in range(cfg.steps):
        batch = train.sample(cfg.batch_size, rng)
        a = batch["actions"]
        log_prob = model.log_prob(batch["obs"], batch["task"], a, noise=True, generator=gen)
        loss = -log_prob.mean() / (a.shape[1] * a.shape[2])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(list(model.parameters()), cfg.grad_clip)
        opt.step()
        schedule.step()


@pytest.mark.parametrize("kind", ["flow", "bc"])
def test_the_fp32_path_is_the_plain_float32_training_bit_for_bit(tmp_path, kind):
    train, val = toy_data()
    by_fit, by_hand = make_policy(kind), make_policy(kind)
    fit(by_fit, train, val, FP32, tmp_path / "a.pt", progress=False)
    plain_fp32_training(by_hand, train, FP32)
    assert same_weights(by_fit, by_hand)
    # every run records its path where resume checks it, fp32 too
    assert load_checkpoint(tmp_path / "a.pt")["settings"]["precision"] == "fp32"


def test_bf16_autocast_keeps_weights_log_det_and_losses_in_float32(tmp_path):
    train, val = toy_data()
    policy = make_policy()
    learner = NLLLearner(policy, BF16, val)
    product_dtypes = []
    qkv = policy.flow.blocks[0].transformer.layers[0].attn.qkv
    qkv.register_forward_hook(lambda m, i, out: product_dtypes.append(out.dtype))
    batch = train.sample(8, np.random.default_rng(0))
    with learner.autocast():
        ctx = policy.encoder(batch["obs"], batch["task"])
        out = policy.flow(batch["actions"], ctx, noise=True)
        loss = trainer.nll_per_dim(policy, batch, True)
    assert product_dtypes == [torch.bfloat16, torch.bfloat16]  # the products did run in bf16
    assert out.z.dtype == out.log_prob.dtype == loss.dtype == torch.float32
    assert all(s.dtype == torch.float32 for s in out.log_scales)  # the log-det terms
    # log pi = log N(z) - sum s, summed in float32 from float32 terms
    ref = (-0.5 * out.z.pow(2).sum((1, 2)) - 0.5 * H * ACT_DIM * math.log(2 * math.pi)
           - sum(s.sum((1, 2)) for s in out.log_scales))
    torch.testing.assert_close(out.log_prob, ref, rtol=0, atol=1e-5)
    fit(policy, train, val, BF16, tmp_path / "b.pt", progress=False)
    assert all(p.dtype == torch.float32 for p in policy.parameters())  # master weights
    state = load_checkpoint(tmp_path / "b.pt")
    moments = [t for s in state["optimizer"]["state"].values() for k, t in s.items() if k != "step"]
    assert moments and all(t.dtype == torch.float32 for t in moments)
    assert state["settings"]["precision"] == "bf16"  # recorded where resume checks it


def test_bf16_training_stays_close_to_fp32(tmp_path):
    train, val = toy_data()
    h32 = fit(make_policy(), train, val, FP32, tmp_path / "a.pt", progress=False)
    h16 = fit(make_policy(), train, val, BF16, tmp_path / "b.pt", progress=False)
    assert h16 != h32  # another computation, so the comparison below can fail
    for key in ("train_nll", "val_nll"):
        np.testing.assert_allclose(h16[key], h32[key], rtol=0, atol=0.02)


def test_resume_is_exact_under_bf16(tmp_path):
    train, val = toy_data()
    straight = make_policy()
    h1 = fit(straight, train, val, BF16, tmp_path / "a.pt", progress=False)
    fit(make_policy(), train, val, BF16, tmp_path / "b.pt", stop_after=6, progress=False)
    resumed = make_policy()
    h2 = fit(resumed, train, val, BF16, tmp_path / "b.pt", progress=False)
    assert h1 == h2 and same_weights(straight, resumed)


def test_auto_takes_bf16_only_where_the_cpu_has_bf16_units(tmp_path, monkeypatch):
    train, val = toy_data()
    monkeypatch.setattr(trainer, "cpu_bf16_units", lambda: ())
    assert trainer.resolve_precision("auto") == "fp32"
    auto, plain = make_policy(), make_policy()
    fit(auto, train, val, at_precision("auto"), tmp_path / "a.pt", progress=False)
    fit(plain, train, val, FP32, tmp_path / "b.pt", progress=False)
    assert same_weights(auto, plain)
    assert load_checkpoint(tmp_path / "a.pt")["settings"]["precision"] == "fp32"
    monkeypatch.setattr(trainer, "cpu_bf16_units", lambda: ("amx_bf16",))
    assert trainer.resolve_precision("auto") == "bf16"
    fit(make_policy(), train, val, at_precision("auto"), tmp_path / "c.pt", progress=False)
    assert load_checkpoint(tmp_path / "c.pt")["settings"]["precision"] == "bf16"
    assert [trainer.resolve_precision(p) for p in ("fp32", "bf16")] == ["fp32", "bf16"]


def test_auto_resumes_on_the_checkpoints_path_and_an_explicit_other_path_is_refused(tmp_path,
                                                                                    monkeypatch):
    monkeypatch.setattr(trainer, "cpu_bf16_units", lambda: ("amx_bf16", "avx512_bf16"))
    train, val = toy_data()
    straight = make_policy()
    fit(straight, train, val, FP32, tmp_path / "a.pt", progress=False)
    fit(make_policy(), train, val, FP32, tmp_path / "b.pt", stop_after=6, progress=False)
    resumed = make_policy()  # auto would take bf16 on this CPU, but the run began in fp32
    fit(resumed, train, val, at_precision("auto"), tmp_path / "b.pt", progress=False)
    assert same_weights(straight, resumed)
    fit(make_policy(), train, val, FP32, tmp_path / "c.pt", stop_after=6, progress=False)
    with pytest.raises(ValueError, match=r"c.pt: cannot resume.*precision: checkpoint 'fp32', "
                                         r"now 'bf16'"):
        fit(make_policy(), train, val, BF16, tmp_path / "c.pt", progress=False)


def test_the_path_that_runs_is_printed_with_the_thread_count(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(trainer, "cpu_bf16_units", lambda: ("amx_bf16",))
    train, val = toy_data()
    fit(make_policy(), train, val, BF16, tmp_path / "a.pt", desc="IL flow")
    fit(make_policy(), train, val, FP32, tmp_path / "b.pt", desc="IL flow")
    lines = capsys.readouterr().out.splitlines()
    threads = torch.get_num_threads()
    assert lines == [f"IL flow: bf16 autocast (fp32 weights, log-determinants and losses; CPU "
                     f"has amx_bf16), {threads} torch threads",
                     f"IL flow: fp32 (CPU bf16 units: amx_bf16), {threads} torch threads"]


def test_bad_precision_names_raise_clear_errors(tmp_path):
    from romanflow_lite.config import DistillConfig, NFIQLConfig
    for cls in (ILConfig, NFIQLConfig, DistillConfig):
        with pytest.raises(ValueError, match=rf"{cls.__name__}.precision must be one of auto, "
                                             r"bf16, fp32, got 'fp16'"):
            cls.at("smoke", precision="fp16")
    with pytest.raises(ValueError, match="precision must be one of auto, bf16, fp32, got 'half'"):
        trainer.resolve_precision("half")
    with pytest.raises(ValueError, match=r"autocast: precision must be 'bf16' or 'fp32' "
                                         r"\(resolve 'auto' first\), got 'auto'"):
        trainer.autocast("auto")
    train, val = toy_data()
    learner = NLLLearner(make_policy(), CFG, val)
    learner.precision = "float16"
    with pytest.raises(ValueError, match="got 'float16'"):
        trainer.fit(learner, train, tmp_path / "x.pt", progress=False)


def test_cpu_bf16_units_reads_the_flags_lines(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu avx512f avx512_bf16 amx_tile amx_bf16\n"
                    "processor\t: 1\nflags\t\t: fpu avx512f avx512_bf16 amx_tile amx_bf16\n")
    assert trainer.cpu_bf16_units(info) == ("amx_bf16", "avx512_bf16")
    info.write_text("flags\t\t: fpu sse avx2 avx512f\n")  # AVX-512 without its bf16 products
    trainer.cpu_bf16_units.cache_clear()
    assert trainer.cpu_bf16_units(info) == ()
    assert trainer.cpu_bf16_units(tmp_path / "missing") == ()


def test_bench_train_runs_old_against_new_at_smoke_scale(capsys):
    from romanflow_lite.tools import bench
    [r] = bench.main(["train", "--scale", "smoke", "--seconds", "0.5", "--threads", "1",
                      "--data", "synthetic", "--new-batch", "32"])
    assert r["old_precision"] == "fp32" and r["new_precision"] == trainer.resolve_precision("auto")
    assert r["old_batch"] == ILConfig.at("smoke").batch_size and r["new_batch"] == 32
    assert r["threads"] == 1 and r["data"].startswith("synthetic")
    for key in ("old_samples_per_s", "new_samples_per_s", "old_val_nll_at_budget",
                "new_val_nll_at_budget", "speedup_samples_per_s"):
        assert math.isfinite(r[key]), key
    out = capsys.readouterr().out
    assert "new_val_nll_at_budget" in out and "old_samples_per_s" in out


def test_training_cost_is_kept_beside_the_checkpoint_and_summed_over_resumes(tmp_path):
    train, val = toy_data()
    fit(make_policy(), train, val, CFG, tmp_path / "a.pt", progress=False)
    straight = trainer.read_cost(tmp_path / "a.pt")
    assert straight["steps"] == CFG.steps and straight["wall_s"] > 0 and straight["cpu_s"] > 0

    fit(make_policy(), train, val, CFG, tmp_path / "b.pt", stop_after=6, progress=False)
    first = trainer.read_cost(tmp_path / "b.pt")
    assert first["steps"] == 6
    fit(make_policy(), train, val, CFG, tmp_path / "b.pt", progress=False)
    both = trainer.read_cost(tmp_path / "b.pt")
    assert both["steps"] == CFG.steps and both["wall_s"] >= first["wall_s"]
    # the record is a side file: a second run's seconds differ, its checkpoint's bytes do not
    fit(make_policy(), train, val, CFG, tmp_path / "a2.pt", progress=False)
    assert sha256_file(tmp_path / "a.pt") == sha256_file(tmp_path / "a2.pt")
    assert trainer.read_cost(tmp_path / "none.pt") is None
    (tmp_path / "c.cost.json").write_text('{"wall_s": 1}')
    with pytest.raises(ValueError, match=r"c\.cost\.json: not a training cost record"):
        trainer.read_cost(tmp_path / "c.pt")
