"""MetaWorld MT50 (sim/mt50.py): tasks, groups, goal variations, the env protocol, rendering."""
import pickle

import numpy as np
import pytest

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from romanflow_lite.sim import mt50 as envs


def test_task_list_and_groups_partition_mt50():
    from metaworld.env_dict import MT50_V3
    assert len(envs.MT50_TASKS) == 50 == len(set(envs.MT50_TASKS))
    assert [f"{t}-v3" for t in envs.MT50_TASKS] == list(MT50_V3)
    assert {g: len(ts) for g, ts in envs.GROUPS.items()} == {"Easy": 28, "Medium": 11, "Hard": 6, "Very Hard": 5}
    pooled = [t for ts in envs.GROUPS.values() for t in ts]
    assert sorted(pooled) == sorted(envs.MT50_TASKS)
    assert envs.task_id("pick-place-v3") == envs.MT50_TASKS.index("pick-place")
    with pytest.raises(ValueError, match="pick-plate"):
        envs.check_task("pick-plate")


def test_goal_ids_are_disjoint_and_cycle():
    train, ev = envs.train_goal_ids(), envs.eval_goal_ids()
    assert train == list(range(40)) and ev == list(range(40, 50))
    assert not set(train) & set(ev)
    assert envs.eval_goal_ids(23) == list(range(40, 63))  # distinct layouts, no cycling
    assert envs.train_goal_ids(45)[40:] == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match="n must be"):
        envs.eval_goal_ids(-1)
    with pytest.raises(ValueError, match="n must be"):
        envs.train_goal_ids("lite")


def test_goal_variations_match_metaworld_mt1(tmp_path, monkeypatch):
    import metaworld
    monkeypatch.setenv("ROMANFLOW_CACHE", str(tmp_path))
    vecs = envs.goal_rand_vecs("reach")
    ref = [pickle.loads(t.data)["rand_vec"] for t in metaworld.MT1("reach-v3", seed=envs.GOAL_SEED).train_tasks]
    np.testing.assert_array_equal(vecs, np.stack(ref))
    assert len(np.unique(vecs, axis=0)) == 50
    cached = tmp_path / f"metaworld_goals_seed{envs.GOAL_SEED}" / "reach.npy"
    assert cached.exists()
    cached.write_bytes(b"truncated")          # a corrupt cache entry is rebuilt, not trusted
    np.testing.assert_array_equal(envs.goal_rand_vecs("reach"), vecs)
    # evaluation ids past 49 are further MT1 seeds' variations, none equal to a training layout
    ref1 = pickle.loads(metaworld.MT1("reach-v3", seed=envs.GOAL_SEED + 1).train_tasks[5].data)["rand_vec"]
    np.testing.assert_array_equal(envs.goal_rand_vec("reach", 55), ref1)
    extra = np.stack([envs.goal_rand_vec("reach", g) for g in envs.eval_goal_ids(60)])
    assert len(np.unique(np.concatenate([extra, vecs[:40]]), axis=0)) == 100
    with pytest.raises(ValueError, match="non-negative integer"):
        envs.goal_rand_vec("reach", -1)


@pytest.fixture(scope="module")
def reach():
    env = envs.make_env("reach")
    yield env
    env.close()


def test_reset_is_fixed_by_goal_id(reach):
    assert isinstance(reach, envs.TaskEnv)
    a, b, c = reach.reset(3), reach.reset(3), reach.reset(44)
    assert a.dtype == np.float32 and a.shape == (39,)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[36:39], c[36:39])      # goal position lives in obs[36:39] (MT50)
    assert reach.obs_dict(np.stack([a, c]))["state"].shape == (2, 39)
    assert not np.allclose(reach.reset(50)[36:39], reach.reset(0)[36:39])  # an extra held-out layout
    with pytest.raises(ValueError, match="goal_id"):
        reach.reset(-1)



def test_step_checks_action_and_horizon(reach):
    reach.reset(0)
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        reach.step(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        reach.step(np.array([0, np.nan, 0, 0]))
    # out-of-range actions are clipped: same result as the clipped action
    o1, r1, _ = reach.step(np.array([5.0, -3.0, 0.2, 9.0]))
    reach.reset(0)
    o2, r2, _ = reach.step(np.array([1.0, -1.0, 0.2, 1.0]))
    np.testing.assert_array_equal(o1, o2)
    assert r1 == r2
    reach.reset(0)
    for _ in range(reach.horizon):
        reach.step(np.zeros(4))
    with pytest.raises(RuntimeError, match="episode is over"):
        reach.step(np.zeros(4))


def test_scripted_expert_succeeds_on_held_out_reach(reach):
    expert = envs.ScriptedExpert("reach")
    obs, success = reach.reset(envs.eval_goal_ids()[0]), False
    for _ in range(reach.horizon):
        obs, reward, success = reach.step(expert.act(obs))
        assert 0.0 <= reward <= 10.0
        if success:
            break
    assert success


def test_render_is_the_upright_corner_view_and_envs_do_not_corrupt_each_other():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    a = envs.make_env("reach", render=True, size=64)
    b = envs.make_env("door-open", render=True, size=64)
    a.reset(41), b.reset(42)
    for _ in range(3):                 # interleave two envs' renders in one process
        a.step(np.array([0.5, 0, 0, 0])), b.step(np.array([0, 0.5, 0, 0]))
        fa, fb = a.render(), b.render()
    assert fa.shape == (64, 64, 3) and fa.dtype == np.uint8
    alone = envs.make_env("reach", render=True, size=64)
    alone.reset(41)
    for _ in range(3):
        alone.step(np.array([0.5, 0, 0, 0]))
    np.testing.assert_array_equal(alone.render(), fa)
    # Independent reference: gymnasium's own renderer of the same state, turned by 180 degrees.
    ref = ALL_V3_ENVIRONMENTS["reach-v3"](render_mode="rgb_array", camera_name="corner", width=64, height=64)
    ref.model.vis.quality.offsamples = 0
    ref.set_task(_task_of(a))
    ref.reset()
    import mujoco
    ref.data.qpos[:], ref.data.qvel[:] = a.env.data.qpos, a.env.data.qvel
    ref.data.mocap_pos[:], ref.data.mocap_quat[:] = a.env.data.mocap_pos, a.env.data.mocap_quat
    mujoco.mj_forward(ref.model, ref.data)
    img = ref.render().astype(int)
    turned, mirrored = np.abs(img[::-1, ::-1] - fa).mean(), np.abs(img - fa).mean()
    assert turned < 0.3 * mirrored      # residual: shadows are off in ours only
    ref.close()
    for e in (a, b, alone):
        e.close()
    with pytest.raises(RuntimeError, match="render=False"):
        envs.make_env("reach").render()


def _task_of(env):
    import metaworld
    data = dict(rand_vec=envs.goal_rand_vec(env.task, env.goal_id), env_cls=env._env_cls, partially_observable=False)
    return metaworld.Task(env_name=f"{env.task}-v3", data=pickle.dumps(data))
