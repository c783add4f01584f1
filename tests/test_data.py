"""Tests of romanflow_lite.datasets and romanflow_lite.chunks: HDF5 round trip, robomimic files,
validation, D_H windows.

Every expected value is worked out by hand in the test or by a brute-force loop written here,
independently of the vectorised code in datasets.py and chunks.py.
"""
import hashlib
import json
import re

import h5py
import numpy as np
import pytest
import torch

from romanflow_lite.chunks import ChunkDataset, obs_stats
from romanflow_lite.datasets import (
    DataError, DataWarning, Episode, check_rewards, load_dataset, manifest_path, split_episodes,
    write_dataset,
)
from romanflow_lite.hubl import mc_returns

from conftest import make_episode

# ----------------------------------------------------------------------------- fixtures


def random_episode(rng, T, task="reach", operator="clean", goal_id=0, seed=0, success_at=None):
    """A valid episode in our format, two obs keys; success (and the terminal) at `success_at`."""
    return make_episode(rng, T, task=task, operator=operator, goal_id=goal_id, seed=seed,
                        success_at=success_at, extra_obs=True, random_dense=True)

def mixed_episodes(rng):
    """Six episodes over two tasks and two operators; successes known by construction."""
    spec = [("reach", "clean", 7, 6), ("reach", "gauss", 9, None), ("reach", "gauss", 5, 4),
            ("push", "clean", 8, 7), ("push", "gauss", 6, None), ("push", "gauss", 4, None)]
    return [random_episode(rng, T, task, op, goal_id=i, seed=100 + i, success_at=s)
            for i, (task, op, T, s) in enumerate(spec)]


def write_robomimic(path, lengths=(6, 4, 5), names=("demo_0", "demo_2", "demo_10"), next_obs=True,
                    mask=True, edit=None, seed=0):
    """A file shaped like a real robomimic low-dim file: float64 obs, int64 dones, env_args JSON,
    `states`, no success/dense_rewards, optional next_obs and mask group. `edit(f)` can break it."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 20}})
        data.attrs["total"] = int(sum(lengths))
        for name, T in zip(names, lengths):
            g = data.create_group(name)
            g.attrs["num_samples"] = T
            eef, obj = rng.normal(size=(T + 1, 3)), rng.normal(size=(T + 1, 10))
            g["obs/robot0_eef_pos"], g["obs/object"] = eef[:-1], obj[:-1]
            if next_obs:
                g["next_obs/robot0_eef_pos"], g["next_obs/object"] = eef[1:], obj[1:]
            g["actions"] = rng.uniform(-1, 1, size=(T, 7))
            r = np.zeros(T)
            r[-1] = 1.0
            g["rewards"] = r
            g["dones"] = (r > 0).astype(np.int64)
            g["states"] = rng.normal(size=(T, 32))
        if mask:
            f["mask/train"] = np.array([names[0].encode(), names[2].encode()])
            f["mask/valid"] = np.array([names[1].encode()])
        if edit is not None:
            edit(f)
    return path


# ----------------------------------------------------------------------------- write / load


def test_round_trip_and_manifest(tmp_path):
    rng = np.random.default_rng(0)
    episodes = mixed_episodes(rng)
    path = tmp_path / "mt.hdf5"
    manifest = write_dataset(path, episodes, {"env": "metaworld", "generator_version": "test 1",
                                              "operator_mix": {"clean": 0.1, "gauss": 0.9}}, progress=False)
    ds = load_dataset(path, progress=False)
    assert len(ds.episodes) == 6 and ds.obs_keys == ["state", "extra"] and ds.action_dim == 4
    assert ds.attrs["generator_version"] == "test 1" and ds.attrs["operator_mix"] == {"clean": 0.1, "gauss": 0.9}
    for a, b in zip(episodes, ds.episodes):
        for key in ("actions", "rewards", "dones", "success", "dense_rewards"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
        for key in a.obs:
            np.testing.assert_array_equal(a.obs[key], b.obs[key])
            np.testing.assert_array_equal(a.next_obs[key], b.next_obs[key])
        assert {k: b.attrs[k] for k in a.attrs} == a.attrs
        assert b.dones.dtype == np.uint8 and b.actions.dtype == np.float32
    # the layout a robomimic reader expects
    with h5py.File(path) as f:
        assert f["data"].attrs["total"] == sum(len(e) for e in episodes)
        assert f["data/demo_3"].attrs["num_samples"] == 8 and f["data/demo_3/obs/state"].shape == (8, 5)
    # manifest: recomputed here by plain loops
    assert manifest == json.loads(manifest_path(path).read_text())
    assert manifest["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert manifest["episodes"] == 6 and manifest["steps"] == 39 and manifest["successes"] == 3
    assert manifest["per_task"]["reach"]["successes"] == 2 and manifest["per_task"]["push"]["episodes"] == 3
    assert manifest["per_operator"]["gauss"] == {"episodes": 4, "steps": 24, "successes": 1, "success_rate": 0.25}
    assert manifest["per_task_operator"]["push"]["clean"]["success_rate"] == 1.0
    assert manifest["attrs"]["generator_version"] == "test 1"


def test_write_is_atomic_and_checks_its_input(tmp_path):
    rng = np.random.default_rng(1)
    path = tmp_path / "d.hdf5"
    write_dataset(path, mixed_episodes(rng), {"env": "metaworld"}, progress=False)
    before = path.read_bytes()
    bad = mixed_episodes(rng)
    bad[4].actions[2, 1] = np.nan
    message = "episode 4 (demo_4)/actions: contains NaN (first non-finite value at step 2)"
    with pytest.raises(DataError, match=re.escape(message)):
        write_dataset(path, bad, {"env": "metaworld"}, progress=False)
    assert path.read_bytes() == before  # the old file is untouched and no temporary file is left
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.hdf5", "d.hdf5.manifest.json"]
    no_seed = mixed_episodes(rng)
    del no_seed[1].attrs["seed"]
    with pytest.raises(DataError, match=r"episode 1 \(demo_1\): attrs lack \['seed'\]"):
        write_dataset(path, no_seed, {"env": "metaworld"}, progress=False)
    with pytest.raises(DataError, match="no episodes"):
        write_dataset(path, [], {"env": "metaworld"})


def test_checksum_mismatch_is_reported(tmp_path):
    path = tmp_path / "d.hdf5"
    write_dataset(path, mixed_episodes(np.random.default_rng(2)), {"env": "metaworld"}, progress=False)
    m = json.loads(manifest_path(path).read_text())
    m["sha256"] = "0" * 64
    manifest_path(path).write_text(json.dumps(m))
    with pytest.raises(DataError, match="sha256 differs"):
        load_dataset(path)
    assert len(load_dataset(path, verify_checksum=False, progress=False).episodes) == 6


def test_reads_a_real_robomimic_layout(tmp_path):
    path = write_robomimic(tmp_path / "low_dim.hdf5")
    ds = load_dataset(path, progress=False)
    assert [ep.attrs["demo"] for ep in ds.episodes] == ["demo_0", "demo_2", "demo_10"]  # numeric order
    assert ds.obs_keys == ["object", "robot0_eef_pos"] and ds.action_dim == 7
    ep = ds.episodes[2]
    assert ep.attrs["env"] == "robosuite" and ep.attrs["task"] == "Lift" and ep.attrs["operator"] == "unknown"
    assert ep.attrs["derived"] == ["success", "dense_rewards"]
    assert ep.obs["object"].dtype == np.float32 and ep.dones.dtype == np.uint8
    np.testing.assert_array_equal(ep.success, [0, 0, 0, 0, 1])
    with h5py.File(path) as f:
        np.testing.assert_allclose(ep.next_obs["object"], f["data/demo_10/next_obs/object"][()], rtol=1e-6)
    assert [e.attrs["demo"] for e in ds.filter("train")] == ["demo_0", "demo_10"]
    with pytest.raises(KeyError, match="no mask 'test'"):
        ds.filter("test")
    # without next_obs: obs[t + 1], the last step repeats itself
    no_next = write_robomimic(tmp_path / "no_next.hdf5", next_obs=False, mask=False)
    with pytest.warns(DataWarning, match=re.escape(f"{no_next}: next_obs missing in 3 of 3 demos "
                                                   "(demo_0, demo_2, demo_10); derived")):
        ds2 = load_dataset(no_next, obs_keys=["robot0_eef_pos"], progress=False)
    ep2 = ds2.episodes[0]
    assert list(ep2.obs) == ["robot0_eef_pos"] and "next_obs" in ep2.attrs["derived"]
    np.testing.assert_array_equal(ep2.next_obs["robot0_eef_pos"][:-1], ep2.obs["robot0_eef_pos"][1:])
    np.testing.assert_array_equal(ep2.next_obs["robot0_eef_pos"][-1], ep2.obs["robot0_eef_pos"][-1])
    chunks = ChunkDataset(ds.episodes, 10, ["robot0_eef_pos", "object"], {"Lift": 0})
    assert chunks.obs_dim == 13 and len(chunks) == 15


def _set(key, value):
    def edit(f):
        del f[key]
        f[key] = value
    return edit


def _delete(key):
    def edit(f):
        del f[key]
    return edit


def _poke(key, index, value):
    def edit(f):
        arr = f[key][()]
        arr[index] = value
        del f[key]
        f[key] = arr
    return edit


def _empty_demo_2(f):
    for key in ("obs/object", "obs/robot0_eef_pos", "next_obs/object", "next_obs/robot0_eef_pos",
                "actions", "rewards", "dones"):
        _set(f"data/demo_2/{key}", np.zeros((0,) + f[f"data/demo_2/{key}"].shape[1:]))(f)
    del f["data/demo_2"].attrs["num_samples"]


def _narrow_object_in_demo_2(f):
    for group in ("obs", "next_obs"):
        _set(f"data/demo_2/{group}/object", np.zeros((4, 9)))(f)


# case -> (how to break a good file, the end of the expected message after "<file>: ")
BAD_FILES = {
    "missing actions": (_delete("data/demo_2/actions"), "data/demo_2/actions: missing"),
    "missing obs key": (_delete("data/demo_0/obs/object"), "data/demo_0/obs/object: missing"),
    "missing next_obs key": (_delete("data/demo_10/next_obs/object"), "data/demo_10/next_obs/object: missing"),
    "missing dones": (_delete("data/demo_0/dones"), "data/demo_0/dones: missing"),
    "actions 1-D": (_set("data/demo_2/actions", np.zeros(4)),
                    "data/demo_2/actions: shape (4,), expected (T, action_dim)"),
    "obs too short": (_set("data/demo_0/obs/object", np.zeros((5, 10))),
                      "data/demo_0/obs/object: shape (5, 10), expected (T, k) with T = 6"),
    "rewards 2-D": (_set("data/demo_0/rewards", np.zeros((6, 2))),
                    "data/demo_0/rewards: shape (6, 2), expected (T,)"),
    "next_obs shape": (_set("data/demo_0/next_obs/object", np.zeros((6, 9))),
                       "data/demo_0/next_obs/object: shape (6, 9), expected (6, 10)"),
    "obs width differs": (_narrow_object_in_demo_2, "data/demo_2/obs/object: width 9, but"),
    "actions integer": (_set("data/demo_0/actions", np.zeros((6, 7), np.int32)),
                        "data/demo_0/actions: dtype int32, expected a floating"),
    "obs strings": (_set("data/demo_2/obs/object", np.array([[b"x"] * 10] * 4)), "data/demo_2/obs/object: dtype |S1"),
    "dones not 0/1": (_poke("data/demo_0/dones", 1, 2), "data/demo_0/dones: value 2 is not a 0/1 flag"),
    "obs NaN": (_poke("data/demo_2/obs/robot0_eef_pos", (3, 1), np.nan),
                "data/demo_2/obs/robot0_eef_pos: contains NaN (first non-finite value at step 3)"),
    "next_obs Inf": (_poke("data/demo_10/next_obs/object", (0, 4), np.inf),
                     "data/demo_10/next_obs/object: contains Inf (first non-finite value at step 0)"),
    "rewards Inf": (_poke("data/demo_0/rewards", 2, -np.inf), "data/demo_0/rewards: contains Inf"),
    "action out of range": (_poke("data/demo_10/actions", (2, 3), 1.5),
                            "data/demo_10/actions: |action| reaches 1.5 at step 2, outside [-1, 1]"),
    "empty episode": (_empty_demo_2, "data/demo_2: empty episode (0 steps)"),
    "num_samples disagrees": (lambda f: f["data/demo_0"].attrs.__setitem__("num_samples", 9),
                              "data/demo_0/actions: 6 steps, but attr num_samples says 9"),
    "no demos": (lambda f: [f["data"].__delitem__(k) for k in list(f["data"])], "data has no demo_N groups"),
    "no data group": (_delete("data"), "no 'data' group"),
    "bad demo name": (lambda f: f["data"].move("demo_2", "demo_x"), "data/demo_x: group name is not demo_<integer>"),
    "done on a failed demo": (lambda f: (_set("data/demo_0/rewards", np.zeros(6))(f),
                                         _set("data/demo_0/dones", np.eye(6)[5])(f)),
                              "data/demo_0/dones: done 1 at step 5 of 6, but the episode never succeeds"),
    "done before success": (_poke("data/demo_0/dones", 1, 1),
                            "data/demo_0/dones: done 1 at step 1, before the first success (reward 1) at step 5"),
    "shaped rewards": (_poke("data/demo_10/rewards", 2, 0.25),
                       "data/demo_10/rewards: value 0.25 at step 2 is not a sparse 0/1 reward"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_validation_names_file_demo_and_key(tmp_path, case):
    edit, message = BAD_FILES[case]
    path = write_robomimic(tmp_path / "bad.hdf5", edit=edit)
    with pytest.raises(DataError, match=re.escape(f"{path}: ") + ".*" + re.escape(message)):
        load_dataset(path, progress=False)


def _robomimic_rewards(f):
    """demo_0 (6 steps) in robomimic's convention: success from step 2 on, reward 1 on every
    step after it, done at the end only; demo_2 (4 steps): success at its last step, done 0."""
    _set("data/demo_0/rewards", np.array([0, 0, 1, 1, 0, 1.0]))(f)
    _set("data/demo_0/dones", np.array([0, 0, 0, 0, 0, 1]))(f)
    _set("data/demo_2/dones", np.zeros(4, np.int64))(f)


@pytest.mark.filterwarnings("ignore:.*next_obs missing:romanflow_lite.datasets.DataWarning")
@pytest.mark.parametrize("next_obs", [True, False])
def test_robomimic_reward_convention_is_converted_with_a_record(tmp_path, next_obs):
    path = write_robomimic(tmp_path / "rm.hdf5", edit=_robomimic_rewards, next_obs=next_obs)
    with h5py.File(path) as f:
        raw = {k: f[f"data/demo_0/{k}"][()] for k in ("actions", "obs/object")}
    with pytest.warns(DataWarning, match=re.escape(f"{path}: 2 of 3 demos converted from robomimic's reward "
                                                   "convention") + ".*demo_0, demo_2"):
        ds = load_dataset(path, progress=False)
    ep, ep2, ep10 = ds.episodes
    assert len(ep) == 3 and ep.attrs["converted"] == (
        "reward 1 on 3 steps (the first at step 2 of 6); done 0 at the success step 2: "
        "cut to 3 steps, reward 1 and done 1 at step 2")
    np.testing.assert_array_equal(ep.rewards, [0, 0, 1])
    np.testing.assert_array_equal(ep.dones, [0, 0, 1])
    np.testing.assert_array_equal(ep.success, [0, 0, 1])
    np.testing.assert_allclose(ep.actions, raw["actions"][:3], rtol=1e-6)
    # the cut keeps the real observation after the success step, derived or stored
    np.testing.assert_allclose(ep.next_obs["object"][2], raw["obs/object"][3], rtol=1e-6)
    # robomimic's rewards would give returns above 1 (1 + 0.99 + 0.99^3 from step 2); these cannot
    G = mc_returns(ep.rewards, ep.dones, 0.99)
    np.testing.assert_allclose(G, [0.99 ** 2, 0.99, 1.0], rtol=1e-6)
    assert len(ep2) == 4 and ep2.dones[-1] == 1 and ep2.attrs["converted"].startswith("done 0 at the success step 3")
    assert "converted" not in ep10.attrs
    # the writer takes no such episode: it must come in the contract already
    with pytest.raises(DataError, match=re.escape("x: episode 0/rewards: reward 1 on 2 steps (the first at step 1 of 4)")):
        check_rewards(make_episode(np.random.default_rng(0), 4, rewards=[0, 1, 1, 0], dones=[0, 0, 0, 1]),
                      "x: episode 0")
    with pytest.raises(DataError, match=re.escape("episode 0 (demo_0)/dones: done 1 at step 3 of 4, but the "
                                                 "episode never succeeds")):
        write_dataset(tmp_path / "w.hdf5", [make_episode(np.random.default_rng(0), 4, dones=[0, 0, 0, 1])],
                      {"env": "metaworld"}, progress=False)


def test_next_obs_missing_in_one_demo_is_derived_with_a_warning(tmp_path):
    path = write_robomimic(tmp_path / "part.hdf5", edit=_delete("data/demo_2/next_obs"))
    with pytest.warns(DataWarning, match=re.escape(f"{path}: next_obs missing in 1 of 3 demos (demo_2)")):
        ds = load_dataset(path, progress=False)
    assert ds.episodes[1].attrs["derived"] == ["next_obs", "success", "dense_rewards"]
    assert "next_obs" not in ds.episodes[0].attrs["derived"]


def test_actions_within_tolerance_are_clipped(tmp_path):
    path = write_robomimic(tmp_path / "edge.hdf5", edit=_poke("data/demo_0/actions", (1, 2), 1.0 + 1e-6))
    ep = load_dataset(path, progress=False).episodes[0]
    assert ep.actions[1, 2] == 1.0


def test_truncated_corrupt_and_missing_files(tmp_path):
    good = tmp_path / "good.hdf5"
    write_dataset(good, mixed_episodes(np.random.default_rng(3)), {"env": "metaworld"}, compression=None, progress=False)
    raw = good.read_bytes()
    cut = tmp_path / "cut.hdf5"
    cut.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DataError, match=re.escape(f"{cut}: not a readable HDF5 file, truncated or corrupt")):
        load_dataset(cut)
    junk = tmp_path / "junk.hdf5"
    junk.write_bytes(b"not hdf5 at all" * 100)
    with pytest.raises(DataError, match=re.escape(f"{junk}: not a readable HDF5 file")):
        load_dataset(junk)
    # a cut whose manifest survives is caught by the checksum first
    (tmp_path / "cut.hdf5.manifest.json").write_text(manifest_path(good).read_text())
    with pytest.raises(DataError, match="sha256 differs"):
        load_dataset(cut)
    with pytest.raises(FileNotFoundError, match="nothere.hdf5: dataset file not found"):
        load_dataset(tmp_path / "nothere.hdf5")


def test_corrupt_data_inside_a_readable_file(tmp_path):
    path = tmp_path / "z.hdf5"
    write_dataset(path, mixed_episodes(np.random.default_rng(7)), {"env": "metaworld"}, compression="gzip", progress=False)
    with h5py.File(path) as f:
        chunk = f["data/demo_2/actions"].id.get_chunk_info(0)
    with open(path, "r+b") as fh:  # scribble over the compressed bytes of one dataset
        fh.seek(chunk.byte_offset)
        fh.write(b"\xff" * chunk.size)
    with pytest.raises(DataError, match="sha256 differs"):
        load_dataset(path)
    with pytest.raises(DataError, match=re.escape(f"{path}: data/demo_2/actions: unreadable, HDF5's fletcher32 checksum fails")):
        load_dataset(path, verify_checksum=False, progress=False)


def test_writing_is_deterministic_and_checksums_every_dataset(tmp_path):
    a, b = tmp_path / "a.hdf5", tmp_path / "b.hdf5"
    for path in (a, b):
        write_dataset(path, mixed_episodes(np.random.default_rng(4)), {"env": "metaworld"}, progress=False)
    assert a.read_bytes() == b.read_bytes()
    with h5py.File(a) as f:
        datasets = []
        f.visititems(lambda name, node: datasets.append(node) if isinstance(node, h5py.Dataset) else None)
        assert len(datasets) == 6 * 9 and all(d.fletcher32 for d in datasets)


def test_two_flipped_bytes_are_caught_without_the_manifest(tmp_path):
    path = tmp_path / "f.hdf5"
    write_dataset(path, mixed_episodes(np.random.default_rng(5)), {"env": "metaworld"}, progress=False)
    manifest_path(path).unlink()
    with h5py.File(path) as f:
        chunk = f["data/demo_3/actions"].id.get_chunk_info(0)
    with open(path, "r+b") as fh:  # two bytes of the raw float32 actions (the chunk's last 4 are its checksum)
        fh.seek(chunk.byte_offset + 10)
        two = fh.read(2)
        fh.seek(chunk.byte_offset + 10)
        fh.write(bytes(x ^ 0x5A for x in two))
    with pytest.raises(DataError, match=re.escape(f"{path}: data/demo_3/actions: unreadable, HDF5's fletcher32 "
                                                  "checksum fails: the stored bytes changed after writing")):
        load_dataset(path, progress=False)


# ----------------------------------------------------------------------------- returns


def brute_force_return(r, d, gamma, t):
    """G_t = sum_k gamma^k r_{t+k} prod_{i<k} (1 - d_{t+i}), summed explicitly."""
    total, alive = 0.0, 1.0
    for k in range(len(r) - t):
        total += gamma ** k * alive * r[t + k]
        alive *= 1 - d[t + k]
    return total


def test_mc_returns_by_hand_and_brute_force():
    # hand-worked, gamma 0.5: rewards 0 0 1 0 with done at step 2, then 1 at step 3 (after a terminal)
    np.testing.assert_allclose(mc_returns([0, 0, 1, 1], [0, 0, 1, 0], 0.5), [0.25, 0.5, 1.0, 1.0])
    np.testing.assert_allclose(mc_returns([0, 0, 0, 1], [0, 0, 0, 0], 0.9), [0.729, 0.81, 0.9, 1.0], rtol=1e-6)
    rng = np.random.default_rng(4)
    r, d = rng.normal(size=30), (rng.random(30) < 0.15).astype(np.uint8)
    G = mc_returns(r, d, 0.97)
    np.testing.assert_allclose(G, [brute_force_return(r, d, 0.97, t) for t in range(30)], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="gamma"):
        mc_returns(r, d, 0.0)
    with pytest.raises(ValueError, match="equal 1-D shapes"):
        mc_returns(r, d[:-1], 0.9)


# ----------------------------------------------------------------------------- chunk dataset D_H


def tiny(obs0, actions, rewards, dones, task):
    T = len(rewards)
    obs = (obs0 + np.arange(T + 1, dtype=np.float32))[:, None]
    return Episode(obs={"s": obs[:-1]}, next_obs={"s": obs[1:]}, actions=np.asarray(actions, np.float32),
                   rewards=np.asarray(rewards, np.float32), dones=np.asarray(dones, np.uint8),
                   success=np.asarray(dones, np.uint8), dense_rewards=np.zeros(T, np.float32),
                   attrs={"task": task})


def hand_episodes():
    """A: success ends it at step 3. B: time-limit end after 3 steps. C: a terminal at step 1 with
    steps after it (robomimic files can mark done early), then a time-limit end."""
    a = tiny(0, [[0.1 * t, -0.1 * t] for t in range(4)], [0, 0, 0, 1], [0, 0, 0, 1], "reach")
    b = tiny(100, [[0.5, 0.5]] * 3, [0, 0, 0], [0, 0, 0], "push")
    c = tiny(200, [[0.2 * t, 0.0] for t in range(5)], [0, 1, 0, 0, 0], [0, 1, 0, 0, 0], "reach")
    return [a, b, c]


TASKS = {"reach": 0, "push": 1}


def test_chunks_by_hand():
    cd = ChunkDataset(hand_episodes(), H=3, obs_keys=["s"], task_index=TASKS, gamma=0.5)
    assert len(cd) == 12 and cd.obs_dim == 1 and cd.action_dim == 2  # every step starts a window
    w = cd.window(np.arange(len(cd)))
    # A, t = 2: terminal at position 1, position 2 runs past the end
    np.testing.assert_allclose(w["actions"][2], [[0.2, -0.2], [0.3, -0.3], [0.3, -0.3]])
    np.testing.assert_array_equal(w["rewards"][2], [0, 1, 0])
    np.testing.assert_array_equal(w["dones"][2], [0, 1, 1])
    np.testing.assert_array_equal(w["mask"][2], [1, 1, 0])
    np.testing.assert_array_equal(w["next_obs"][2], [[3], [4], [4]])
    np.testing.assert_allclose(w["returns"][2], [0.5, 1.0, 0.0])
    assert w["obs"][2] == 2 and w["task"][2] == 0 and w["episode"][2] == 0 and w["t"][2] == 2
    # A, t = 3: a single valid step
    np.testing.assert_array_equal(w["mask"][3], [1, 0, 0])
    np.testing.assert_array_equal(w["dones"][3], [1, 1, 1])
    # B, t = 1: time-limit end, no terminal: padding keeps done 0
    np.testing.assert_array_equal(w["mask"][5], [1, 1, 0])
    np.testing.assert_array_equal(w["dones"][5], [0, 0, 0])
    np.testing.assert_array_equal(w["next_obs"][5], [[102], [103], [103]])
    assert w["task"][5] == 1
    # C, t = 0: the terminal at step 1 masks step 2 although the episode goes on
    np.testing.assert_array_equal(w["mask"][7], [1, 1, 0])
    np.testing.assert_array_equal(w["dones"][7], [0, 1, 1])
    np.testing.assert_allclose(w["actions"][7], [[0.0, 0], [0.2, 0], [0.2, 0]])
    np.testing.assert_allclose(w["returns"][7], [0.5, 1.0, 0.0])
    # C, t = 2: starts after the terminal, a full window
    np.testing.assert_array_equal(w["mask"][9], [1, 1, 1])
    np.testing.assert_array_equal(w["next_obs"][9], [[203], [204], [205]])
    # the prefix TD target (eq. prefix_td_target) with a made-up V(c) = c: after the terminal
    # the padded positions keep the terminal's value
    r, d, v = w["rewards"][2], w["dones"][2], w["next_obs"][2, :, 0]
    y = np.cumsum(0.5 ** np.arange(3) * r) + 0.5 ** np.arange(1, 4) * np.cumprod(1 - d) * v
    np.testing.assert_allclose(y, [0.5 * 3, 0.5, 0.5])


def test_chunks_carry_hubl_returns_and_ranks_by_hand():
    cd = ChunkDataset(hand_episodes(), H=3, obs_keys=["s"], task_index=TASKS, gamma=0.5)
    w = cd.window(np.arange(len(cd)))
    # G: A [1/8, 1/4, 1/2, 1], B 0, C [1/2, 1, 0, 0, 0]; scores 15/32, 0, 3/10; ranks 1, 1/3, 2/3
    np.testing.assert_allclose(w["mc_return_next"][0], [0.25, 0.5, 1.0])
    np.testing.assert_allclose(w["mc_return_next"][2], [1.0, 0.0, 0.0])  # after the end, padding: 0
    np.testing.assert_allclose(w["mc_return_next"][7], [1.0, 0.0, 0.0])  # C: padding after the terminal
    np.testing.assert_allclose(w["hubl_rank"][[0, 3, 5, 7]], [[1] * 3, [1] * 3, [1 / 3] * 3, [2 / 3] * 3])


def brute_force_windows(episodes, H, gamma):
    """Every window built with explicit loops, straight from the rules in ChunkDataset's docstring."""
    rows = []
    for n, ep in enumerate(episodes):
        T = len(ep)
        for t in range(T):
            valid = [t + j < T and not any(ep.dones[t:t + j]) for j in range(H)]
            last = t + sum(valid) - 1
            src = [t + j if valid[j] else last for j in range(H)]
            rows.append({
                "obs": ep.obs["s"][t], "actions": ep.actions[src], "next_obs": ep.next_obs["s"][src],
                "rewards": [ep.rewards[s] if v else 0.0 for s, v in zip(src, valid)],
                "dones": ep.dones[src].astype(np.float32), "mask": np.array(valid, np.float32),
                "returns": [brute_force_return(ep.rewards, ep.dones, gamma, s) if v else 0.0
                            for s, v in zip(src, valid)],
                "episode": n, "t": t, "task": TASKS[ep.attrs["task"]]})
    return rows


@pytest.mark.parametrize("H", [1, 2, 3, 7])
def test_chunks_match_brute_force(H):
    rng = np.random.default_rng(H)
    episodes = hand_episodes() + [random_episode(rng, int(T), task="push", success_at=s)
                                  for T, s in [(9, 8), (6, None), (11, 3)]]
    for ep in episodes[3:]:
        ep.obs, ep.next_obs = {"s": ep.obs["state"][:, :1]}, {"s": ep.next_obs["state"][:, :1]}
        ep.actions = ep.actions[:, :2]
    cd = ChunkDataset(episodes, H=H, obs_keys=["s"], task_index=TASKS, gamma=0.9)
    want = brute_force_windows(episodes, H, 0.9)
    got = cd.batch(np.arange(len(cd)))
    assert len(cd) == len(want)
    for key in want[0]:
        expected = np.array([row[key] for row in want])
        np.testing.assert_allclose(got[key].numpy(), expected, rtol=1e-5, atol=1e-6, err_msg=key)
    assert got["obs"].dtype == torch.float32 and got["task"].dtype == torch.int64
    assert got["mask"].shape == (len(cd), H)
    # one window alone (torch Dataset protocol) equals its row of the batch
    one = cd[4]
    for key in one:
        np.testing.assert_allclose(one[key], got[key][4].numpy())


def test_drop_truncated_keeps_windows_cut_by_terminals():
    cd = ChunkDataset(hand_episodes(), H=3, obs_keys=["s"], task_index=TASKS, drop_truncated=True)
    w = cd.window(np.arange(len(cd)))
    kept = list(zip(w["episode"].tolist(), w["t"].tolist()))
    # A keeps all (its end is a terminal); B loses t = 1, 2; C loses t = 3, 4 (time-limit end)
    assert kept == [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0), (2, 0), (2, 1), (2, 2)]


def test_chunk_dataset_errors_and_batching():
    eps = hand_episodes()
    with pytest.raises(KeyError, match="episode 1 .* has task 'push', not in task_index"):
        ChunkDataset(eps, 3, ["s"], {"reach": 0})
    with pytest.raises(KeyError, match=re.escape("obs key(s) ['state'] not found")):
        ChunkDataset(eps, 3, ["state"], TASKS)
    with pytest.raises(ValueError, match="positive integer"):
        ChunkDataset(eps, 0, ["s"], TASKS)
    wide = hand_episodes()
    wide[2].actions = np.zeros((5, 3), np.float32)
    with pytest.raises(ValueError, match="episode 2 .*actions have width 3, episode 0 has 2"):
        ChunkDataset(wide, 3, ["s"], TASKS)
    cd = ChunkDataset(eps, 3, ["s"], TASKS)
    assert cd.sample(256, np.random.default_rng(0))["actions"].shape == (256, 3, 2)
    loader = torch.utils.data.DataLoader(cd, batch_size=4)
    assert next(iter(loader))["next_obs"].shape == (4, 3, 1)


# ----------------------------------------------------------------------------- split and statistics


def test_split_by_episode_per_task():
    rng = np.random.default_rng(5)
    eps = [random_episode(rng, 3, task=f"task{i % 3}", goal_id=i) for i in range(30)]
    eps.append(random_episode(rng, 3, task="lonely"))
    train, val = split_episodes(eps, 0.2, seed=0)
    ids = lambda part: [e.attrs["goal_id"] for e in part]  # noqa: E731
    assert not set(ids(train)) & set(ids(val)) and len(train) + len(val) == 31
    for task in ("task0", "task1", "task2"):
        assert sum(e.attrs["task"] == task for e in val) == 2
    assert all(e.attrs["task"] != "lonely" for e in val)
    assert ids(split_episodes(eps, 0.2, seed=0)[1]) == ids(val)
    assert ids(split_episodes(eps, 0.2, seed=1)[1]) != ids(val)
    assert split_episodes(eps, 0.0)[1] == []
    with pytest.raises(ValueError, match="val_fraction"):
        split_episodes(eps, 1.0)


def test_obs_stats():
    rng = np.random.default_rng(6)
    eps = [random_episode(rng, T) for T in (3, 5)]
    o = obs_stats(eps, ["extra", "state"])
    assert o["mean"].shape == (7,)
    assert o["mean"][0] == pytest.approx(np.mean([r[0] for ep in eps for r in ep.obs["extra"]]), abs=1e-6)
    eps[1].obs["extra"][:] = 3.0
    eps[0].obs["extra"][:] = 3.0
    assert obs_stats(eps, ["extra"])["std"][0] == pytest.approx(1e-6)
