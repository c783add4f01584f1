"""The affine student (student.AffineStudent, eq. 14): z is its running estimate, so at
initialisation it returns z exactly, and distill's eq. 15-17 train it as they train
OneStepStudent."""
import numpy as np
import pytest
import torch

from romanflow_lite import distill
from romanflow_lite.config import DistillConfig, FlowConfig
from romanflow_lite.policy import FlowPolicy
from romanflow_lite.student import (STUDENTS, AffineStudent, OneStepPolicy, OneStepStudent,
                                    StudentOutput, make_student)

pytestmark = pytest.mark.usefixtures("one_thread")

FLOW = FlowConfig(action_dim=2, chunk=3, context_dim=8, n_context=2, n_blocks=3, width=16,
                  depth=1, heads=2, train_noise=0.05)
CFG = DistillConfig.at("smoke", width=16, heads=2, steps=8, batch_size=6, log_every=2,
                       ckpt_every=4, ema_horizon=0.5)
OBS_DIM, N_TASKS = 5, 3


def randomize_heads(module: torch.nn.Module, seed: int = 0, std: float = 0.3) -> None:
    """Random values for every zero-initialised read-out head (the flow's blocks, the stages)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if ".head." in f".{name}":
                p.copy_(std * torch.randn(p.shape, generator=g, dtype=p.dtype))


def make_teacher(seed: int = 0) -> FlowPolicy:
    torch.manual_seed(seed)
    teacher = FlowPolicy(OBS_DIM, N_TASKS, FLOW, hidden=16)
    randomize_heads(teacher.flow, seed)
    return teacher.eval()


def latents_and_contexts(cfg: FlowConfig, B: int = 4, seed: int = 1, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, cfg.chunk, cfg.action_dim, generator=g, dtype=dtype),
            torch.randn(B, cfg.n_context, cfg.context_dim, generator=g, dtype=dtype))


@pytest.mark.parametrize("scale", ["smoke", "lite"])
@pytest.mark.parametrize("denoise_stage", [True, False])
def test_at_init_the_student_returns_z_exactly(scale, denoise_stage):
    flow_cfg, cfg = FlowConfig.at(scale), DistillConfig.at(scale)
    torch.manual_seed(0)
    student = AffineStudent(flow_cfg, cfg, denoise_stage)
    assert len(student.stages) == flow_cfg.n_blocks + denoise_stage
    for seed in range(3):
        z, c = latents_and_contexts(flow_cfg, seed=seed)
        with torch.no_grad():
            out = student(z, c)
        assert torch.equal(out.actions, z) and all(torch.equal(u, z) for u in out.states)
    # the existing student, initialised at random, does not (its z enters once, linearly)
    with torch.no_grad():
        assert not torch.allclose(OneStepStudent(flow_cfg, cfg)(z, c).actions, z, atol=0.1)


def test_at_init_the_policy_returns_its_z_clamped():
    teacher = make_teacher()
    student = make_student(FLOW, CFG, "affine")
    policy = OneStepPolicy(teacher.encoder, student)
    obs, task = np.random.default_rng(0).normal(size=(6, OBS_DIM)), np.array([0, 1, 2, 0, 1, 2])
    a = policy.act(obs, task, temperature=1.5, generator=torch.Generator().manual_seed(4))
    z = 1.5 * torch.randn((6, FLOW.chunk, FLOW.action_dim), generator=torch.Generator().manual_seed(4))
    assert (z.abs() > 1).any()  # so the clamp is exercised
    np.testing.assert_array_equal(a, z.clamp(-1, 1).numpy())
    np.testing.assert_array_equal(policy.act(obs, task), np.zeros_like(a))  # temperature 0: z = 0


@pytest.mark.parametrize("denoise_stage", [True, False])
def test_actions_path_equals_forward_bit_for_bit(denoise_stage):
    torch.manual_seed(0)
    student = AffineStudent(FLOW, CFG, denoise_stage)
    randomize_heads(student)
    z, c = latents_and_contexts(FLOW)
    with torch.no_grad():
        out = student(z, c)
        assert (out.actions - z).abs().max() > 0.1  # no longer the identity
        assert torch.equal(student.actions(z, c), out.actions)
        assert torch.equal(out.actions, out.states[-1]) is (not denoise_stage)
        teacher = make_teacher()
        policy = OneStepPolicy(teacher.encoder, student)
        obs, task = np.random.default_rng(1).normal(size=(4, OBS_DIM)), np.array([0, 1, 2, 0])
        ctx = teacher.encoder(torch.as_tensor(obs, dtype=torch.float32), torch.as_tensor(task))
        for T in (0.0, 0.8):
            a = policy.act(obs, task, temperature=T, generator=torch.Generator().manual_seed(2))
            zT = T * torch.randn(z.shape, generator=torch.Generator().manual_seed(2))
            np.testing.assert_array_equal(a, student(zT, ctx).actions.clamp(-1, 1).numpy())


def test_stage_outputs_fit_the_distillation_and_train_every_parameter():
    teacher = make_teacher()
    student = make_student(FLOW, CFG, "affine")
    a = torch.rand(5, FLOW.chunk, FLOW.action_dim, generator=torch.Generator().manual_seed(3)) * 2 - 1
    _, c = latents_and_contexts(FLOW, B=5, seed=3)
    gen = torch.Generator().manual_seed(5)
    data = distill.data_trajectory(teacher.flow, a, c, gen)
    prior = distill.prior_trajectory(teacher.flow, c, 0.5, gen)

    def loss_of():
        total = 0.0
        for target in (data, prior):
            out = student(target.z, c)
            assert isinstance(out, StudentOutput) and len(out.states) == FLOW.n_blocks
            assert [u.shape for u in out.states] == [h.shape for h in target.states]
            loss, errors, _ = distill.trajectory_loss(out, target, 1.0, 1.0)
            assert errors.shape == (FLOW.n_blocks,)
            total = total + loss
        return total

    heads = {n for n, _ in student.named_parameters() if ".head." in n}
    opt = torch.optim.Adam(student.parameters(), lr=1e-2)
    loss_of().backward()
    for n, p in student.named_parameters():  # the zero heads block every other path
        assert torch.isfinite(p.grad).all() and (p.grad.abs().sum() > 0) == (n in heads), n
    before = {n: p.detach().clone() for n, p in student.named_parameters()}
    opt.step()
    opt.zero_grad()
    assert all(not torch.equal(p, before[n]) for n, p in student.named_parameters() if n in heads)
    loss_of().backward()
    for n, p in student.named_parameters():
        assert torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, n


def test_distiller_trains_it_unchanged():
    teacher = make_teacher()
    torch.manual_seed(0)
    student = make_student(FLOW, CFG, "affine")
    d = distill.Distiller(teacher, student, CFG)
    g = torch.Generator().manual_seed(0)
    batch = {"obs": torch.randn(6, OBS_DIM, generator=g), "task": torch.tensor([0, 1, 2, 0, 1, 2]),
             "actions": torch.rand(6, FLOW.chunk, FLOW.action_dim, generator=g) * 2 - 1}
    before = [p.detach().clone() for p in student.parameters()]
    for step in range(2):
        logged = d.update(batch, step, torch.Generator().manual_seed(step))
        assert np.isfinite(float(logged["loss"])) and f"prior/u{FLOW.n_blocks}" in logged
    assert all(not torch.equal(p, q) for p, q in zip(student.parameters(), before))
    assert set(d.ema.state_dict()) == set(student.state_dict())


def test_d_actions_d_z_at_init_is_the_identity():
    torch.manual_seed(0)
    student = AffineStudent(FLOW, CFG).double()
    z, c = latents_and_contexts(FLOW, B=1, dtype=torch.float64)
    D = FLOW.chunk * FLOW.action_dim

    def actions_of(flat):
        return student(flat.view(1, FLOW.chunk, FLOW.action_dim), c).actions.flatten()

    J = torch.autograd.functional.jacobian(actions_of, z.flatten())
    assert torch.equal(J, torch.eye(D, dtype=torch.float64))
    randomize_heads(student)  # trained-like heads: no longer the identity, so this can fail
    J = torch.autograd.functional.jacobian(actions_of, z.flatten())
    assert (J - torch.eye(D, dtype=torch.float64)).abs().max() > 0.05


def test_bad_inputs_raise_clear_errors():
    student = make_student(FLOW, CFG, "affine")
    z, c = latents_and_contexts(FLOW)
    with pytest.raises(ValueError, match=r"student z: expected shape \(B, 3, 2\)"):
        student(z[:, :2], c)
    with pytest.raises(ValueError, match=r"student context: expected shape \(4, 2, 8\)"):
        student.actions(z, c[:3])
    with pytest.raises(TypeError, match="AffineStudent"):
        AffineStudent(FLOW, FLOW)
    with pytest.raises(ValueError, match="temperature must be >= 0"):
        student.generate(c, -1.0)
    with pytest.raises(ValueError, match="unknown student kind 'gauss'"):
        make_student(FLOW, CFG, "gauss")
    assert STUDENTS == ("one_step", "affine")
    assert type(make_student(FLOW, CFG)) is OneStepStudent


def test_the_distillation_builds_and_reloads_the_student_its_config_names(tmp_path):
    from romanflow_lite import distill
    from romanflow_lite.config import DistillConfig, FlowConfig
    from romanflow_lite.student import AffineStudent, OneStepStudent

    class Teacher:  # build_student reads only the teacher's flow config
        flow_cfg = FlowConfig.at("smoke")
    cfg = DistillConfig.at("smoke", student="affine")
    assert isinstance(distill.build_student(Teacher(), cfg), AffineStudent)
    assert isinstance(distill.build_student(Teacher(), DistillConfig.at("smoke")), OneStepStudent)
    with pytest.raises(ValueError, match=r"unknown student kind 'other'"):
        distill.build_student(Teacher(), DistillConfig.at("smoke", student="other"))
