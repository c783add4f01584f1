"""The latency harness (tools/latency.py): it times what it says, its checks fail loudly, its
cost model counts what the code does, and `bench latency` refuses bad arguments clearly."""
import time

import numpy as np
import pytest
import torch

from romanflow_lite import decode, distill, policies
from romanflow_lite.config import DistillConfig, FlowConfig, ILConfig
from romanflow_lite.il import build_policy, policy_config
from romanflow_lite.nets import Layer
from romanflow_lite.policy import FlowPolicy
from romanflow_lite.student import OneStepStudent
from romanflow_lite.tools import bench, latency
from romanflow_lite.base import timer
from romanflow_lite.base.files import read_json, save_checkpoint

FLOW = FlowConfig.at("smoke")
IL = ILConfig.at("smoke")
CFG = DistillConfig.at("smoke")


def sizes(obs_dim=7, n_tasks=3):
    return policies.Sizes(obs_dim, n_tasks)


def random_policies(seed=0, flow=FLOW, cfg=CFG):
    files = latency.checkpoint_files("/no/such/folder", "metaworld", 0)
    return latency.load_policies(flow, IL, cfg, files, n_tasks=3, seed=seed)


# -- the harness times what it says -----------------------------------------------------------
def test_a_sleeping_policy_times_as_its_sleep():
    # sleep() never returns early; a loaded machine can only make it later (generous bound)
    out = timer.time_calls({"10ms": lambda: time.sleep(0.010), "25ms": lambda: time.sleep(0.025)},
                                repeats=5, warmup=1)
    assert 10.0 <= out["10ms"]["median_ms"] < 10.0 + 40.0
    assert 25.0 <= out["25ms"]["median_ms"] < 25.0 + 40.0
    assert out["10ms"]["repeats"] == 5 and out["10ms"]["q1_ms"] <= out["10ms"]["median_ms"] <= out["10ms"]["q3_ms"]


def test_interleaving_rotates_the_order_and_warmup_is_not_timed():
    now, log = [0.0], []

    def fake(name, seconds):  # a policy that takes `seconds` on a fake clock
        def call():
            log.append(name)
            now[0] += seconds
        return call
    calls = {"a": fake("a", 0.001), "b": fake("b", 0.002), "c": fake("c", 0.004)}
    out = timer.time_calls(calls, repeats=4, warmup=2, clock=lambda: now[0])
    assert log == list("abc" "bca" "cab" "abc" "bca" "cab")  # round r starts at policy r mod 3
    assert {k: v["repeats"] for k, v in out.items()} == {"a": 4, "b": 4, "c": 4}
    for name, ms in (("a", 1.0), ("b", 2.0), ("c", 4.0)):
        assert out[name]["median_ms"] == pytest.approx(ms) and out[name]["iqr_ms"] == pytest.approx(0)


def test_summary_is_median_and_quartiles():
    s = timer.summarize([0.004, 0.001, 0.003, 0.002, 0.100])  # one slow outlier
    assert s["median_ms"] == pytest.approx(3.0) and s["q1_ms"] == pytest.approx(2.0)
    assert s["q3_ms"] == pytest.approx(4.0) and s["iqr_ms"] == pytest.approx(2.0)


@pytest.mark.parametrize("kwargs, match", [
    (dict(calls={}), "nothing to time"), (dict(repeats=0), "repeats"), (dict(repeats=2.5), "repeats"),
    (dict(warmup=-1), "warmup"), (dict(calls={"x": 3}), "'x' is not callable")])
def test_harness_refuses_bad_arguments(kwargs, match):
    args = {"calls": {"x": lambda: None}, "repeats": 3, **kwargs}
    with pytest.raises((ValueError, TypeError), match=match):
        timer.time_calls(**args)


# -- the checks fail loudly ---------------------------------------------------------------------
def test_cached_inverse_check_passes_and_fails_on_a_tampered_cache(monkeypatch):
    p = random_policies()
    obs, task = latency.observation_batch(p.teacher.encoder, 4)
    assert latency.check_cached_inverse(p.teacher, obs, task) < 1e-5
    step = decode.FastCache.step
    monkeypatch.setattr(decode.FastCache, "step", lambda self, x: step(self, x) + 1e-3)
    with pytest.raises(AssertionError, match="cached inverse .* differ by"):
        latency.check_cached_inverse(p.teacher, obs, task)


def test_student_check_against_its_checkpoint(tmp_path):
    p = random_policies()
    obs, task = latency.observation_batch(p.teacher.encoder, 3)
    assert latency.check_student(p.student, obs, task) == {"deploy_path_equals_forward": True,
                                                          "matches_checkpoint": None}
    ckpt = tmp_path / "05_student_metaworld_s0.pt"
    save_checkpoint({"ema": p.student.student.state_dict()}, ckpt)
    assert latency.check_student(p.student, obs, task, ckpt)["matches_checkpoint"] is True
    with torch.no_grad():
        p.student.student.heads[-1][1].bias.add_(1e-6)  # the timed student is not the file's
    with pytest.raises(AssertionError, match="differ from the file's 'ema' weights at .*heads"):
        latency.check_student(p.student, obs, task, ckpt)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("batch", [1, 9])
def test_student_deployment_path_is_its_forward_bit_for_bit(dtype, batch):
    flow = FlowConfig.at("smoke", chunk=4, action_dim=3, n_blocks=3)
    student = OneStepStudent(flow, DistillConfig.at("smoke", depth=2)).to(dtype)
    for param in student.parameters():  # generic weights, not the zero-initialised ones
        torch.nn.init.normal_(param, std=0.3)
    g = torch.Generator().manual_seed(batch)
    z = torch.randn(batch, 4, 3, generator=g, dtype=dtype)
    ctx = torch.randn(batch, flow.n_context, flow.context_dim, generator=g, dtype=dtype)
    with torch.no_grad():
        assert torch.equal(student.actions(z, ctx), student(z, ctx).actions)
        assert torch.equal(student.generate(ctx), student(torch.zeros_like(z), ctx).actions)


# -- the policies ---------------------------------------------------------------------------------
def test_checkpoint_files_follow_the_run_folders_naming(tmp_path):
    from romanflow_lite import series
    from romanflow_lite.run_folder import RunFolder
    folder = RunFolder("06", "smoke", 0, tmp_path / "run", tmp_path / "data", ["robosuite"])
    files = latency.checkpoint_files(folder.paths.checkpoints, "robosuite/lift", 2)
    assert files == {"teacher": folder.checkpoint(series.NFIQL, "robosuite/lift", 2),
                     "student": folder.checkpoint(series.STUDENT, "robosuite/lift", 2),
                     "bc": folder.checkpoint(series.IL_BC, "robosuite/lift", 2)}
    assert files["teacher"].name == "03_nfiql_robosuite_lift_s2.pt"  # the names users see on disk


def save_teacher(teacher, path):
    save_checkpoint({"actors": {"flow": teacher.state_dict()},
                     "model_config": {"actors": {"flow": policy_config(teacher)}}}, path)


def test_load_policies_takes_each_checkpoint_present_and_says_so(tmp_path):
    torch.manual_seed(3)
    teacher = build_policy("flow", sizes(), FLOW, IL, seed=3)
    teacher.encoder.set_normalization(np.arange(7.0), np.full(7, 2.0))
    bc = build_policy("bc", sizes(), FLOW, IL, seed=4)
    student = distill.build_student(teacher, CFG, seed=5)
    files = latency.checkpoint_files(tmp_path, "metaworld", 0)
    save_teacher(teacher, files["teacher"])

    p = latency.load_policies(FLOW, IL, CFG, files, n_tasks=3)
    assert p.weights == {"teacher": "trained", "student": "random", "bc": "random"}
    assert p.checkpoints == {"teacher": files["teacher"]}
    for key, value in teacher.state_dict().items():
        assert torch.equal(p.teacher.state_dict()[key], value), key  # normalisation included
    assert p.student.encoder is p.teacher.encoder and p.bc.encoder.obs_dim == 7

    save_checkpoint({"ema": student.state_dict(), "student": student.state_dict(),
                     "model_config": distill.student_config(teacher, CFG)}, files["student"])
    save_checkpoint({"model": bc.state_dict(), "model_config": policy_config(bc)}, files["bc"])
    p = latency.load_policies(FLOW, IL, CFG, files, n_tasks=3)
    assert p.weights == {"teacher": "trained", "student": "trained", "bc": "trained"}
    assert all(torch.equal(a, b) for a, b in zip(p.student.student.parameters(), student.parameters()))
    assert all(torch.equal(a, b) for a, b in zip(p.bc.parameters(), bc.parameters()))
    counts = p.parameters()
    assert counts["teacher_cached"] == counts["teacher_naive"] == sum(x.numel() for x in teacher.parameters())
    assert counts["student"] == sum(x.numel() for x in teacher.encoder.parameters()) + sum(
        x.numel() for x in student.parameters())

    files["teacher"].unlink()  # no teacher: the student cannot be its student
    p = latency.load_policies(FLOW, IL, CFG, files, n_tasks=3)
    assert p.weights == {"teacher": "random", "student": "random", "bc": "trained"}

    save_teacher(teacher, files["teacher"])
    with pytest.raises(ValueError, match="made with FlowConfig.width 32"):  # another size: refused
        latency.load_policies(FlowConfig.at("smoke", width=64), IL, CFG, files, n_tasks=3)


def test_measure_rows_and_speedups():
    p = random_policies()
    rows = latency.measure(p, [1, 3], repeats=2, warmup=1)
    assert [(r["policy"], r["batch"]) for r in rows] == [(q, B) for B in (1, 3) for q in latency.POLICIES]
    for r in rows:
        assert r["median_ms"] > 0 and r["threads"] == torch.get_num_threads()
        assert r["per_step_ms"] == pytest.approx(r["median_ms"] / FLOW.chunk)
    ms = {(r["policy"], r["batch"]): r["median_ms"] for r in rows}
    s = latency.speedups(rows)[str(torch.get_num_threads())]
    assert s["3"]["student_over_cached"] == pytest.approx(ms[("teacher_cached", 3)] / ms[("student", 3)])
    assert s["1"]["cached_over_naive"] == pytest.approx(ms[("teacher_naive", 1)] / ms[("teacher_cached", 1)])
    with pytest.raises(ValueError, match="unknown policies \\['teacher_fast'\\]"):
        latency.measure(p, [1], repeats=1, only=["teacher_fast"])


def test_policy_calls_are_the_policies_acts():
    p = random_policies()
    obs, task = latency.observation_batch(p.teacher.encoder, 5, seed=1)
    assert obs.dtype == np.float32 and obs.shape == (5, p.teacher.encoder.obs_dim)
    assert list(task) == [0, 1, 2, 0, 1]
    calls = latency.policy_calls(p, obs, task, temperature=0.5, seed=2)
    g = torch.Generator().manual_seed(2)
    np.testing.assert_array_equal(calls["teacher_cached"](), p.teacher.act(obs, task, 0.5, g))
    # the student samples at the teacher's temperature, as notebook 05's main row
    np.testing.assert_array_equal(calls["student"](), p.student.act(obs, task, 0.5, torch.Generator().manual_seed(2)))
    assert not np.array_equal(calls["student"](), p.student.act(obs, task))  # not z = 0
    np.testing.assert_array_equal(calls["bc"](), p.bc.act(obs, task))
    assert calls["teacher_naive"]().shape == (5, FLOW.chunk, FLOW.action_dim)
    # Jacobi-k draws z as the teacher does: with k = H sweeps it is the cached teacher's chunk,
    # with one sweep (on these random weights) another
    from romanflow_lite.jacobi import JacobiPolicy
    def fresh(policy):  # each call in `calls` keeps its generator: compare first draws only
        return policy.act(obs, task, 0.5, torch.Generator().manual_seed(2))
    for k in latency.JACOBI_SWEEPS:
        np.testing.assert_array_equal(calls[f"jacobi_{k}"](), fresh(JacobiPolicy(p.teacher, k)))
    np.testing.assert_allclose(fresh(JacobiPolicy(p.teacher, FLOW.chunk)), fresh(p.teacher), atol=1e-4)
    assert np.abs(fresh(JacobiPolicy(p.teacher, 1)) - fresh(p.teacher)).max() > 1e-3


# -- the cost model counts what the code does ------------------------------------------------
def counted(run, modules):
    """Brute force: every nets.Layer call's queries and keys, recorded by forward pre-hooks."""
    seen = {"layer_calls": 0, "token_layers": 0, "attention_pairs": 0}

    def hook(_module, args):
        x, kv = args[0], (args[2] if len(args) > 2 else None)
        keys = x.shape[1] + (kv[0].shape[2] if kv else 0)  # cached keys, then the new tokens'
        seen["layer_calls"] += 1
        seen["token_layers"] += x.shape[1]
        seen["attention_pairs"] += x.shape[1] * keys
    handles = [m.register_forward_pre_hook(hook) for m in modules.modules() if isinstance(m, Layer)]
    try:
        with torch.no_grad():
            run()
    finally:
        for h in handles:
            h.remove()
    return seen


@pytest.mark.parametrize("sizes_", [dict(), dict(chunk=1), dict(chunk=7, n_blocks=3, depth=2),
                                    dict(n_context=3, chunk=4, n_blocks=1)])
def test_cost_model_counts_match_a_brute_force_count(sizes_):
    flow_cfg = FlowConfig.at("smoke", **sizes_)
    d_cfg = DistillConfig.at("smoke", depth=2)
    policy = FlowPolicy(7, 3, flow_cfg, hidden=16)
    z = torch.randn(2, flow_cfg.chunk, flow_cfg.action_dim)
    ctx = torch.randn(2, flow_cfg.n_context, flow_cfg.context_dim)
    for decode_, kind in (("naive", "naive"), ("reference", "cached")):
        got = counted(lambda: policy.flow.inverse(z, ctx, decode=decode_), policy.flow)
        want = latency.teacher_cost(flow_cfg, kind)
        assert got == {k: getattr(want, k) for k in got}, kind
    student = OneStepStudent(flow_cfg, d_cfg)
    got = counted(lambda: student(z, ctx), student)
    want = latency.student_cost(flow_cfg, d_cfg)
    assert got == {k: getattr(want, k) for k in got}
    assert want.width == d_cfg.width and latency.teacher_cost(flow_cfg, "naive").width == flow_cfg.width


def test_cost_model_closed_forms_and_macs():
    cfg = FlowConfig.at("lite")  # L 4, H 5, n_c 2, depth 2, width 128
    naive, cached = latency.teacher_cost(cfg, "naive"), latency.teacher_cost(cfg, "cached")
    assert naive.layer_calls == cached.layer_calls == 4 * 5 * 2
    assert naive.token_layers == 4 * 2 * (5 * 2 + 5 * 6 // 2) and cached.token_layers == 4 * 2 * (2 + 5)
    student = latency.student_cost(cfg, DistillConfig.at("lite"))
    assert (student.layer_calls, student.token_layers) == (5, 5 * 7)
    assert student.macs(3) == 3 * (12 * 96 ** 2 * 35 + 2 * 96 * 5 * 49)
    with pytest.raises(ValueError, match="decode must be 'naive' or 'cached'"):
        latency.teacher_cost(cfg, "fast")


def test_latency_model_fit_recovers_its_coefficients():
    truth = {"fixed_s": 3e-4, "per_layer_call_s": 1.5e-4, "per_mac_s": 2e-11}
    costs = [latency.teacher_cost(FlowConfig.at("lite", chunk=H), "cached") for H in (2, 5, 9)]
    costs += [latency.student_cost(FlowConfig.at("lite", chunk=H), DistillConfig.at("lite")) for H in (2, 16)]
    points = [(c, B) for c in costs for B in (1, 50)]
    seconds = [latency.predict_latency(truth, c, B) for c, B in points]
    fit = latency.fit_latency_model([c.layer_calls for c, _ in points], [c.macs(B) for c, B in points], seconds)
    for key, value in truth.items():
        assert fit[key] == pytest.approx(value, rel=1e-6)
    with pytest.raises(ValueError, match=">= 3 points"):
        latency.fit_latency_model([1, 2], [1, 2], [1, 2])
    with pytest.raises(ValueError, match="do not separate calls from MACs"):
        latency.fit_latency_model([1, 2, 3], [10, 20, 30], [1, 2, 3])


def test_evaluation_batch_is_the_first_call_of_the_env_pool():
    # make_env_pool: max(1, min(episodes, max_envs // tasks)) envs per task
    assert latency.evaluation_batch(50, 20, 50) == 50       # MetaWorld lite: one env per task
    assert latency.evaluation_batch(1, 20, 50) == 20        # a robosuite task at lite
    assert latency.evaluation_batch(3, 2, 50) == 6          # MetaWorld smoke: 3 tasks, 2 episodes
    assert latency.evaluation_batch(80, 5, 50) == 80        # more tasks than envs: one each


# -- the command line ---------------------------------------------------------------------------
def test_bench_latency_runs_and_writes_its_figures(tmp_path, capsys):
    default = torch.get_num_threads()
    results = bench.main(["latency", "--scale", "smoke", "--repeats", "2", "--warmup", "1",
                          "--threads", "1", "--batch", "1,3", "--run-dir", str(tmp_path),
                          "--json", str(tmp_path / "lat.json")])
    assert torch.get_num_threads() == default
    (r,) = results
    assert r["threads"] == 1 and r["weights"] == "teacher random, student random, bc random"
    assert r["student_matches_checkpoint"] == "no checkpoint (random)"
    assert r["max_abs_diff_cached_naive"] < 1e-4
    for B in (1, 3):
        for p in latency.POLICIES:
            assert r[f"{p}_ms_b{B}"] > 0
        assert r[f"student_over_cached_b{B}"] == pytest.approx(r[f"teacher_cached_ms_b{B}"] / r[f"student_ms_b{B}"])
        assert r[f"student_ms_per_step_b{B}"] == pytest.approx(r[f"student_ms_b{B}"] / 5)
    assert r["layer_calls_cached"] == 2 * 5 * 1 and r["layer_calls_student"] == 3
    assert read_json(tmp_path / "lat.json")[0]["student_over_cached_b1"] == pytest.approx(r["student_over_cached_b1"])
    assert "student_over_cached_b3" in capsys.readouterr().out


@pytest.mark.parametrize("design", ["one_step", "affine"])
def test_bench_latency_times_the_student_design_asked_for(tmp_path, design):
    (r,) = bench.main(["latency", "--scale", "smoke", "--repeats", "1", "--warmup", "0",
                       "--threads", "1", "--batch", "1", "--run-dir", str(tmp_path), "--student", design])
    assert r["student_design"] == design and r["student_ms_b1"] > 0
    kinds = {"one_step": "OneStepStudent", "affine": "AffineStudent"}
    cfg = DistillConfig.at("smoke", student=design)
    built = latency.load_policies(FLOW, IL, cfg, latency.checkpoint_files(tmp_path, "metaworld", 0), n_tasks=3)
    assert type(built.student.student).__name__ == kinds[design]


def test_bench_latency_times_the_run_folders_checkpoints(tmp_path):
    teacher = build_policy("flow", sizes(39, 50), FLOW, IL, seed=1)  # MetaWorld's smoke shapes
    save_teacher(teacher, latency.checkpoint_files(tmp_path / "checkpoints", "metaworld", 0)["teacher"])
    argv = ["latency", "--scale", "smoke", "--repeats", "1", "--warmup", "0", "--threads", "1",
            "--batch", "1", "--run-dir", str(tmp_path)]
    (r,) = bench.main(argv)
    assert r["weights"] == "teacher trained, student random, bc random" and r["chunk"] == 5
    # --chunk resizes every policy (the paper's H = 16); the run's checkpoints then cannot fit
    (r16,) = bench.main(argv + ["--chunk", "16"])
    assert r16["chunk"] == 16 and r16["layer_calls_cached"] == 2 * 16 * 1
    assert r16["weights"] == "teacher random, student random, bc random"


@pytest.mark.parametrize("argv, message", [
    (["--batch", "0"], "argument --batch: expected integers >= 1 separated by commas, got '0'"),
    (["--batch", "1,x"], "argument --batch: expected integers >= 1"),
    (["--batch", ""], "argument --batch: expected integers >= 1"),
    (["--dataset", "libero"], "argument --dataset: unknown benchmark 'libero'"),
    (["--dataset", "robosuite"], "argument --dataset: dataset name 'robosuite'"),
    (["--run-dir", "/no/such/run"], "argument --run-dir: no such folder '/no/such/run'"),
    (["--seed", "-1"], "argument --seed: expected an integer >= 0, got '-1'"),
    (["--warmup", "two"], "argument --warmup: invalid literal"),
    (["--repeats", "0"], "--repeats must be >= 1"),
])
def test_bench_latency_refuses_bad_arguments(capsys, argv, message):
    with pytest.raises(SystemExit) as exit_:
        bench.main(["latency", "--scale", "smoke", *argv])
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_latency_options_belong_to_the_latency_bench_only(capsys):
    with pytest.raises(SystemExit):
        bench.main(["flow", "--scale", "smoke", "--batch", "1"])
    assert "unrecognized arguments: --batch 1" in capsys.readouterr().err
