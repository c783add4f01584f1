"""Notebook 07's rollout videos (tools/video.py): labelled panels, stages side by side, real
rollouts through the evaluation harness, and the written mp4 decoded back."""
import gc

import numpy as np
import pytest

import romanflow_lite  # noqa: F401  (MUJOCO_GL before mujoco)
from romanflow_lite.sim import rollout
from romanflow_lite.sim.benchmarks import METAWORLD, ROBOSUITE
from romanflow_lite.tools import video


def clip(T, value, h=32, w=48):
    return np.full((T, h, w, 3), value, np.uint8)


def test_annotate_stacks_a_text_strip_and_leaves_the_picture_alone():
    frames = clip(3, 77)
    out = video.annotate(frames, ["IL", "success at step 2"], [video.TEXT_COLOUR, video.OK_COLOUR])
    bar_h = out.shape[1] - frames.shape[1]
    assert bar_h > 0 and bar_h % 2 == 0 and out.shape[2] == 48      # h264 keeps even sizes
    np.testing.assert_array_equal(out[:, bar_h:], frames)          # the scene below is untouched
    bar = out[0, :bar_h]
    assert (bar.sum(-1) > 0).any(), "no text drawn"
    green = (bar[..., 1] > 150) & (bar[..., 0] < 150)              # the outcome line is green
    assert green.any() and not green[: bar_h // 2].any()           # ... and only the second line
    assert all(np.array_equal(out[t, :bar_h], bar) for t in range(3))
    with pytest.raises(ValueError, match="2 lines but 1 colours"):
        video.annotate(frames, ["a", "b"], [video.TEXT_COLOUR])


def test_comparison_puts_stages_side_by_side_and_holds_the_short_one():
    a = video.Episode("reach", 40, clip(5, 10), success=True, steps=4)
    b = video.Episode("reach", 40, clip(3, 200), success=False, steps=2)
    out = video.comparison_frames({"expert": a, "IL": b})
    bar_h = out.shape[1] - 32
    assert out.shape == (5, 32 + bar_h, 96, 3)
    assert (out[:, bar_h:, :48] == 10).all()                        # left panel: the expert
    assert (out[:, bar_h:, 48:] == 200).all()                       # right: IL, last frame held
    with pytest.raises(ValueError, match="different tasks or layouts"):
        video.comparison_frames({"a": a, "b": video.Episode("reach", 41, clip(2, 0), True, 1)})


def test_written_comparison_of_real_rollouts_decodes_to_its_frame_count_and_size(tmp_path):
    task, layout = "reach", METAWORLD.eval_ids(1)[0]
    env = METAWORLD.make_env(task, render=True, size=64)
    expert = video.record_episode(video.one_episode_expert(METAWORLD, task), task, layout, 1, env,
                                  max_steps=30)
    still = video.record_episode(rollout.zero_policy(4, 5), task, layout, 5, env, max_steps=12)
    assert expert.frames.shape == (expert.steps + 1, 64, 64, 3) and expert.frames.std() > 5
    assert (still.success, still.steps, len(still.frames)) == (False, 12, 13)
    # the same layout in both: the first frame (after reset) is the same picture
    np.testing.assert_array_equal(expert.frames[0], still.frames[0])
    info = video.write_comparison(tmp_path / "reach.mp4", {"expert": expert, "zero": still}, fps=10)
    back = video.read_video(tmp_path / "reach.mp4")
    T = max(expert.steps, still.steps) + 1
    assert back.shape[0] == info["frames"] == T
    assert back.shape[1:] == (info["height"], 128, 3) and info["height"] > 64
    assert info["success"] == {"expert": expert.success, "zero": False}
    env.close()


def test_robosuite_frames_survive_another_renderer_being_freed():
    # robosuite draws into whatever GL context is current; a MetaWorld renderer freed after it
    # was built leaves none, and its frames turn to noise unless its own context is selected.
    rs = ROBOSUITE.make_env("lift", render=True, size=48)
    mw = METAWORLD.make_env("reach", render=True, size=48)
    mw.reset(40)
    mw.render()
    rs.reset(40)
    before = rs.render()
    mw.close()
    del mw
    gc.collect()
    np.testing.assert_array_equal(rs.render(), before)
    ep = video.record_episode(video.one_episode_expert(ROBOSUITE, "Lift"), "Lift", 40, 1, rs, max_steps=5)
    np.testing.assert_array_equal(ep.frames[0], before)           # same layout 40, same picture
    assert ep.frames.shape == (6, 48, 48, 3) and not ep.success
    rs.close()
