"""Evaluation harness: Wilson intervals, group aggregation, chunk execution, real rollouts."""
import math

import numpy as np
import pytest

import romanflow_lite  # noqa: F401
from romanflow_lite.sim import mt50 as mw
from romanflow_lite.sim import rollout as ev


# ----------------------------------------------------------------------------- statistics

def test_wilson_interval_matches_scipy_and_hand_values():
    from scipy.stats import binomtest
    for k, n in [(0, 10), (3, 10), (10, 10), (17, 20), (1, 1), (123, 500)]:
        ref = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        np.testing.assert_allclose(ev.wilson_interval(k, n), (ref.low, ref.high), atol=1e-9)
    # by hand, 0/10: lower 0, upper z^2 / (n + z^2)
    z2 = 1.959963984540054 ** 2
    assert ev.wilson_interval(0, 10)[0] == 0.0
    assert math.isclose(ev.wilson_interval(0, 10)[1], z2 / (10 + z2), rel_tol=1e-12)
    assert ev.wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="11/10"):
        ev.wilson_interval(11, 10)


COUNTS = {  # hand-built: two groups with unequal episode counts
    "reach": {"successes": 9, "episodes": 10},
    "door-open": {"successes": 5, "episodes": 10},
    "pick-place": {"successes": 1, "episodes": 20},
}
GROUPS = {"Easy": ["reach", "door-open"], "Hard": ["pick-place"]}


def test_group_summary_is_the_unweighted_mean_of_group_means():
    s = ev.group_summary(COUNTS, GROUPS)
    assert s["Easy"]["mean"] == pytest.approx((0.9 + 0.5) / 2)
    assert (s["Easy"]["successes"], s["Easy"]["episodes"]) == (14, 20)
    assert s["Easy"]["ci"] == pytest.approx(ev.wilson_interval(14, 20))
    assert s["Hard"]["mean"] == pytest.approx(0.05)
    assert s["Mean"]["mean"] == pytest.approx((0.7 + 0.05) / 2)  # not the pooled 15/40
    assert s["Mean"]["episodes"] == 40
    # normal-approximation half width from the per-task binomial variances, by hand
    ac = lambda s, n: (s + 2) / (n + 4) * (1 - (s + 2) / (n + 4)) / (n + 4)  # noqa: E731
    var = ((ac(9, 10) + ac(5, 10)) / 4 + ac(1, 20)) / 4
    lo, hi = s["Mean"]["ci"]
    assert hi - lo == pytest.approx(2 * 1.959963984540054 * math.sqrt(var))
    with pytest.raises(KeyError, match="push"):
        ev.group_summary(COUNTS, {"Hard": ["push"]})
    with pytest.raises(ValueError, match="reach"):
        ev.group_summary({"reach": {"successes": 3, "episodes": 2}}, {"Easy": ["reach"]})
    with pytest.raises(ValueError, match="reach"):
        ev.group_summary({"reach": {"successes": True, "episodes": 2}}, {"Easy": ["reach"]})
    # all-or-nothing tasks still give the mean an interval of non-zero width
    s = ev.group_summary({"reach": {"successes": 10, "episodes": 10},
                          "push": {"successes": 0, "episodes": 10}}, {"Easy": ["reach"], "Hard": ["push"]})
    assert s["Mean"]["ci"][1] - s["Mean"]["ci"][0] > 0.1


def test_seeds_pool_and_spread_and_table(tmp_path):
    results = {}
    ev.add_result(results, "metaworld", "il", 0, COUNTS)
    other = {**COUNTS, "pick-place": {"successes": 11, "episodes": 20}}
    ev.add_result(results, "metaworld", "il", 1, other)
    s = ev.method_summary(results["metaworld"]["il"], GROUPS)
    assert s["Hard"]["mean"] == pytest.approx(12 / 40)
    assert s["Hard"]["seed_std"] == pytest.approx(np.std([0.05, 0.55], ddof=1))
    path = tmp_path / "results.json"
    ev.save_results(path, results)
    assert ev.load_results(path) == results
    table = ev.markdown_table(ev.load_results(path), "metaworld", GROUPS)
    row = [line for line in table.splitlines() if line.startswith("| il ")][0]
    assert f"{s['Mean']['mean']:.3f}" in row and "| 80 | 2 |" in row
    (tmp_path / "bad.json").write_text('{"metaworld": {"il": {"0": {"reach": {"successes": 1}}}}}')
    with pytest.raises(ValueError, match="bad.json.*reach"):
        ev.load_results(tmp_path / "bad.json")


# ----------------------------------------------------------------------------- harness logic

class FakeEnv:
    """A TaskEnv with no physics: obs[0] is the step count; success at step `goal_id`
    (goal 0, or never=True: no success)."""

    obs_dim, action_dim = 3, 2

    def __init__(self, task="reach", horizon=23, never=False):
        self.task, self.horizon, self.never, self.log = task, horizon, never, []

    def reset(self, goal_id):
        self.goal, self.t = goal_id, 0
        return np.array([0, goal_id, 0], np.float32)

    def step(self, action):
        assert self.t < self.horizon, "stepped past the horizon"
        self.log.append((self.goal, self.t, np.asarray(action).copy()))
        self.t += 1
        return np.array([self.t, self.goal, 0], np.float32), 0.0, self.t == self.goal and not self.never

    def obs_dict(self, obs):
        return {"state": obs}

    def render(self):
        return np.full((4, 4, 3), self.t, np.uint8)


def recording_policy(H, calls):
    def policy(obs, task_ids):
        calls.append((obs.copy(), task_ids.copy()))
        # action j of the chunk carries (step the chunk was planned at, j)
        return np.stack([np.stack([np.full(len(obs), 0.0) + obs[:, 0], np.full(len(obs), j)], 1)
                         for j in range(H)], 1)
    return policy


def test_whole_chunk_is_executed_before_replanning():
    H, env, calls = 5, FakeEnv(horizon=23), []
    run = ev.evaluate(recording_policy(H, calls), ["reach"], 1, goal_ids=[0], chunk=H,
                      envs={"reach": [env]}, progress=False)
    assert run.policy_calls == len(calls) == math.ceil(23 / H)      # once per 5 steps
    assert [int(o[0, 0]) for o, _ in calls] == [0, 5, 10, 15, 20]     # planned at chunk starts
    planned = [(int(a[0]), int(a[1])) for _, _, a in env.log]
    assert planned == [(5 * (t // 5), t % 5) for t in range(23)]      # executed in order
    assert run.counts == {"reach": {"successes": 0, "episodes": 1}}
    assert run.episodes[0]["steps"] == 23 and run.env_steps == 23     # never past the horizon
    assert calls[0][1].tolist() == [mw.task_id("reach")]


def test_finished_envs_drop_out_of_the_batch():
    calls = []
    pool = {"reach": [FakeEnv("reach", 20)], "push": [FakeEnv("push", 20, never=True)]}
    run = ev.evaluate(recording_policy(4, calls), ["reach", "push"], 1, goal_ids=[3], chunk=4,
                      envs=pool, progress=False)
    assert [len(o) for o, _ in calls] == [2, 1, 1, 1, 1]     # reach succeeded at step 3
    assert [ids.tolist() for _, ids in calls][1] == [mw.task_id("push")]
    assert run.counts == {"reach": {"successes": 1, "episodes": 1}, "push": {"successes": 0, "episodes": 1}}
    assert [r["steps"] for r in run.episodes] == [3, 20]


def test_idle_env_takes_the_next_episode_at_a_chunk_boundary_and_frames_are_kept():
    calls, env = [], FakeEnv("reach", 20)
    run = ev.evaluate(recording_policy(4, calls), ["reach"], 3, goal_ids=[3, 0, 6], chunk=4,
                      envs={"reach": [env]}, progress=False, render=True, render_episodes=2)
    # episode 0 ends at step 3 (inside chunk 1), episode 1 runs 20 steps (5 chunks), episode 2
    # succeeds at step 6 (2 chunks): 8 calls, each starting a fresh chunk after a reset
    assert len(calls) == 8
    assert [int(o[0, 1]) for o, _ in calls] == [3] + [0] * 5 + [6] * 2
    assert [r["first_success_step"] for r in run.episodes] == [3, None, 6]
    assert run.counts["reach"] == {"successes": 2, "episodes": 3}
    assert run.env_steps == 3 + 20 + 6 == len(env.log)
    assert run.frames[("reach", 0)].shape == (4, 4, 4, 3)               # reset + 3 steps
    assert run.frames[("reach", 1)].shape[0] == 21 and ("reach", 2) not in run.frames


def test_bad_policy_output_is_rejected():
    bad = lambda obs, ids: np.zeros((len(obs), 3, 2))  # noqa: E731
    with pytest.raises(ValueError, match=r"\(1, 5, 2\)"):
        ev.evaluate(bad, ["reach"], 1, chunk=5, envs={"reach": [FakeEnv()]}, progress=False)
    with pytest.raises(ValueError, match="mix benchmarks"):
        ev.evaluate(bad, ["reach", "Lift"], 1, progress=False)
    with pytest.raises(ValueError, match="unknown"):
        ev.evaluate(bad, ["reachh"], 1, progress=False)


# ----------------------------------------------------------------------------- real rollouts

def test_scripted_expert_succeeds_and_random_fails_on_held_out_goals():
    tasks = ["reach", "door-open"]
    run = ev.evaluate(ev.expert_policy(tasks), tasks, 2, chunk=1, progress=False)
    assert run.counts == {t: {"successes": 2, "episodes": 2} for t in tasks}
    assert {r["goal_id"] for r in run.episodes} == {40, 41}             # held-out ids
    assert all(0 < r["first_success_step"] < 200 for r in run.episodes)
    rnd = ev.evaluate(ev.random_policy(4, 5), ["door-open"], 2, chunk=5, progress=False)
    assert rnd.counts["door-open"] == {"successes": 0, "episodes": 2}  # random never opens it
    assert all(r["steps"] == 200 for r in rnd.episodes)


def test_robosuite_env_runs_through_the_harness_with_its_own_horizon():
    pytest.importorskip("robosuite")
    run = ev.evaluate(ev.zero_policy(7, 10), ["lift"], 1, chunk=10, progress=False)
    assert run.benchmark == "robosuite"
    assert run.counts == {"Lift": {"successes": 0, "episodes": 1}}
    assert run.episodes[0]["steps"] == 500 and run.policy_calls == 50
    assert run.episodes[0]["goal_id"] == 40


def test_default_goal_ids_are_held_out():
    from romanflow_lite.sim import collect
    assert ev.default_goal_ids("metaworld", 12) == list(range(40, 52))  # distinct, no cycling
    rs = ev.default_goal_ids("robosuite", 50)
    assert rs == list(range(40, 90))                     # distinct placements, no cycling
    assert not set(rs) & set(collect.robosuite_train_goal_ids(200))
    assert not set(ev.default_goal_ids("metaworld", 50)) & set(mw.train_goal_ids())


# ----------------------------------------------------------------------------- video

def test_video_round_trip_is_atomic_and_keeps_the_picture(tmp_path):
    from romanflow_lite.tools import video
    frames = np.zeros((12, 32, 48, 3), np.uint8)
    for t in range(12):                       # a white square moving right, 2 px a frame
        frames[t, 8:16, 2 * t:2 * t + 8] = 255
    path = video.write_video(tmp_path / "clip.mp4", frames, fps=10)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.mp4"]   # no temp files left
    back = video.read_video(path)
    assert back.shape == frames.shape
    assert np.abs(back.astype(int) - frames).mean() < 8
    cols = [int(np.argmax(f[12].mean(-1) > 128)) for f in back]         # left edge per frame
    assert cols == [2 * t for t in range(12)]
    with pytest.raises(ValueError, match="even"):
        video.write_video(tmp_path / "odd.mp4", np.zeros((2, 5, 6, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        video.write_video(tmp_path / "f.mp4", np.zeros((2, 4, 4, 3), np.float32))
    assert not (tmp_path / "odd.mp4").exists()


def test_tile_pads_short_clips_with_their_last_frame():
    from romanflow_lite.tools import video
    a = np.full((3, 2, 2, 3), 10, np.uint8)
    b = np.stack([np.full((2, 2, 3), v, np.uint8) for v in (20, 30)])
    g = video.tile([a, b, a], cols=2)
    assert g.shape == (3, 4, 4, 3)
    assert g[2, 0, 2, 0] == 30 and g[2, 2, 0, 0] == 10 and g[0, 2, 2, 0] == 0   # pad, clip 3, blank


def test_rendered_expert_rollout_becomes_a_video(tmp_path):
    from romanflow_lite.tools import video
    run = ev.evaluate(ev.expert_policy(["reach"]), ["reach"], 1, chunk=1, render=True, size=64,
                      progress=False)
    frames = run.frames[("reach", 0)]
    assert frames.shape == (run.episodes[0]["steps"] + 1, 64, 64, 3)
    assert frames.std() > 5                    # a picture, not a blank buffer
    back = video.read_video(video.write_video(tmp_path / "reach.mp4", frames, fps=30))
    assert back.shape == frames.shape


def test_add_result_accumulates_tasks_of_one_row():
    results = {}
    ev.add_result(results, "robosuite", "il", 0, {"Lift": {"successes": 18, "episodes": 20}})
    ev.add_result(results, "robosuite", "il", 0, {"PickPlaceCan": {"successes": 0, "episodes": 20}})
    assert set(results["robosuite"]["il"]["0"]) == {"Lift", "PickPlaceCan"}
    ev.add_result(results, "robosuite", "il", 0, {"Lift": {"successes": 17, "episodes": 20}})
    assert results["robosuite"]["il"]["0"]["Lift"]["successes"] == 17


def test_seed_difference_is_paired_by_seed_with_a_t_interval():
    groups = {"A": ["t1"], "B": ["t2"]}

    def row(*rates):  # per seed: (t1 successes, t2 successes) out of 10
        return {str(s): {"t1": {"successes": a, "episodes": 10}, "t2": {"successes": b, "episodes": 10}}
                for s, (a, b) in enumerate(rates)}
    a = row((5, 7), (6, 6), (8, 4))   # group means per seed: 0.6, 0.6, 0.6
    b = row((4, 4), (5, 5), (3, 5))   # 0.4, 0.5, 0.4
    d = ev.seed_difference(a, b, groups)
    assert d["diffs"] == pytest.approx([0.2, 0.1, 0.2])
    assert d["mean"] == pytest.approx(0.5 / 3)
    sd = np.std([0.2, 0.1, 0.2], ddof=1)
    half = 4.302652729911275 * sd / math.sqrt(3)  # t_{0.975, 2}
    assert d["ci"] == pytest.approx((0.5 / 3 - half, 0.5 / 3 + half))
    one = ev.seed_difference({"0": a["0"]}, b, groups)
    assert one["diffs"] == pytest.approx([0.2]) and math.isnan(one["ci"][0])
    with pytest.raises(ValueError, match="share no seed"):
        ev.seed_difference({"9": a["0"]}, b, groups)
