"""One-step distillation (eq. 14-17): the student, the targets, the objective, the learner."""
import math

import numpy as np
import pytest
import torch
from torch import nn

from romanflow_lite import distill, trainer
from romanflow_lite.config import DistillConfig, FlowConfig
from romanflow_lite.flow import ARFlow, FlowOutput, InverseOutput
from romanflow_lite.policy import FlowPolicy
from romanflow_lite.student import (OneStepPolicy, OneStepStudent, count_parameters,
                                    parameter_counts)

FLOW = FlowConfig(action_dim=2, chunk=3, context_dim=8, n_context=2, n_blocks=3, width=16,
                  depth=1, heads=2, train_noise=0.05)
CFG = DistillConfig.at("smoke", width=16, heads=2, steps=8, batch_size=6, log_every=2,
                       ckpt_every=4, ema_horizon=0.5)  # decay 0.75
OBS_DIM, N_TASKS = 5, 3


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny models gain nothing from threads, and on a shared 2-core machine a second thread
    made a distillation step 30x slower; restore the setting afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def randomize(flow: ARFlow, seed: int = 0, std: float = 0.3) -> ARFlow:
    """Give the zero-initialised heads random weights, so the flow is far from the identity."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for block in flow.blocks:
            block.head.weight.copy_(std * torch.randn(block.head.weight.shape, generator=g))
            block.head.bias.copy_(std * torch.randn(block.head.bias.shape, generator=g))
    return flow


def make_teacher(seed: int = 0) -> FlowPolicy:
    torch.manual_seed(seed)
    teacher = FlowPolicy(OBS_DIM, N_TASKS, FLOW, hidden=16)
    randomize(teacher.flow, seed)
    return teacher


class AffineStack(nn.Module):
    """A known invertible map: L elementwise affine layers h^l = (h^{l-1} - m_l) exp(-s_l) with
    fixed (H, d) shifts and log-scales (the context is ignored)."""

    def __init__(self, cfg: FlowConfig, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        shape = (cfg.n_blocks, cfg.chunk, cfg.action_dim)
        self.cfg = cfg
        self.m, self.s = torch.randn(shape, generator=g), 0.5 * torch.randn(shape, generator=g)

    def forward(self, actions, context, noise=False, generator=None):
        h = actions
        if noise:
            h = h + self.cfg.train_noise * torch.randn(h.shape, generator=generator)
        states = []
        for m, s in zip(self.m, self.s):
            states.append(h)
            h = (h - m) * torch.exp(-s)
        return FlowOutput(z=h, log_prob=None, states=states, log_scales=list(self.s))

    def inverse(self, z, context, decode="fast"):
        h, states = z, []
        for m, s in zip(reversed(self.m), reversed(self.s)):
            h = h * torch.exp(s) + m
            states.append(h)
        return InverseOutput(actions=h, states=states[::-1])


class Batches:
    """A plain tensor batch source with `sample(batch_size, rng)`: actions follow the state, so
    the teacher's latents carry the context."""

    def __init__(self, n: int = 64, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.obs = torch.randn(n, OBS_DIM, generator=g)
        self.task = torch.randint(N_TASKS, (n,), generator=g)
        base = torch.tanh(self.obs[:, : FLOW.action_dim])[:, None].expand(-1, FLOW.chunk, -1)
        self.actions = (0.8 * base + 0.1 * torch.randn(n, FLOW.chunk, FLOW.action_dim,
                                                       generator=g)).contiguous()

    def sample(self, batch_size, rng):
        i = torch.as_tensor(rng.integers(len(self.obs), size=batch_size))
        return {"obs": self.obs[i], "task": self.task[i], "actions": self.actions[i]}


def context_and_actions(B=4, seed=1):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, FLOW.n_context, FLOW.context_dim, generator=g),
            torch.rand(B, FLOW.chunk, FLOW.action_dim, generator=g) * 2 - 1)


# -- the student (eq. 14) ---------------------------------------------------------------------
def test_student_outputs_one_state_per_block_and_is_bidirectional():
    torch.manual_seed(0)
    student = OneStepStudent(FLOW, CFG)
    C, z = context_and_actions()
    out = student(z, C)
    assert len(out.states) == FLOW.n_blocks
    assert all(u.shape == z.shape for u in out.states) and out.actions.shape == z.shape
    # no causal mask: the last latent position changes the first position of every read-out
    z2 = z.clone()
    z2[:, -1] += 1.0
    out2 = student(z2, C)
    for u, u2 in zip([*out.states, out.actions], [*out2.states, out2.actions]):
        assert not torch.allclose(u[:, 0], u2[:, 0])
    # the context enters
    assert not torch.allclose(student(z, C + 1).actions, out.actions)


def test_parameter_counts_and_student_smaller_than_teacher():
    for scale in ("smoke", "lite", "full"):
        flow_cfg = FlowConfig.at(scale)
        teacher = FlowPolicy(39, 50, flow_cfg, hidden=64)
        student = OneStepStudent(flow_cfg, DistillConfig.at(scale))
        counts = parameter_counts(teacher, student)
        assert counts["student"] == count_parameters(student)
        assert counts["flow"] == count_parameters(teacher.flow)
        assert counts["teacher"] == counts["encoder"] + counts["flow"]
        assert counts["one_step"] == counts["encoder"] + counts["student"]
        assert counts["student"] < counts["flow"], scale
    assert count_parameters(nn.Linear(3, 2)) == 8


def test_one_step_policy_acts():
    teacher = make_teacher()
    student = OneStepStudent(FLOW, CFG)
    policy = OneStepPolicy(teacher.encoder, student)
    obs = np.random.default_rng(0).normal(size=(4, OBS_DIM))
    a = policy.act(obs, np.array([0, 1, 2, 0]))
    assert a.shape == (4, FLOW.chunk, FLOW.action_dim) and np.abs(a).max() <= 1
    with torch.no_grad():  # temperature 0 is z = 0
        ctx = teacher.encoder(torch.as_tensor(obs, dtype=torch.float32), torch.tensor([0, 1, 2, 0]))
        expect = student(torch.zeros(4, FLOW.chunk, FLOW.action_dim), ctx).actions.clamp(-1, 1)
    np.testing.assert_array_equal(a, expect.numpy())


# -- the targets (eq. 15, 16) -----------------------------------------------------------------
def test_targets_of_a_known_invertible_map_in_reverse_order():
    toy = AffineStack(FLOW)
    C, a = context_and_actions()
    L = FLOW.n_blocks
    data = distill.data_trajectory(toy, a, C, torch.Generator().manual_seed(5))
    h = [a + FLOW.train_noise * torch.randn(a.shape, generator=torch.Generator().manual_seed(5))]
    for l in range(L):  # h^l by hand
        h.append((h[-1] - toy.m[l]) * torch.exp(-toy.s[l]))
    torch.testing.assert_close(data.z, h[L])
    for r in range(1, L + 1):  # u^(r) <- h^(L-r); u^(L) <- h^0 the perturbed chunk
        torch.testing.assert_close(data.states[r - 1], h[L - r])
    assert torch.equal(data.actions, a)  # the clean chunk

    prior = distill.prior_trajectory(toy, C, 0.5, torch.Generator().manual_seed(6))
    z = 0.5 * torch.randn(a.shape, generator=torch.Generator().manual_seed(6))
    torch.testing.assert_close(prior.z, z)
    hp = {L: z}
    for l in reversed(range(L)):  # h^l = h^{l+1} exp(s_{l+1}) + m_{l+1}, by hand
        hp[l] = hp[l + 1] * torch.exp(toy.s[l]) + toy.m[l]
    for r in range(1, L + 1):
        torch.testing.assert_close(prior.states[r - 1], hp[L - r])
    torch.testing.assert_close(prior.actions, hp[0])


@pytest.mark.parametrize("decode", ["fast", "naive"])
def test_targets_are_the_arflow_forward_and_inverse_exactly(decode):
    flow = randomize(ARFlow(FLOW)).eval()
    C, a = context_and_actions()
    data = distill.data_trajectory(flow, a, C, torch.Generator().manual_seed(3))
    with torch.no_grad():
        fwd = flow(a, C, noise=True, generator=torch.Generator().manual_seed(3))
    assert torch.equal(data.z, fwd.z) and torch.equal(data.actions, a)
    assert all(torch.equal(u, h) for u, h in zip(data.states, fwd.states[::-1]))
    assert not torch.allclose(fwd.z, a)  # the map is far from the identity

    prior = distill.prior_trajectory(flow, C, 0.5, torch.Generator().manual_seed(4), decode)
    z = 0.5 * torch.randn(a.shape, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        inv = flow.inverse(z, C, decode=decode)
    assert torch.equal(prior.z, z) and torch.equal(prior.actions, inv.actions)
    assert all(torch.equal(u, h) for u, h in zip(prior.states, inv.states[::-1]))
    assert not data.z.requires_grad and not prior.actions.requires_grad


# -- the objective (eq. 15, 17) and the EMA ---------------------------------------------------
def test_trajectory_loss_and_objective_by_hand():
    t = distill.Trajectory(z=torch.zeros(1, 1, 2), states=[torch.zeros(1, 1, 2)] * 2,
                           actions=torch.zeros(1, 1, 2))
    out = distill.StudentOutput(states=[torch.tensor([[[1.0, 1.0]]]), torch.tensor([[[2.0, 0.0]]])],
                                actions=torch.tensor([[[0.0, 3.0]]]))
    loss, errors, act = distill.trajectory_loss(out, t, lambda_s=2.0, lambda_a=0.5)
    assert errors.tolist() == [1.0, 2.0] and float(act) == 4.5
    assert float(loss) == pytest.approx(2.0 / 2 * (1 + 2) + 0.5 * 4.5)
    assert float(distill.distill_objective(torch.tensor(1.5), torch.tensor(2.0), 0.5)) == 2.5


def test_ema_by_hand():
    assert distill.ema_decay(1000, 0.1) == pytest.approx(0.99)  # 1 - 10 / steps
    assert distill.ema_decay(20000, 0.5) == pytest.approx(0.9999)  # the paper's, as a horizon
    ema, online = nn.Linear(1, 1), nn.Linear(1, 1)
    with torch.no_grad():
        ema.weight.fill_(1.0), ema.bias.fill_(0.0), online.weight.fill_(3.0), online.bias.fill_(-4.0)
    distill.ema_update(ema, online, 0.75)  # 0.75 * 1 + 0.25 * 3
    assert float(ema.weight.detach()) == 1.5 and float(ema.bias.detach()) == -1.0
    distill.ema_update(ema, online, 0.75)  # 0.75 * 1.5 + 0.25 * 3
    assert float(ema.weight.detach()) == 1.875 and float(ema.bias.detach()) == -1.75
    distill.ema_update(ema, online, 0.0)
    assert float(ema.weight.detach()) == 3.0
    with pytest.raises(ValueError, match="decay must lie in"):
        distill.ema_update(ema, online, 1.5)
    assert distill.ema_decay(10, 0.05) == 0.0  # under one step: no averaging
    with pytest.raises(ValueError, match="horizon > 0"):
        distill.ema_decay(10, 0.0)


def test_z_response_by_a_brute_force_loop():
    g = torch.Generator().manual_seed(0)
    C, K, H, d = 4, 6, 3, 2
    teacher = torch.randn(C, K, H, d, generator=g)
    offset = torch.randn(C, 1, H, d, generator=g)  # a per-context shift is not a response to z
    student = offset + 0.5 * teacher
    out = distill.z_response(teacher, student)
    # by hand per dimension: deviations from each context's mean over the K latents
    for k in range(d):
        dt = [[[float(teacher[c, j, h, k] - teacher[c, :, h, k].mean()) for h in range(H)] for j in range(K)]
              for c in range(C)]
        ds = [[[float(student[c, j, h, k] - student[c, :, h, k].mean()) for h in range(H)] for j in range(K)]
              for c in range(C)]
        flat_t = [x for c in dt for j in c for x in j]
        flat_s = [x for c in ds for j in c for x in j]
        ss = sum(x * x for x in flat_t)
        assert float(out["slope"][k]) == pytest.approx(sum(a * b for a, b in zip(flat_s, flat_t)) / ss, rel=1e-5)
        assert float(out["explained"][k]) == pytest.approx(1 - sum((a - b) ** 2 for a, b in zip(flat_s, flat_t)) / ss,
                                                           rel=1e-5)
        assert float(out["teacher_spread"][k]) == pytest.approx(math.sqrt(ss / len(flat_t)), rel=1e-5)
    assert torch.allclose(out["slope"], torch.full((d,), 0.5)) and torch.allclose(out["explained"], torch.full((d,), 0.75))
    assert torch.allclose(out["student_spread"], 0.5 * out["teacher_spread"])
    ignores = distill.z_response(teacher, offset.expand(C, K, H, d))  # the same chunk at every z
    assert torch.allclose(ignores["slope"], torch.zeros(d), atol=1e-6)
    assert torch.allclose(ignores["explained"], torch.zeros(d), atol=1e-6)
    with pytest.raises(ValueError, match="of one shape"):
        distill.z_response(teacher, student[:, :2])
    with pytest.raises(ValueError, match="at least 2 latents"):
        distill.z_response(teacher[:, :1], student[:, :1])


# -- the learner --------------------------------------------------------------------------------
def make_distiller(cfg=CFG, seed=0, **kw):
    teacher = make_teacher(seed)
    torch.manual_seed(seed + 100)
    return distill.Distiller(teacher, OneStepStudent(FLOW, cfg), cfg, **kw)


def test_teacher_frozen_no_gradient_and_bitwise_unchanged(tmp_path):
    d = make_distiller()
    before = {k: v.clone() for k, v in d.teacher.state_dict().items()}
    student_before = {k: v.clone() for k, v in d.student.state_dict().items()}
    history = trainer.fit(d, Batches(), tmp_path / "s.pt", progress=False)
    assert not d.teacher.training
    assert all(not p.requires_grad and p.grad is None for p in d.teacher.parameters())
    assert all(torch.equal(before[k], v) for k, v in d.teacher.state_dict().items())
    assert any(not torch.equal(student_before[k], v) for k, v in d.student.state_dict().items())
    for p, q in zip(d.ema.parameters(), d.student.parameters()):  # the EMA lags the student
        assert not p.requires_grad and p.shape == q.shape
    assert not all(torch.equal(p, q) for p, q in zip(d.ema.parameters(), d.student.parameters()))
    keys = {"loss", "data/loss", "data/action", "prior/loss", "prior/action",
            *(f"{b}/u{r}" for b in ("data", "prior") for r in range(1, FLOW.n_blocks + 1))}
    assert keys <= set(history) and history["step"] == [2, 4, 6, 8]
    assert all(np.isfinite(history[k]).all() for k in keys)
    assert {"student", "ema", "optimizer", "schedule"} <= set(torch.load(tmp_path / "s.pt"))


def test_prior_branch_fraction_and_off():
    d = make_distiller(DistillConfig.at("smoke", width=16, heads=2, prior_fraction=0.5))
    assert distill.prior_count(6, 0.5) == 3 and distill.prior_count(3, 0.01) == 1
    logged = d.update(Batches().sample(6, np.random.default_rng(0)), 0, torch.Generator())
    assert float(logged["loss"]) == pytest.approx(float(logged["data/loss"] + logged["prior/loss"]))
    d = make_distiller(DistillConfig.at("smoke", width=16, heads=2, lambda_p=0.0))
    logged = d.update(Batches().sample(6, np.random.default_rng(0)), 0, torch.Generator())
    assert not any(k.startswith("prior/") for k in logged)
    assert float(logged["loss"]) == pytest.approx(float(logged["data/loss"]))


def test_resume_through_fit_is_exact(tmp_path):
    data = Batches()
    full = make_distiller()
    h_full = trainer.fit(full, data, tmp_path / "full.pt", seed=3, progress=False)
    cut = make_distiller()
    trainer.fit(cut, data, tmp_path / "cut.pt", seed=3, progress=False, stop_after=4)
    resumed = make_distiller()  # a fresh process: new objects, state from the checkpoint
    h_cut = trainer.fit(resumed, data, tmp_path / "cut.pt", seed=3, progress=False)
    assert h_cut == h_full
    for a, b in ((full.student, resumed.student), (full.ema, resumed.ema)):
        for (k, p), q in zip(a.state_dict().items(), b.state_dict().values()):
            assert torch.equal(p, q), k
    with pytest.raises(ValueError, match="cannot resume"):
        trainer.fit(make_distiller(DistillConfig.at("smoke", width=16, heads=2, steps=8,
                                                    batch_size=6, log_every=2, ckpt_every=4,
                                                    lambda_p=0.5)),
                    data, tmp_path / "cut.pt", seed=3, progress=False)


def test_bad_shapes_and_settings_raise_clear_errors():
    student = OneStepStudent(FLOW, CFG)
    C, a = context_and_actions()
    with pytest.raises(ValueError, match=r"student z: expected shape \(B, 3, 2\)"):
        student(a[:, :2], C)
    with pytest.raises(ValueError, match=r"student context: expected shape \(4, 2, 8\)"):
        student(a, C[:3])
    with pytest.raises(TypeError, match="expected a torch.Tensor"):
        student(a.numpy(), C)
    out = student(a, C)
    with pytest.raises(ValueError, match="2 student states for 3 teacher states"):
        distill.alignment_errors(out.states[:2], out.states)
    with pytest.raises(ValueError, match=r"action chunk: the student's \(4, 3, 2\)"):
        distill.action_error(out.actions, out.actions[:, :2])
    other = OneStepStudent(FlowConfig(**{**FLOW.to_dict(), "n_blocks": 2}), CFG)
    with pytest.raises(ValueError, match=r"another teacher: n_blocks 2 \(teacher 3\)"):
        distill.Distiller(make_teacher(), other, CFG)
    d = make_distiller()
    bad = Batches().sample(6, np.random.default_rng(0))
    bad["actions"] = bad["actions"][:, :2]
    with pytest.raises(ValueError, match="actions: expected shape"):
        d.update(bad, 0, torch.Generator())
    for field, value, msg in (("width", 15, "not divisible"), ("prior_fraction", 0.0, "(0, 1]"),
                              ("lambda_p", -1.0, "lambda_p"), ("depth", 0, "depth")):
        with pytest.raises(ValueError, match=msg.replace("(", r"\(").replace("]", r"\]")):
            DistillConfig.at("smoke", **{field: value})


def test_short_training_on_a_toy_teacher_reduces_the_loss(tmp_path):
    cfg = DistillConfig.at("smoke", width=32, heads=2, steps=150, batch_size=32, lr=3e-3,
                           warmup=10, log_every=25, ckpt_every=150)
    d = make_distiller(cfg)
    history = trainer.fit(d, Batches(), tmp_path / "t.pt", progress=False)
    loss = history["loss"]
    assert loss[-1] < 0.5 * loss[0], loss
    for key in ("data/u1", f"data/u{FLOW.n_blocks}", "data/action", "prior/action"):
        assert history[key][-1] < history[key][0], (key, history[key])
    assert math.isfinite(loss[-1])


# -- the ablation without denoising, and the loaders notebooks 05-07 use ------------------------
def test_no_denoise_targets_the_noised_chunk():
    teacher = make_teacher()
    C, a = context_and_actions()
    clean = distill.data_trajectory(teacher.flow, a, C, torch.Generator().manual_seed(3))
    noised = distill.data_trajectory(teacher.flow, a, C, torch.Generator().manual_seed(3), denoise=False)
    assert torch.equal(clean.actions, a) and torch.equal(clean.z, noised.z)
    assert torch.equal(noised.actions, noised.states[-1])  # h^0 = a~, u^(L)'s target too
    assert not torch.allclose(noised.actions, a)
    d = make_distiller(denoise=False)
    assert d.settings()["denoise"] is False and make_distiller().settings()["denoise"] is True


def fake_data():
    """What load_teacher needs of a TrainingData: sizes and state statistics."""
    from types import SimpleNamespace
    return SimpleNamespace(obs_dim=OBS_DIM, n_tasks=N_TASKS,
                           stats={"mean": np.zeros(OBS_DIM), "std": np.ones(OBS_DIM)})


def test_load_teacher_student_round_trip_and_refusals(tmp_path):
    from romanflow_lite.config import ILConfig
    from romanflow_lite.il import policy_config
    from romanflow_lite.base.files import save_checkpoint

    il_cfg = ILConfig.at("smoke", encoder_hidden=16)
    source = make_teacher()
    ckpt = save_checkpoint({"actors": {"flow": source.state_dict()},
                            "model_config": {"actors": {"flow": policy_config(source)}}},
                           tmp_path / "03_nfiql_x_s0.pt")
    teacher = distill.load_teacher(ckpt, fake_data(), FLOW, il_cfg)
    assert all(torch.equal(p, q) for p, q in zip(teacher.state_dict().values(), source.state_dict().values()))
    assert not teacher.training and not any(p.requires_grad for p in teacher.parameters())
    with pytest.raises(ValueError, match="FlowConfig.width"):
        distill.load_teacher(ckpt, fake_data(), FlowConfig(**{**FLOW.to_dict(), "width": 32}), il_cfg)
    with pytest.raises(KeyError, match="no actor 'gauss'"):
        distill.load_teacher(ckpt, fake_data(), FLOW, il_cfg, actor="gauss")

    student = distill.build_student(teacher, CFG, seed=4)
    assert all(torch.equal(p, q) for p, q in zip(student.parameters(),
                                                distill.build_student(teacher, CFG, seed=4).parameters()))
    d = distill.Distiller(teacher, student, CFG)
    trainer.fit(d, Batches(), tmp_path / "05_student_x_s0.pt", progress=False)
    policy = distill.load_student(tmp_path / "05_student_x_s0.pt", teacher, CFG)
    assert isinstance(policy, OneStepPolicy) and policy.encoder is teacher.encoder
    assert all(torch.equal(p, q) for p, q in zip(policy.student.parameters(), d.ema.parameters()))
    online = distill.load_student(tmp_path / "05_student_x_s0.pt", teacher, CFG, weights="student")
    assert all(torch.equal(p, q) for p, q in zip(online.student.parameters(), d.student.parameters()))
    obs, task = Batches().obs[:3].numpy(), Batches().task[:3].numpy()
    assert np.isfinite(policy.act(obs, task)).all()
    with pytest.raises(ValueError, match="DistillConfig.width"):
        distill.load_student(tmp_path / "05_student_x_s0.pt", teacher, DistillConfig.at("smoke", width=32, heads=2))
    with pytest.raises(KeyError, match="not a distillation checkpoint"):
        distill.load_student(ckpt, teacher, CFG)


# ----------------------------------------------------------------------------- precision

def at_precision(precision):
    return DistillConfig.at("smoke", **{**CFG.to_dict(), "precision": precision})


def test_bf16_runs_the_student_in_bf16_and_keeps_the_teachers_targets_float32():
    d16, d32 = make_distiller(at_precision("bf16")), make_distiller(at_precision("fp32"))
    assert DistillConfig.at("lite").precision == "fp32"  # measured no faster at lite (config.py)
    batch = Batches().sample(6, np.random.default_rng(0))
    student_dtypes, teacher_dtypes = [], []
    d16.student.heads[0][1].register_forward_hook(
        lambda m, i, out: student_dtypes.append(out.dtype))
    d16.teacher.flow.blocks[0].transformer.layers[0].attn.qkv.register_forward_hook(
        lambda m, i, out: teacher_dtypes.append(out.dtype))
    logged16 = d16.update(batch, 0, torch.Generator().manual_seed(0))
    logged32 = d32.update(batch, 0, torch.Generator().manual_seed(0))
    assert set(student_dtypes) == {torch.bfloat16}  # the student's passes (both branches)
    assert set(teacher_dtypes) == {torch.float32}  # the teacher's forward pass and its inverse
    assert logged16["loss"].dtype == torch.float32
    assert all(p.dtype == torch.float32 for p in d16.student.parameters())
    assert float(logged16["loss"]) != float(logged32["loss"])  # so the closeness can fail
    assert float(logged16["loss"]) == pytest.approx(float(logged32["loss"]), rel=0.02)


def test_resume_through_fit_is_exact_under_bf16(tmp_path):
    data = Batches()
    full = make_distiller(at_precision("bf16"))
    h_full = trainer.fit(full, data, tmp_path / "full.pt", seed=3, progress=False)
    trainer.fit(make_distiller(at_precision("bf16")), data, tmp_path / "cut.pt", seed=3,
                progress=False, stop_after=4)
    resumed = make_distiller(at_precision("bf16"))
    assert trainer.fit(resumed, data, tmp_path / "cut.pt", seed=3, progress=False) == h_full
    for a, b in ((full.student, resumed.student), (full.ema, resumed.ema)):
        assert all(torch.equal(p, q)
                   for p, q in zip(a.state_dict().values(), b.state_dict().values()))
    assert torch.load(tmp_path / "cut.pt")["settings"]["precision"] == "bf16"


def test_deviation_error_by_hand_and_the_multi_latent_prior_branch():
    g = torch.Generator().manual_seed(0)
    C, K, H, d = 3, 4, 3, 2
    teacher = torch.randn(C * K, H, d, generator=g)
    shift = torch.randn(C, 1, H, d, generator=g).expand(C, K, H, d).reshape(C * K, H, d)
    # a per-context shift is no error (it is not z-dependent); a scaled response is
    assert float(distill.deviation_error(teacher + shift, teacher, K)) == pytest.approx(0.0, abs=1e-12)
    t = teacher.reshape(C, K, H, d)
    by_hand = sum(float(((0.5 * (t[c, j] - t[c].mean(0))) ** 2).sum()) for c in range(C) for j in range(K))
    assert float(distill.deviation_error(1.5 * teacher, teacher, K)) == pytest.approx(by_hand / teacher.numel(),
                                                                                        rel=1e-5)
    with pytest.raises(ValueError, match="groups of 5"):
        distill.deviation_error(teacher, teacher, 5)
    with pytest.raises(ValueError, match="prior_latents >= 2"):
        DistillConfig.at("smoke", lambda_dev=1.0)
    cfg = DistillConfig.at("smoke", width=16, heads=2, prior_latents=4, lambda_dev=2.0, prior_fraction=0.5)
    dist = make_distiller(cfg)
    logged = dist.update(Batches().sample(6, np.random.default_rng(0)), 0, torch.Generator())
    assert np.isfinite(float(logged["prior/deviation"])) and float(logged["prior/deviation"]) > 0
    # the prior branch's loss is eq. 15's terms plus lambda_dev times the deviation term
    eq15 = cfg.lambda_s * np.mean([float(logged[f"prior/u{r}"]) for r in range(1, FLOW.n_blocks + 1)]) + \
        cfg.lambda_a * float(logged["prior/action"])
    assert float(logged["prior/loss"]) == pytest.approx(eq15 + 2.0 * float(logged["prior/deviation"]), rel=1e-5)
    assert dist.settings()["prior_latents"] == 4 and "prior_latents" not in make_distiller().settings()
