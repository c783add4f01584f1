"""Operators, sparse rewards, calibration and a tiny end-to-end generation (collect.py).

Operator statistics are checked against closed forms (Gaussian std, Bernoulli rate, the
renewal-theory share of random-segment steps); rewards against hand-built success sequences;
rollouts on a hand-written 1-D env; the generated file against an independent replay in
MetaWorld, which is deterministic given the goal variation.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from romanflow_lite.sim import collect
from romanflow_lite.sim.collect import (OPERATOR_MIX, SEGMENT_STEPS, Operator, assign_operators,
                                    bisect_strength, operator_param, perturbed_target, sparse_reward)
from romanflow_lite.config import CollectConfig
from romanflow_lite.sim.benchmarks import METAWORLD, ROBOSUITE


class ConstantExpert:
    """Always the same action; records what it was shown."""

    def __init__(self, action):
        self.action = np.asarray(action, dtype=np.float32)
        self.seen, self.resets = [], 0

    def reset(self):
        self.resets += 1

    def act(self, obs):
        self.seen.append(np.array(obs, copy=True))
        return self.action


def run_operator(kind, param, steps, seed=0, action=(0.1, -0.2, 0.3, 0.0), see=None, obs=None):
    expert = ConstantExpert(action)
    op = Operator(kind, param, expert, len(action), np.random.default_rng(seed), see)
    op.reset()
    obs = np.zeros(8) if obs is None else obs
    acts, pert = zip(*(op.act(obs) for _ in range(steps)))
    return np.array(acts), np.array(pert), expert, op


# ----------------------------------------------------------------------------- operators

def test_assign_operators_hand_counts():
    rng = np.random.default_rng(0)
    labels = assign_operators(20, rng)
    # 20 x (0.10, 0.15, 0.20, 0.40, 0.15) = (2, 3, 4, 8, 3) exactly
    assert {k: labels.count(k) for k in OPERATOR_MIX} == dict(clean=2, gauss=3, eps=4, sloppy=8, miscal=3)
    # 7 x shares = (0.7, 1.05, 1.4, 2.8, 1.05): floors (0, 1, 1, 2, 1), the 2 left over go to the
    # largest remainders, sloppy (0.8) and clean (0.7)
    labels = assign_operators(7, rng)
    assert {k: labels.count(k) for k in OPERATOR_MIX} == dict(clean=1, gauss=1, eps=1, sloppy=3, miscal=1)
    assert assign_operators(0, rng) == []
    # shuffled, but reproducibly
    a, b = assign_operators(50, np.random.default_rng(3)), assign_operators(50, np.random.default_rng(3))
    assert a == b and a != sorted(a, key=list(OPERATOR_MIX).index)
    with pytest.raises(ValueError, match="mix"):
        assign_operators(5, rng, {"clean": 0.0})


def test_operator_param_scales_and_caps():
    assert operator_param("gauss", 2.0) == pytest.approx(2 * collect.BASE_PARAM["gauss"])
    assert operator_param("eps", 100.0) == collect.PARAM_CAP["eps"] == 1.0
    assert operator_param("clean", 8.0) == 0.0
    with pytest.raises(ValueError, match="unknown operator 'noisy'"):
        operator_param("noisy", 1.0)
    with pytest.raises(ValueError, match="strength"):
        operator_param("gauss", float("nan"))


def test_clean_operator_is_the_expert():
    acts, pert, expert, _ = run_operator("clean", 0.0, 50)
    assert np.array_equal(acts, np.tile(expert.action, (50, 1))) and not pert.any()
    assert expert.resets == 1


def test_gauss_operator_noise_std():
    sigma, n = 0.1, 20000   # small sigma: clipping at +-1 never triggers around the expert action
    acts, pert, expert, _ = run_operator("gauss", sigma, n)
    noise = acts - expert.action
    assert pert.all()
    np.testing.assert_allclose(noise.mean(0), 0.0, atol=4 * sigma / math.sqrt(n))
    np.testing.assert_allclose(noise.std(0), sigma, rtol=0.03)


def test_eps_operator_rate_and_uniform_actions():
    eps, n = 0.3, 20000
    acts, pert, expert, _ = run_operator("eps", eps, n)
    assert abs(pert.mean() - eps) < 4 * math.sqrt(eps * (1 - eps) / n)
    assert np.array_equal(acts[~pert], np.tile(expert.action, ((~pert).sum(), 1)))
    rand = acts[pert]
    assert rand.min() >= -1 and rand.max() <= 1
    np.testing.assert_allclose(rand.var(0), 1 / 3, rtol=0.06)   # U[-1, 1] has variance 1/3


def _runs(mask):
    """Lengths of the maximal runs of True in a boolean sequence (a trailing run is cut off)."""
    runs, n = [], 0
    for m in mask:
        if m:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    return runs


def test_sloppy_operator_segments():
    p, n = 0.05, 40000
    acts, pert, expert, _ = run_operator("sloppy", p, n, seed=1)
    # renewal argument: a clean gap lasts (1 - p) / p steps on average before a segment starts,
    # a segment lasts (10 + 40) / 2 = 25 steps, so that share of the steps is random
    mean_len = (SEGMENT_STEPS[0] + SEGMENT_STEPS[1]) / 2
    expected = mean_len / (mean_len + (1 - p) / p)
    assert abs(pert.mean() - expected) < 0.03
    runs = _runs(pert)
    assert min(runs) >= SEGMENT_STEPS[0]          # segments never shorter than 10 steps
    assert np.array_equal(acts[~pert], np.tile(expert.action, ((~pert).sum(), 1)))
    # good and bad segments share the episode: with p = 0.05 a 200-step episode has both
    ep_acts, ep_pert, _, _ = run_operator("sloppy", p, 200, seed=2)
    assert 0 < ep_pert.mean() < 1


def test_sloppy_segment_lengths_when_isolated():
    # p tiny: segments rarely touch, so each run is one segment of U{10..40} steps
    _, pert, _, _ = run_operator("sloppy", 0.002, 60000, seed=4)
    runs = np.array(_runs(pert))
    assert runs.min() >= 10 and np.mean(runs <= 40) > 0.95
    assert abs(np.median(runs) - 25) <= 3


def test_miscal_operator_fixed_offset_per_episode():
    see = collect.shift_positions(METAWORLD.miscal_slices("reach"))
    obs = np.arange(39, dtype=np.float64)
    offsets = []
    for seed in range(400):
        acts, pert, expert, op = run_operator("miscal", 0.03, 5, seed=seed, see=see, obs=obs)
        seen = np.stack(expert.seen)
        diff = seen - obs
        for s in METAWORLD.miscal_slices("reach"):   # same offset on object, object 2 and goal
            np.testing.assert_allclose(diff[:, s], np.tile(op.offset, (5, 1)), atol=1e-12)
        rest = np.ones(39, bool)
        for s in METAWORLD.miscal_slices("reach"):
            rest[s] = False
        assert np.all(diff[:, rest] == 0) and pert.all()
        offsets.append(op.offset)
    np.testing.assert_allclose(np.std(offsets, axis=0), 0.03, rtol=0.15)
    with pytest.raises(ValueError, match="see"):
        Operator("miscal", 0.03, ConstantExpert([0.0]), 1, np.random.default_rng(0))


# ----------------------------------------------------------------------------- rewards

def test_sparse_reward_hand_examples():
    r, d = sparse_reward([0, 0, 1])
    assert r.tolist() == [0, 0, 1] and d.tolist() == [0, 0, 1]
    assert r.dtype == np.float32 and d.dtype == np.uint8
    r, d = sparse_reward(np.zeros(200, np.uint8))       # time-limit end: no terminal
    assert not r.any() and not d.any()
    with pytest.raises(ValueError, match="first success at step 1"):
        sparse_reward([0, 1, 0])
    with pytest.raises(ValueError, match="non-empty"):
        sparse_reward([])


class LineEnv:
    """A hand-written TaskEnv: a point on a line moves by 0.1 * action[0]; success at x >= goal."""

    task, obs_dim, action_dim = "line", 2, 1

    def __init__(self, horizon=30):
        self.horizon = horizon

    def reset(self, goal_id):
        self.x, self.goal, self.t = 0.0, 0.1 * goal_id, 0
        return np.array([self.x, self.goal], np.float32)

    def step(self, action):
        assert self.t < self.horizon
        self.t += 1
        self.x += 0.1 * float(action[0])
        return np.array([self.x, self.goal], np.float32), -abs(self.goal - self.x), self.x >= self.goal - 1e-9

    def obs_dict(self, obs):
        return {"state": np.asarray(obs, np.float32)}


def test_rollout_ends_at_first_success():
    env = LineEnv()
    op = Operator("clean", 0.0, ConstantExpert([1.0]), 1, np.random.default_rng(0))
    ep, pert = collect.rollout(env, op, goal_id=5)            # goal 0.5: success after 5 steps
    assert len(ep.actions) == 5 and not pert.any()
    assert ep.success.tolist() == [0, 0, 0, 0, 1]
    assert ep.rewards.tolist() == [0, 0, 0, 0, 1] and ep.dones.tolist() == [0, 0, 0, 0, 1]
    np.testing.assert_allclose(ep.next_obs["state"][:-1], ep.obs["state"][1:])
    np.testing.assert_allclose(ep.obs["state"][:, 0], 0.1 * np.arange(5), atol=1e-6)
    np.testing.assert_allclose(ep.dense_rewards, -np.abs(0.5 - 0.1 * np.arange(1, 6)), atol=1e-6)


def test_rollout_time_limit_is_not_done():
    env = LineEnv(horizon=30)
    op = Operator("clean", 0.0, ConstantExpert([-1.0]), 1, np.random.default_rng(0))
    ep, _ = collect.rollout(env, op, goal_id=5)               # walks away: never succeeds
    assert len(ep.actions) == 30 and not ep.success.any()
    assert not ep.dones.any() and not ep.rewards.any()


# ----------------------------------------------------------------------------- calibration

def test_bisect_strength_finds_synthetic_crossing():
    true_k = 2.5
    calls = []

    def measure(k):                     # success falls with k, crosses 0.5 at k = true_k
        calls.append(k)
        return 1 / (1 + (k / true_k) ** 2)

    k, probes = bisect_strength(measure, 0.5, iters=14, tol=0.0)
    assert abs(math.log(k / true_k)) < 6 * math.log(64) / 2 ** 14 + 1e-9
    assert [p[0] for p in probes] == calls and len(probes) == 14
    assert probes[0][0] == pytest.approx(1.0)          # first probe: the bracket's geometric middle
    # a probe within the tolerance ends the search at once
    k, probes = bisect_strength(lambda k: 0.52, 0.5, iters=5, tol=0.05)
    assert len(probes) == 1 and k == pytest.approx(1.0)
    # no probes: the middle of the bracket
    k, probes = bisect_strength(measure, 0.5, iters=0)
    assert probes == [] and k == pytest.approx(1.0)
    with pytest.raises(ValueError, match="bracket"):
        bisect_strength(measure, 0.5, 2, lo=2.0, hi=1.0)


def test_perturbed_target():
    # overall = 0.1 * 1 + 0.9 * perturbed  =>  perturbed = (0.5 - 0.1) / 0.9
    assert perturbed_target(0.5) == pytest.approx(0.4 / 0.9)
    with pytest.raises(ValueError, match="target"):
        perturbed_target(1.5)


def test_plan_episodes_train_goals_and_seeds():
    sim = METAWORLD
    specs = collect.plan_episodes(sim, "reach", 45, seed=0)
    from romanflow_lite.sim.mt50 import eval_goal_ids
    assert [s.goal_id for s in specs] == [i % 40 for i in range(45)]
    assert not {s.goal_id for s in specs} & set(eval_goal_ids())
    assert len({s.seed for s in specs}) == 45
    cal = collect.plan_episodes(sim, "reach", 45, seed=0, stream=1)
    assert not {s.seed for s in specs} & {s.seed for s in cal}   # calibration has its own stream
    assert specs == collect.plan_episodes(sim, "reach", 45, seed=0)
    assert specs != collect.plan_episodes(sim, "reach", 45, seed=1)


# ----------------------------------------------------------------------------- end to end

@pytest.mark.sim
def test_tiny_generation_writes_reloads_and_replays(tmp_path, monkeypatch):
    from romanflow_lite.datasets import load_dataset
    from romanflow_lite.sim.mt50 import make_env
    cfg = CollectConfig.at("smoke", workers=1, cal_episodes=2, cal_iters=1)
    out = tmp_path / "smoke" / "metaworld_mt50.hdf5"
    report = collect.collect("metaworld", ["reach", "drawer-open"], 4, cfg, out, "smoke", quiet=True)
    ds = load_dataset(out)
    assert len(ds.episodes) == 8 and ds.attrs["env"] == "metaworld"
    assert ds.attrs["generator_version"] == collect.GENERATOR_VERSION
    # robomimic's layout: a JSON env_args attribute on the data group, read back as a dict
    import h5py
    with h5py.File(out) as f:
        raw = json.loads(f["data"].attrs["env_args"])
    assert raw == ds.attrs["env_args"] == METAWORLD.env_args(["reach", "drawer-open"])
    assert raw["env_type"] == "metaworld" and raw["env_kwargs"]["tasks"] == ["reach", "drawer-open"]
    cal = json.loads((tmp_path / "smoke" / "metaworld_calibration.json").read_text())
    assert set(cal["tasks"]) == {"reach", "drawer-open"} and len(cal["tasks"]["reach"]["probes"]) == 1
    for ep in ds.episodes:
        a = ep.attrs
        assert a["operator"] in OPERATOR_MIX and 0 <= a["goal_id"] < 40 and a["env"] == "metaworld"
        assert a["strength"] == pytest.approx(report["strengths"][a["task"]])
        # sparse reward and done rebuilt independently from the stored success flags
        s = ep.success.astype(bool)
        assert s.sum() <= 1 and (not s.any() or s[-1])
        assert np.array_equal(ep.rewards, s.astype(np.float32)) and np.array_equal(ep.dones, s.astype(np.uint8))
        assert len(ep) == 200 or s[-1]
    # MetaWorld is deterministic given the goal: replaying the stored actions gives the stored data
    ep = ds.episodes[0]
    env = make_env(ep.attrs["task"])
    next_obs, success, _ = collect.replay(env, ep.attrs["goal_id"], ep.actions)
    np.testing.assert_allclose(next_obs, ep.next_obs["state"], atol=1e-5)
    assert np.array_equal(success, ep.success)
    render_env = make_env(ep.attrs["task"], render=True, size=32)
    _, _, frames = collect.replay(render_env, ep.attrs["goal_id"], ep.actions[:3], frames_at=[0, 2])
    assert len(frames) == 2 and frames[0].shape == (32, 32, 3) and frames[0].dtype == np.uint8
    # an existing file is kept; the calibration cache is reused (no calibration job runs)
    assert collect.collect("metaworld", ["drawer-open", "reach"], 4, cfg, out, "smoke", quiet=True)["skipped"]
    monkeypatch.setattr(collect, "_calibrate_job", lambda job: pytest.fail("recalibrated"))
    again = collect.collect("metaworld", ["reach", "drawer-open"], 4, cfg, out, "smoke", force=True, quiet=True)
    assert again["strengths"] == report["strengths"]
    # the same plan played again gives the same episodes
    ds2 = load_dataset(out)
    assert all(np.array_equal(a.actions, b.actions) for a, b in zip(ds.episodes, ds2.episodes))


@pytest.mark.sim
def test_pool_matches_in_process():
    sim = METAWORLD
    strengths = {"reach": 2.0, "push": 1.0}
    one, _ = collect.generate(sim, ["reach", "push"], 2, strengths, seed=5, workers=1)
    two, stats = collect.generate(sim, ["reach", "push"], 2, strengths, seed=5, workers=2)
    assert [e.attrs["task"] for e in two] == ["reach", "reach", "push", "push"]
    assert all(np.array_equal(a.actions, b.actions) for a, b in zip(one, two))
    assert stats["env_steps"] == sum(len(e.actions) for e in two) and stats["steps_per_second"] > 0


@pytest.mark.sim
def test_cli_smoke_and_summary(tmp_path, capsys):
    rc = collect.main(["metaworld", "--scale", "smoke", "--tasks", "reach", "--episodes", "2",
                       "--data-dir", str(tmp_path), "--workers", "1"])
    out = capsys.readouterr().out
    assert rc == 0 and "env steps/s" in out and "reach" in out
    from romanflow_lite.datasets import load_dataset
    ds = load_dataset(tmp_path / "smoke" / "metaworld_mt50.hdf5")
    rows = collect.summary_rows(ds.episodes, "metaworld")
    total = [r for r in rows if r["operator"] == "all"]
    assert len(total) == 1 and total[0]["episodes"] == 2
    assert sum(r["episodes"] for r in rows if r["operator"] != "all") == 2
    with pytest.raises(SystemExit, match="collect: error: unknown MetaWorld task 'reech'"):
        collect.main(["metaworld", "--scale", "smoke", "--tasks", "reech", "--data-dir", str(tmp_path),
                      "--force"])
    with pytest.raises(SystemExit, match="collect: error: unknown scale"):
        collect.main(["metaworld", "--scale", "huge"])
    # the generation benchmark: env steps counted from the episodes it played
    assert collect.main(["bench", "--tasks", "reach", "--episodes", "1", "--workers", "1",
                         "--out", str(tmp_path / "bench.json")]) == 0
    (row,) = json.loads((tmp_path / "bench.json").read_text())
    assert row["workers"] == 1 and 0 < row["env_steps"] <= 200 and row["steps_per_cpu_second"] > 0


@pytest.mark.sim
def test_robosuite_operator_path():
    from romanflow_lite.sim.robosuite_tasks import make_env
    sim = ROBOSUITE
    env, expert = make_env("lift"), sim.make_expert("Lift")
    spec = collect.EpisodeSpec("Lift", 0, "clean", sim.train_ids(1)[0], seed=0)
    ep = collect.play(sim, env, expert, spec, strength=1.0)
    assert ep.success[-1] == 1 and ep.success.sum() == 1 and ep.dones[-1] == 1 and len(ep) < 200
    assert set(ep.obs) == {"robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"}
    # a mis-calibrated operator sees the cube position (the first part of "object") shifted
    obs = env.reset(3)
    see = collect.shift_positions(sim.miscal_slices("Lift"))
    offset = np.array([0.01, -0.02, 0.03])
    shifted = env.obs_dict(see(obs, offset).astype(np.float32))
    plain = env.obs_dict(obs)
    np.testing.assert_allclose(shifted["object"][:3] - plain["object"][:3], offset, atol=1e-6)
    np.testing.assert_allclose(shifted["object"][3:], plain["object"][3:])
    np.testing.assert_allclose(shifted["robot0_eef_pos"], plain["robot0_eef_pos"])


def test_existing_dataset_with_other_settings_is_refused(tmp_path):
    import json
    from romanflow_lite.datasets import DataError
    out = tmp_path / "metaworld_mt50.hdf5"
    out.write_bytes(b"")
    manifest = {"attrs": {"env": "metaworld", "seed": 0, "generator_version": collect.GENERATOR_VERSION},
                "per_task": {"reach": {"episodes": 3}, "push": {"episodes": 3}}}
    (tmp_path / "metaworld_mt50.hdf5.manifest.json").write_text(json.dumps(manifest))
    collect.check_existing(out, METAWORLD, ["push", "reach"], 3, 0)  # same settings: fine
    with pytest.raises(DataError, match=r"metaworld_mt50.hdf5: exists but was made with other settings \(seed 0 != 2; episodes per task \[3\] != 5"):
        collect.check_existing(out, METAWORLD, ["reach", "push"], 5, 2)


def test_a_dataset_with_an_older_observation_layout_is_refused_before_a_stage_uses_it(tmp_path):
    """Square's state gained its grasp geometry (14 -> 21 object numbers): a file generated before
    must be regenerated, and a stage asking for it hears so, naming the file and both layouts."""
    import json
    from romanflow_lite.datasets import DataError
    from romanflow_lite.sim.benchmarks import ROBOSUITE
    folder = tmp_path / "lite"
    folder.mkdir()
    out = folder / "robosuite_square.hdf5"
    out.write_bytes(b"")
    old = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 14}
    manifest = {"attrs": {"env": "robosuite", "seed": 0, "generator_version": collect.GENERATOR_VERSION},
                "per_task": {"NutAssemblySquare": {"episodes": 3}}, "obs_keys": old}
    mpath = folder / "robosuite_square.hdf5.manifest.json"
    mpath.write_text(json.dumps(manifest))
    assert ROBOSUITE.obs_shapes("square")["object"] == 21
    for call in (lambda: collect.existing_dataset(tmp_path, "lite", "robosuite/square"),
                 lambda: collect.check_existing(out, ROBOSUITE, ["square"], 3, 0)):
        with pytest.raises(DataError, match=r"robosuite_square.hdf5: observation .*'object': 14.*now give"
                                            r" .*'object': 21.*regenerate it with --force"):
            call()
    manifest["obs_keys"] = ROBOSUITE.obs_shapes("square")   # today's layout: accepted as it is
    mpath.write_text(json.dumps(manifest))
    assert collect.existing_dataset(tmp_path, "lite", "robosuite/square") == out
    with pytest.raises(FileNotFoundError, match=r"no dataset 'robosuite/can' at scale lite; run notebook 00 first"):
        collect.existing_dataset(tmp_path, "lite", "robosuite/can")   # never generated on the way
    assert not (folder / "robosuite_can.hdf5").exists()


# ----------------------------------------------------------------------------- inputs and the CLI

def test_counts_are_errors_not_presets(tmp_path):
    smoke = METAWORLD.config(CollectConfig, "smoke")
    for field, value in (("episodes_per_task", 0), ("workers", 0), ("workers", -2), ("cal_episodes", 0),
                         ("cal_iters", -1)):
        cfg = METAWORLD.config(CollectConfig, "smoke", **{field: value})
        with pytest.raises(ValueError, match=rf"CollectConfig\.{field} must be an integer >= \d, got {value}"):
            collect.collect("metaworld", ["reach"], 2, cfg, tmp_path / "x.hdf5", "smoke", quiet=True)
    assert collect.check_config(METAWORLD.config(CollectConfig, "smoke", cal_iters=0)).cal_iters == 0
    with pytest.raises(ValueError, match="episodes_per_task must be an integer >= 1, got 0"):
        collect.collect("metaworld", ["reach"], 0, smoke, tmp_path / "x.hdf5", "smoke", quiet=True)
    with pytest.raises(ValueError, match="workers must be an integer >= 1, got 0"):
        collect.generate(METAWORLD, ["reach"], 2, {"reach": 1.0}, seed=0, workers=0)
    with pytest.raises(ValueError, match="workers must be an integer >= 1, got 0"):
        collect.bench(["reach"], 1, workers=(1, 0))
    assert list(tmp_path.iterdir()) == []  # nothing ran, nothing was written


def test_cli_none_means_preset_and_zero_is_refused(tmp_path, monkeypatch, capsys):
    got = []
    monkeypatch.setattr(collect, "collect_benchmark", lambda name, cfg, *a, **k: got.append(cfg))
    assert collect.main(["metaworld", "--scale", "smoke", "--data-dir", str(tmp_path)]) == 0
    preset = METAWORLD.config(CollectConfig, "smoke")
    assert (got[-1].episodes_per_task, got[-1].workers) == (preset.episodes_per_task, preset.workers)
    assert collect.main(["metaworld", "--scale", "smoke", "--episodes", "1", "--workers", "1"]) == 0
    assert (got[-1].episodes_per_task, got[-1].workers) == (1, 1)
    for argv, option in ((["metaworld", "--episodes", "0"], "--episodes"), (["robosuite", "--workers", "-1"], "--workers"),
                         (["bench", "--workers", "1,0"], "--workers"), (["bench", "--episodes", "0"], "--episodes")):
        with pytest.raises(SystemExit) as exit_:
            collect.main(argv)
        assert exit_.value.code == 2
        assert f"error: argument {option}: must be an integer >= 1" in capsys.readouterr().err
    assert len(got) == 2


def test_cli_errors_are_one_line_and_a_nonzero_status(tmp_path):
    import subprocess
    import sys
    out = tmp_path / "mt.hdf5"
    out.write_bytes(b"")
    (tmp_path / "mt.hdf5.manifest.json").write_text(json.dumps(
        {"attrs": {"env": "metaworld", "seed": 1, "generator_version": collect.GENERATOR_VERSION},
         "per_task": {"reach": {"episodes": 3}}}))
    cases = [(["metaworld", "--scale", "huge"], 1, "collect: error: unknown scale 'huge'"),
             (["metaworld", "--scale", "smoke", "--tasks", "reach", "--episodes", "3", "--out", str(out)], 1,
              f"collect: error: {out}: exists but was made with other settings (seed 1 != 0)"),
             (["bench", "--tasks", "reech"], 1, "collect: error: unknown MetaWorld task 'reech'"),
             (["metaworld", "--episodes", "0"], 2, "error: argument --episodes: must be an integer >= 1, got '0'")]
    for argv, status, message in cases:
        run = subprocess.run([sys.executable, "-m", "romanflow_lite.sim.collect", *argv],
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == status, (argv, run.stderr)
        assert message in run.stderr and "Traceback" not in run.stderr, (argv, run.stderr)
