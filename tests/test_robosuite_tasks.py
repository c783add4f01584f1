"""robosuite TaskEnvs and scripted experts: protocol, observation layout, determinism, one episode."""
import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before robosuite imports mujoco)

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from romanflow_lite.sim import robosuite_tasks as rt

TASKS = rt.ROBOSUITE_TASKS


@pytest.fixture(scope="module")
def envs():
    made = {task: rt.make_env(task) for task in TASKS}
    yield made
    for env in made.values():
        env.close()


# -- names and observation layout (no simulator) -------------------------------------------------

def test_short_names_resolve_and_unknown_names_are_refused():
    assert [rt.resolve_task(s) for s in ("lift", "Can", "square")] == TASKS
    assert rt.resolve_task("PickPlaceCan") == "PickPlaceCan"
    with pytest.raises(ValueError, match="unknown robosuite task 'stack'"):
        rt.resolve_task("stack")


@pytest.mark.parametrize("task, dim", [("lift", 19), ("can", 23), ("square", 30)])
def test_split_join_round_trip(task, dim):
    obs = np.random.default_rng(0).normal(size=(6, dim)).astype(np.float32)
    parts = rt.split_obs(task, obs)
    assert list(parts) == list(rt.OBS_KEYS)
    assert [p.shape for p in parts.values()] == [(6, 3), (6, 4), (6, 2), (6, dim - 9)]
    np.testing.assert_array_equal(rt.join_obs(task, parts), obs)
    np.testing.assert_array_equal(parts["robot0_eef_quat"], obs[:, 3:7])  # hand-worked slice
    with pytest.raises(ValueError, match=r"expected \(\.\.\., %d\)" % dim):
        rt.split_obs(task, obs[:, :-1])
    with pytest.raises(KeyError, match="object"):
        rt.join_obs(task, {k: v for k, v in parts.items() if k != "object"})


def test_yaw_geometry_against_direct_rotations():
    for yaw in (-2.5, -0.3, 0.0, 1.2, 3.0):
        R = rt.rot_z(yaw) @ rt.DOWN
        assert rt.gripper_yaw(R) == pytest.approx(yaw)
        np.testing.assert_allclose(rt.rotation_action(yaw, R), 0.0, atol=1e-9)
    # A gripper behind its target yaw is turned counter-clockwise about world +z, and only about z.
    a = rt.rotation_action(0.1, rt.rot_z(0.0) @ rt.DOWN)
    assert a[2] == pytest.approx(2 * 0.1 / 0.5) and np.allclose(a[:2], 0.0)
    assert rt.wrap(np.pi / 2 + 0.1, np.pi / 2) == pytest.approx(0.1)
    assert rt.wrap(-np.pi + 0.2) == pytest.approx(-np.pi + 0.2)


def test_expert_params_are_validated_and_presets_resolve():
    with pytest.raises(ValueError, match="speed"):
        rt.ExpertParams(speed=0.0)
    with pytest.raises(ValueError, match="unknown operator 'expert'"):
        rt.scripted_expert("lift", "expert")
    ex = rt.scripted_expert("can", "okay", noise=0.2)
    assert isinstance(ex, rt.CanExpert) and ex.params.noise == 0.2
    assert ex.params.speed == rt.EXPERT_PRESETS["okay"].speed


# -- the simulator --------------------------------------------------------------------------------

@pytest.mark.parametrize("task", TASKS)
def test_env_protocol_and_obs_dict_match_robosuite(envs, task):
    env = envs[task]
    assert (env.task, env.action_dim, env.horizon) == (task, 7, 500)
    obs = env.reset(0)
    assert obs.shape == (env.obs_dim,) and obs.dtype == np.float32
    assert env.object_layout_matches()
    obs2, reward, success = env.step(np.zeros(7))
    assert obs2.shape == obs.shape and obs2.dtype == np.float32
    assert isinstance(reward, float) and isinstance(success, bool) and not success
    parts = env.obs_dict(obs2)
    raw = env._env._get_observations()  # robosuite's own dict, independent of our flattening
    for key in rt.OBS_KEYS[:3]:
        np.testing.assert_allclose(parts[key], raw[key], rtol=1e-6, atol=1e-6)
    named = np.concatenate([raw[name] for name, _ in rt.OBJECT_LAYOUT[task]])
    np.testing.assert_allclose(parts["object"][:len(named)], named, rtol=1e-6, atol=1e-6)
    # the same numbers as robosuite's object-state, only in RoboMimic's order
    np.testing.assert_allclose(np.sort(parts["object"][:len(named)]), np.sort(raw["object-state"]), atol=1e-6)
    extra = sum(w for _, w in rt.GRASP_LAYOUT.get(task, ()))
    assert len(parts["object"]) == len(named) + extra
    np.testing.assert_array_equal(rt.join_obs(task, parts), obs2)


@pytest.mark.parametrize("task", ["PickPlaceCan", "NutAssemblySquare"])
def test_first_frame_relative_pose_is_filled(envs, task):
    """robosuite returns <obj>_to_robot0_eef_pos as zeros on reset; ours is the real relative pose."""
    env = envs[task]
    obs = env.reset(1)
    parts = env.obs_dict(obs)
    obj = dict(zip([n for n, _ in rt.OBJECT_LAYOUT[task]],
                   np.split(parts["object"], np.cumsum([w for _, w in rt.OBJECT_LAYOUT[task]])[:-1])))
    name = rt.OBJECT_NAME[task]
    R_eef = Rotation.from_quat(parts["robot0_eef_quat"]).as_matrix()
    expected = R_eef.T @ (obj[f"{name}_pos"] - parts["robot0_eef_pos"])  # object in the eef frame
    np.testing.assert_allclose(obj[f"{name}_to_robot0_eef_pos"], expected, atol=1e-4)
    assert np.linalg.norm(expected) > 0.05


def test_square_grasp_geometry_matches_the_simulated_handle_site(envs):
    """The derived eef -> handle vector against MuJoCo's own handle_site position, and the doubled
    yaws against the experts' yaw functions, along a few random steps of two placements."""
    env = envs["NutAssemblySquare"]
    sim = env._env.sim
    site = sim.model.site_name2id("SquareNut_handle_site")
    body = sim.model.body_name2id("SquareNut_main")
    rng = np.random.default_rng(3)
    for goal_id in (2, 5):
        obs = env.reset(goal_id)
        parts = env.obs_dict(obs)
        np.testing.assert_allclose(parts["robot0_eef_pos"] + parts["object"][-7:-4], sim.data.site_xpos[site], atol=1e-5)
        for _ in range(3):
            parts = env.obs_dict(obs)
            grasp = parts["object"][-7:]
            # after a step robosuite's observation lags the sim by a substep (the nut settles by
            # about 1 mm), so compare the handle's offset from the nut, not its world position
            offset = parts["robot0_eef_pos"] + grasp[:3] - parts["object"][:3]
            np.testing.assert_allclose(offset, sim.data.site_xpos[site] - sim.data.body_xpos[body], atol=1e-4)
            nut_yaw = rt.object_yaw(rt.quat_to_matrix(parts["object"][3:7]))
            eef_yaw = rt.gripper_yaw(rt.quat_to_matrix(parts["robot0_eef_quat"]))
            np.testing.assert_allclose(grasp[3:], [np.cos(2 * nut_yaw), np.sin(2 * nut_yaw),
                                                   np.cos(2 * eef_yaw), np.sin(2 * eef_yaw)], atol=1e-5)
            obs, _, _ = env.step(rng.uniform(-1, 1, 7))
    # batched and single calls agree, and a pi turn of the gripper leaves its features unchanged
    q = Rotation.from_matrix(rt.rot_z(0.4) @ rt.DOWN).as_quat()
    q_turned = Rotation.from_matrix(rt.rot_z(0.4 + np.pi) @ rt.DOWN).as_quat()
    one = rt.square_grasp_geometry(np.zeros(3), q, np.ones(3), [0, 0, 0, 1])
    both = rt.square_grasp_geometry(np.zeros((2, 3)), np.stack([q, q_turned]), np.ones((2, 3)), np.tile([0, 0, 0, 1], (2, 1)))
    assert one.shape == (7,) and both.shape == (2, 7)
    np.testing.assert_allclose(both[0], one, atol=1e-6)
    np.testing.assert_allclose(both[1], one, atol=1e-6)
    np.testing.assert_allclose(one[:3], [1.054, 1.0, 1.0], atol=1e-6)   # handle 5.4 cm along the nut's x


@pytest.mark.parametrize("task", TASKS)
def test_reset_is_deterministic_per_goal_id(envs, task):
    env = envs[task]
    first = env.reset(7)
    other = env.reset(8)
    for _ in range(3):
        env.step(np.random.default_rng(0).uniform(-1, 1, 7))
    again = env.reset(7)
    np.testing.assert_array_equal(first, again)
    obj_first, obj_other = env.obs_dict(first)["object"], env.obs_dict(other)["object"]
    assert np.abs(obj_first - obj_other).max() > 1e-3  # another placement


def test_scene_constants_used_by_the_experts(envs):
    np.testing.assert_allclose(envs["NutAssemblySquare"].place_target, rt.PEG_XY, atol=1e-6)
    env = envs["PickPlaceCan"]._env   # the can's target quadrant, as robosuite's not_in_bin reads it
    low = np.array(env.bin2_pos[:2], dtype=float)
    if env.object_id in (0, 2):
        low[0] -= env.bin_size[0] / 2
    if env.object_id < 2:
        low[1] -= env.bin_size[1] / 2
    high = low + np.array(env.bin_size[:2]) / 2
    assert np.all(low + 0.03 < rt.CAN_BIN_XY) and np.all(rt.CAN_BIN_XY < high - 0.03)


def test_bad_actions_and_calls_raise_clear_errors(envs):
    env = envs["Lift"]
    env.reset(0)
    with pytest.raises(ValueError, match=r"Lift: action has shape \(4,\)"):
        env.step(np.zeros(4))
    with pytest.raises(ValueError, match="NaN or Inf"):
        env.step(np.full(7, np.nan))
    with pytest.raises(ValueError, match="goal_id"):
        env.reset(-1)
    with pytest.raises(RuntimeError, match="render=False"):
        env.render()
    env.t = env.horizon - 1  # jump to the last step instead of playing 499 steps
    env.step(np.zeros(7))
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step(np.zeros(7))
    with pytest.raises(ValueError, match="is for Lift"):
        rt.scripted_expert("lift").act(envs["PickPlaceCan"])


def test_scripted_lift_episode_succeeds_and_reads_obs_like_env(envs):
    env = envs["Lift"]
    obs = env.reset(3)
    from_env, from_obs = rt.scripted_expert("lift"), rt.scripted_expert("lift")
    rewards = []
    for t in range(120):
        action = from_env.act(env)
        np.testing.assert_array_equal(action, from_obs.act(obs))  # the expert needs only the obs
        assert action.shape == (7,) and action.dtype == np.float32 and np.all(np.abs(action) <= 1)
        obs, reward, success = env.step(action)
        rewards.append(reward)
        if success:
            break
    assert success, f"Lift not solved in 120 steps; phases {from_env.history}"
    assert 30 <= t + 1 <= 90 and from_env.attempts == 1
    cube_z = env.obs_dict(obs)["object"][2]
    assert cube_z > 0.84  # success means the cube is 4 cm above the table top (z 0.8)
    assert rewards[-1] > rewards[0]  # the dense reward grows from reach to grasp to lift


def test_hesitating_operator_holds_still():
    obs = np.zeros(19, dtype=np.float32)
    obs[3:7] = Rotation.from_matrix(rt.DOWN).as_quat()
    obs[:3] = [-0.1, 0.0, 1.0]
    obs[9:12] = [0.0, 0.0, 0.82]
    obs[12:16] = [0, 0, 0, 1]
    ex = rt.scripted_expert("lift", pause_prob=1.0, pause_steps=(3, 3))
    ex._enter("descend", ex._state(obs))  # a phase change triggers a 3-step pause
    actions = [ex.act(obs) for _ in range(4)]
    assert all(np.all(a[:6] == 0) for a in actions[:3])
    assert actions[3][0] > 0  # then it moves toward the cube (+x)


def test_rollout_stops_at_first_success(envs):
    result = rt.rollout(envs["Lift"], rt.scripted_expert("lift"), goal_id=4, seed=4)
    assert result["success"] and result["attempts"] == 1
    assert envs["Lift"].t == result["steps"] < 90  # the env was not stepped past the success


def test_same_goal_id_gives_same_start_in_a_fresh_env(envs):
    """Worker processes each build their own env: a goal_id must not depend on the env's past."""
    used = envs["NutAssemblySquare"]
    used.reset(2)
    for _ in range(5):
        used.step(np.ones(7))
    expected = used.reset(11)
    fresh = rt.make_env("square")
    np.testing.assert_array_equal(fresh.reset(11), expected)
    fresh.close()


@pytest.mark.sim
def test_two_fresh_envs_play_the_same_episode():
    """The model is drawn once per env (Lift's cube size, from env.rng): seeded at make, a new
    env (a new worker process) replays the same episode, so generated data is reproducible."""
    runs = []
    for _ in range(2):
        env, expert = rt.make_env("lift"), rt.scripted_expert("lift")
        expert.reset(0)
        obs = [env.reset(10_000)]
        for _ in range(15):
            obs.append(env.step(expert.act(env))[0])
        runs.append(np.stack(obs))
        env.close()
    np.testing.assert_array_equal(runs[0], runs[1])
