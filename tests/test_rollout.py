"""The rollout harness: chunk execution, batching, real rollouts and video of them."""
import math

import numpy as np
import pytest

import romanflow_lite  # noqa: F401
from romanflow_lite.sim import mt50 as mw
from romanflow_lite.sim import rollout as ev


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


def test_max_steps_ends_episodes_early_as_failures():
    calls = []
    pool = {"reach": [FakeEnv("reach", 20)], "push": [FakeEnv("push", 20, never=True)]}
    run = ev.evaluate(recording_policy(4, calls), ["reach", "push"], 1, goal_ids=[9], chunk=4,
                      envs=pool, progress=False, max_steps=6)
    # success would come at step 9: past the cap, so both episodes fail after 6 steps
    assert [r["steps"] for r in run.episodes] == [6, 6] and run.env_steps == 12
    assert run.counts["reach"] == {"successes": 0, "episodes": 1}
    assert len(calls) == 2                                    # chunks of 4: steps 1-4, 5-6
    with pytest.raises(ValueError, match="max_steps must be None or an integer >= 1"):
        ev.evaluate(recording_policy(4, []), ["reach"], 1, envs=pool, progress=False, max_steps=0)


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
    run = ev.evaluate(mw.expert_policy(tasks), tasks, 2, chunk=1, progress=False)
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
    run = ev.evaluate(mw.expert_policy(["reach"]), ["reach"], 1, chunk=1, render=True, size=64,
                      progress=False)
    frames = run.frames[("reach", 0)]
    assert frames.shape == (run.episodes[0]["steps"] + 1, 64, 64, 3)
    assert frames.std() > 5                    # a picture, not a blank buffer
    back = video.read_video(video.write_video(tmp_path / "reach.mp4", frames, fps=30))
    assert back.shape == frames.shape


