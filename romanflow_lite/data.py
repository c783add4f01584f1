"""Offline datasets: robomimic-layout HDF5 files, validation on load, and the chunk dataset D_H.

File layout (the robomimic low-dim layout, plus two optional per-step datasets)::

    data                      attrs: env, generator_version, format_version, obs_keys (JSON list),
                                     total (steps), env_args (JSON, robomimic), any caller attrs
    data/demo_N               attrs: task, operator, goal_id, seed, num_samples, ...
    data/demo_N/obs/<key>     (T, k) float32      observation before each action
    data/demo_N/next_obs/<key>(T, k) float32      observation after each action
    data/demo_N/actions       (T, d) float32 in [-1, 1]
    data/demo_N/rewards       (T,)  float32       sparse RL reward: 1 at the first success step
    data/demo_N/dones         (T,)  uint8         1 at the first success step (the episode ends there)
    data/demo_N/success       (T,)  uint8         env success flag after the action   (ours only)
    data/demo_N/dense_rewards (T,)  float32       the env's dense reward, analysis only (ours only)
    mask/<name>               demo names (bytes), optional (robomimic train/valid filter keys)

Every dataset is written chunked with HDF5's fletcher32 filter (a checksum per chunk), so a
file damaged after writing is caught on read even without its manifest (which holds the whole
file's sha256). Writing is deterministic: the same episodes give the same bytes.

The reward contract: rewards are 0/1, with at most one 1, at the last step, where done is 1 too;
every other done is 0. A time-limit end is not a terminal (done 0 at the last step): the value
after it is unknown, not zero. `write_dataset` refuses episodes that break the contract. On load:

- a demo in robomimic's convention (reward 1 on every step after success, done only at the end)
  is converted: cut after its first success step, which gets reward 1 and done 1; the episode
  keeps its success; `episode.attrs["converted"]` says what changed and a warning counts them;
- done 1 in a demo that never succeeds, done 1 before the first success, or rewards other than
  0/1 are DataErrors (a terminal on failure would teach the critic that failing is worth 0);
- a real robomimic file has no success/dense_rewards and may lack next_obs; the loader then
  derives them (success = reward > 0, dense = reward, next_obs[t] = obs[t+1], the last step
  repeating obs[T-1]) and lists what it derived in `episode.attrs["derived"]`; derived next_obs
  is also named in a warning (its last step is a stand-in).

Warnings are `DataWarning`s. The chunk dataset (paper eq. 1) turns episodes into overlapping
windows of H steps; see `ChunkDataset` for the padding and masking rules.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import torch
from tqdm.auto import tqdm

from . import __version__
from .tools.files import read_json, sha256_file, write_bytes, write_json

FORMAT_VERSION = 1
ACTION_TOL = 1e-4  # actions may exceed [-1, 1] by float rounding only; they are clipped after
REQUIRED_ATTRS = ("task", "operator", "goal_id", "seed")  # per episode, on write
_FLOAT_KEYS = ("actions", "rewards", "dense_rewards")
_FLAG_KEYS = ("dones", "success")


class DataError(ValueError):
    """A file or episode that breaks the data contract; the message names file, demo and key."""


class DataWarning(UserWarning):
    """A file that loads, but only after a conversion or a derivation the caller should know of."""


@dataclass
class Episode:
    """One trajectory. T steps; step t is (obs[t], actions[t]) -> (next_obs[t], rewards[t], ...)."""

    obs: dict[str, np.ndarray]       # each (T, k) float32
    next_obs: dict[str, np.ndarray]  # same keys, observation after each action
    actions: np.ndarray              # (T, d) float32 in [-1, 1]
    rewards: np.ndarray              # (T,) float32 sparse RL reward
    dones: np.ndarray                # (T,) uint8 terminal flags (time-limit end is 0)
    success: np.ndarray              # (T,) uint8 env success flag after the action
    dense_rewards: np.ndarray        # (T,) float32 env dense reward (analysis only)
    attrs: dict = field(default_factory=dict)  # env, task, operator, goal_id, seed, ...

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def succeeded(self) -> bool:
        """Success at any step, the benchmark's success criterion."""
        return bool(np.any(self.success))


# ----------------------------------------------------------------------------- validation


def check_episode(ep: Episode, where: str, action_tol: float = ACTION_TOL) -> Episode:
    """Validate one episode and return it with canonical dtypes (float32 / uint8, clipped actions).

    `where` prefixes every error, e.g. "data/x.hdf5: data/demo_3", so the message names the
    file, demo and key at fault.
    """
    actions = _as_float(ep.actions, f"{where}/actions")
    if actions.ndim != 2:
        raise DataError(f"{where}/actions: shape {actions.shape}, expected (T, action_dim)")
    T = len(actions)
    if T == 0:
        raise DataError(f"{where}: empty episode (0 steps)")
    if not ep.obs:
        raise DataError(f"{where}/obs: no observation keys")
    obs, next_obs = {}, {}
    for key, arr in ep.obs.items():
        obs[key] = _check_steps(_as_float(arr, f"{where}/obs/{key}"), T, f"{where}/obs/{key}", 2)
        if key not in ep.next_obs:
            raise DataError(f"{where}/next_obs/{key}: missing (obs has it)")
        nxt = _as_float(ep.next_obs[key], f"{where}/next_obs/{key}")
        if nxt.shape != obs[key].shape:
            raise DataError(f"{where}/next_obs/{key}: shape {nxt.shape}, expected {obs[key].shape} like obs/{key}")
        next_obs[key] = nxt
    extra = sorted(set(ep.next_obs) - set(ep.obs))
    if extra:
        raise DataError(f"{where}/next_obs/{extra[0]}: key not in obs")
    out = {"actions": actions}
    for key in ("rewards", "dense_rewards"):
        out[key] = _check_steps(_as_float(getattr(ep, key), f"{where}/{key}"), T, f"{where}/{key}", 1)
    for key in _FLAG_KEYS:
        out[key] = _check_steps(_as_flag(getattr(ep, key), f"{where}/{key}"), T, f"{where}/{key}", 1)
    for name, arr in [*((f"obs/{k}", v) for k, v in obs.items()),
                      *((f"next_obs/{k}", v) for k, v in next_obs.items()),
                      *((k, out[k]) for k in _FLOAT_KEYS)]:
        _check_finite(arr, f"{where}/{name}")
    worst = float(np.abs(actions).max())
    if worst > 1.0 + action_tol:
        t = int(np.argmax(np.abs(actions).max(axis=1)))
        raise DataError(f"{where}/actions: |action| reaches {worst:.4g} at step {t}, outside [-1, 1]")
    out["actions"] = np.clip(actions, -1.0, 1.0)
    return Episode(obs=obs, next_obs=next_obs, attrs=dict(ep.attrs), **out)


def check_rewards(ep: Episode, where: str, convert: bool = False) -> Episode:
    """Check the reward contract of a validated episode (see the module docstring).

    rewards 0/1 with at most one 1, at the last step, where done is 1; every other done 0.
    With `convert`, an episode in robomimic's convention (reward 1 on every step after success,
    done at the end or nowhere) is cut after its first success step, which gets reward 1 and
    done 1, and `attrs["converted"]` says what changed. Anything else is a DataError.
    """
    r, d, T = ep.rewards, ep.dones, len(ep)
    not_sparse = (r != 0) & (r != 1)
    if not_sparse.any():
        t = int(np.argmax(not_sparse))
        raise DataError(f"{where}/rewards: value {r[t]:.4g} at step {t} is not a sparse 0/1 reward; the RL "
                        "reward here is 1 at the first success (robomimic: make the file with sparse "
                        "rewards, reward_shaping=False)")
    if not r.any():
        if d.any():
            # a terminal on failure would teach the critic that failing is worth 0; here an
            # episode without success ends only at the time limit, whose value is unknown
            t = int(np.argmax(d))
            raise DataError(f"{where}/dones: done 1 at step {t} of {T}, but the episode never succeeds "
                            "(rewards all 0); a time-limit end must have done 0: set dones to 0 there")
        return ep
    first = int(np.argmax(r))
    if d[:first].any():
        raise DataError(f"{where}/dones: done 1 at step {int(np.argmax(d[:first]))}, before the first "
                        f"success (reward 1) at step {first}")
    if first == T - 1 and d[first] == 1:
        return ep  # the contract (the only 1 is at the last step)
    what = []
    if r.sum() > 1:
        what.append(f"reward 1 on {int(r.sum())} steps (the first at step {first} of {T})")
    elif first < T - 1:
        what.append(f"reward 1 at step {first}, but the episode runs to step {T - 1}")
    if d[first] == 0:
        what.append(f"done 0 at the success step {first}")
    what = "; ".join(what)
    if not convert:
        raise DataError(f"{where}/rewards: {what}; expected reward 1 and done 1 at the first success "
                        "step, where the episode ends")
    keep = slice(0, first + 1)
    sparse = np.zeros(first + 1, np.float32)
    sparse[first] = 1.0
    attrs = {**ep.attrs, "converted": f"{what}: cut to {first + 1} steps, reward 1 and done 1 at step {first}"}
    return Episode(obs={k: v[keep] for k, v in ep.obs.items()},
                   next_obs={k: v[keep] for k, v in ep.next_obs.items()},
                   actions=ep.actions[keep], rewards=sparse, dones=sparse.astype(np.uint8),
                   success=ep.success[keep], dense_rewards=ep.dense_rewards[keep], attrs=attrs)


def _as_float(arr, where: str) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.dtype.kind != "f":
        raise DataError(f"{where}: dtype {arr.dtype}, expected a floating-point array")
    return arr.astype(np.float32, copy=False)


def _as_flag(arr, where: str) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.dtype.kind not in "biuf":
        raise DataError(f"{where}: dtype {arr.dtype}, expected 0/1 flags (bool, int or float)")
    is_flag = (arr == 0) | (arr == 1)
    if not is_flag.all():
        bad = arr[~is_flag].flat[0]
        raise DataError(f"{where}: value {bad!r} is not a 0/1 flag")
    return arr.astype(np.uint8)


def _check_steps(arr: np.ndarray, T: int, where: str, ndim: int) -> np.ndarray:
    want = "(T,)" if ndim == 1 else "(T, k)"
    if arr.ndim != ndim or len(arr) != T:
        raise DataError(f"{where}: shape {arr.shape}, expected {want} with T = {T} (the length of actions)")
    return arr


def _check_finite(arr: np.ndarray, where: str) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        first = tuple(np.argwhere(bad)[0])
        kind = "NaN" if np.isnan(arr[first]) else "Inf"
        t = int(first[0])
        raise DataError(f"{where}: contains {kind} (first non-finite value at step {t})")


def _check_same_layout(episodes: list[Episode], names: list[str]) -> None:
    """All episodes of a file share obs keys, obs widths and the action width."""
    ref = episodes[0]
    for ep, name in zip(episodes[1:], names[1:]):
        if list(ep.obs) != list(ref.obs):
            raise DataError(f"{name}/obs: keys {list(ep.obs)} differ from {names[0]}'s {list(ref.obs)}")
        for key in ref.obs:
            if ep.obs[key].shape[1] != ref.obs[key].shape[1]:
                raise DataError(f"{name}/obs/{key}: width {ep.obs[key].shape[1]}, "
                                f"but {names[0]} has {ref.obs[key].shape[1]}")
        if ep.actions.shape[1] != ref.actions.shape[1]:
            raise DataError(f"{name}/actions: width {ep.actions.shape[1]}, but {names[0]} has {ref.actions.shape[1]}")


# ----------------------------------------------------------------------------- writing


def manifest_path(path: str | os.PathLike) -> Path:
    """The JSON manifest written beside a dataset: `<path>.manifest.json`."""
    return Path(f"{path}.manifest.json")


def write_dataset(path: str | os.PathLike, episodes: list[Episode], attrs: dict,
                  compression: str | None = None, progress: bool = True) -> dict:
    """Validate and write `episodes` atomically in the robomimic layout; return the manifest.

    `attrs` become attributes of the `data` group (dicts and lists of strings as JSON text);
    `env` is required there or in every episode's attrs. Episodes must follow the reward
    contract (`check_rewards`). Every dataset carries a fletcher32 checksum per chunk. The
    manifest (counts, success per task and per operator, sha256 of the file) goes to
    `<path>.manifest.json`.
    """
    path = Path(path)
    if not episodes:
        raise DataError(f"{path}: no episodes to write")
    names = [f"{path}: episode {i} (demo_{i})" for i in range(len(episodes))]
    episodes = [check_rewards(check_episode(ep, name), name) for ep, name in zip(episodes, names)]
    _check_same_layout(episodes, names)
    for ep, name in zip(episodes, names):
        missing = [k for k in REQUIRED_ATTRS if k not in ep.attrs]
        if missing:
            raise DataError(f"{name}: attrs lack {missing} (required: {list(REQUIRED_ATTRS)})")
    file_attrs = {"generator_version": f"romanflow_lite {__version__}", **attrs}
    envs = {ep.attrs.get("env", file_attrs.get("env")) for ep in episodes}
    if None in envs or len(envs) != 1:
        raise DataError(f"{path}: attrs 'env' must be given once for the file; episodes have {sorted(map(str, envs))}")
    file_attrs["env"] = envs.pop()
    file_attrs.update(format_version=FORMAT_VERSION, obs_keys=list(episodes[0].obs),
                      total=int(sum(len(ep) for ep in episodes)))

    # Built in memory, then written with one plain write: on a full disk h5py's own writer
    # raises ENOSPC and then crashes the process when the file is closed; write_bytes raises
    # an OSError(ENOSPC) naming the file and removes its temporary.
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        data = f.create_group("data")
        _write_attrs(data.attrs, file_attrs, f"{path}: data")
        for i, ep in enumerate(tqdm(episodes, desc=f"write {path.name}", disable=not progress, leave=False)):
            demo = data.create_group(f"demo_{i}")
            _write_attrs(demo.attrs, {**ep.attrs, "num_samples": len(ep)}, f"{path}: data/demo_{i}")
            # fletcher32: a checksum per chunk, so damage is caught on read even when the
            # manifest (and its sha256) did not travel with the file
            arrays = {**{f"obs/{k}": v for k, v in ep.obs.items()},
                      **{f"next_obs/{k}": v for k, v in ep.next_obs.items()},
                      **{k: getattr(ep, k) for k in ("actions", "rewards", "dones", "success", "dense_rewards")}}
            for key, arr in arrays.items():
                demo.create_dataset(key, data=arr, compression=compression, fletcher32=True)
    image = buf.getbuffer()
    write_bytes(path, image)
    digest, size = hashlib.sha256(image).hexdigest(), len(image)
    manifest = {"file": path.name, "sha256": digest, "bytes": size, **summarize(episodes),
                "attrs": {k: v for k, v in file_attrs.items() if k != "obs_keys"}}
    write_json(manifest_path(path), manifest)
    return manifest


def summarize(episodes: list[Episode]) -> dict:
    """Counts and success (at any step) overall, per task, per operator and per task x operator."""
    def cell(eps):
        n, s = len(eps), sum(ep.succeeded for ep in eps)
        return {"episodes": n, "steps": int(sum(len(ep) for ep in eps)), "successes": int(s),
                "success_rate": s / n if n else float("nan")}

    def group(eps, key):
        out: dict[str, list] = {}
        for ep in eps:
            out.setdefault(str(ep.attrs.get(key, "unknown")), []).append(ep)
        return dict(sorted(out.items()))

    by_task = group(episodes, "task")
    first = episodes[0]
    return {
        **cell(episodes),
        "obs_keys": {k: int(v.shape[1]) for k, v in first.obs.items()},
        "action_dim": int(first.actions.shape[1]),
        "per_task": {t: cell(eps) for t, eps in by_task.items()},
        "per_operator": {o: cell(eps) for o, eps in group(episodes, "operator").items()},
        "per_task_operator": {t: {o: cell(e) for o, e in group(eps, "operator").items()}
                              for t, eps in by_task.items()},
    }


def _write_attrs(target, values: dict, where: str) -> None:
    for key, value in values.items():
        if isinstance(value, (dict, list, tuple)) and not _is_numeric_list(value):
            value = json.dumps(value, default=lambda x: x.tolist() if hasattr(x, "tolist") else str(x))
        elif value is None:
            raise DataError(f"{where}: attrs[{key!r}] is None; HDF5 attributes need a value")
        target[key] = value


def _is_numeric_list(value) -> bool:
    return isinstance(value, (list, tuple)) and len(value) > 0 and all(
        isinstance(v, (int, float, np.number)) and not isinstance(v, bool) for v in value)


# ----------------------------------------------------------------------------- loading


@dataclass
class Dataset:
    """A loaded, validated file: episodes in demo order, file attrs, robomimic filter masks."""

    path: Path
    attrs: dict
    episodes: list[Episode]
    masks: dict[str, list[str]] = field(default_factory=dict)  # mask name -> demo names

    @property
    def obs_keys(self) -> list[str]:
        return list(self.episodes[0].obs)

    @property
    def action_dim(self) -> int:
        return int(self.episodes[0].actions.shape[1])

    @property
    def num_steps(self) -> int:
        return int(sum(len(ep) for ep in self.episodes))

    @property
    def tasks(self) -> list[str]:
        return sorted({str(ep.attrs["task"]) for ep in self.episodes})

    def filter(self, mask: str) -> list[Episode]:
        """The episodes listed under `mask/<name>` (robomimic filter keys such as "train")."""
        if mask not in self.masks:
            raise KeyError(f"{self.path}: no mask {mask!r}; masks are {sorted(self.masks)}")
        keep = set(self.masks[mask])
        return [ep for ep in self.episodes if ep.attrs["demo"] in keep]


def load_dataset(path: str | os.PathLike, obs_keys: list[str] | None = None,
                 verify_checksum: bool = True, action_tol: float = ACTION_TOL,
                 progress: bool = True) -> Dataset:
    """Read and validate a robomimic-layout HDF5 file (ours, or a real robomimic low-dim file).

    `obs_keys` picks observation keys (default: the file's `obs_keys` attr, else every obs key
    found in any demo, sorted; pass it for files that also hold image keys). With `verify_checksum`,
    a manifest beside the file must match its sha256; HDF5 checks each chunk's fletcher32 checksum
    (where the file has them) on every read regardless. Demos in robomimic's reward convention are
    converted (`check_rewards`), with a DataWarning. Every problem raises DataError naming the
    file, demo and key.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: dataset file not found")
    if verify_checksum and manifest_path(path).exists():
        expected = read_json(manifest_path(path)).get("sha256")
        if expected is not None and expected != sha256_file(path):
            raise DataError(f"{path}: sha256 differs from {manifest_path(path).name}; "
                            "the file changed or was cut short after its manifest was written")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DataError(f"{path}: not a readable HDF5 file, truncated or corrupt ({e})") from None
    with f:
        if "data" not in f or not isinstance(f["data"], h5py.Group):
            raise DataError(f"{path}: no 'data' group, not a robomimic-layout file")
        data = f["data"]
        file_attrs = _read_attrs(data.attrs)
        demos = sorted((k for k in data if k.startswith("demo_")), key=lambda k: _demo_number(path, k))
        if not demos:
            raise DataError(f"{path}: data has no demo_N groups")
        if obs_keys is None:
            obs_keys = file_attrs.get("obs_keys") or _all_obs_keys(data, demos)
        defaults = _episode_defaults(file_attrs)
        episodes = [_read_demo(path, data, name, list(obs_keys), defaults, action_tol)
                    for name in tqdm(demos, desc=f"load {path.name}", disable=not progress, leave=False)]
        masks = {}
        if "mask" in f:
            for name, ds in f["mask"].items():
                masks[name] = [m.decode() if isinstance(m, bytes) else str(m) for m in np.asarray(ds[()]).ravel()]
    _check_same_layout(episodes, [f"{path}: data/{d}" for d in demos])
    _warn_about(path, episodes)
    return Dataset(path=path, attrs=file_attrs, episodes=episodes, masks=masks)


def _warn_about(path: Path, episodes: list[Episode]) -> None:
    """One summary warning per kind of change the loader made: conversions, derived next_obs."""
    def listing(names):
        return ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")

    n = len(episodes)
    converted = [ep.attrs["demo"] for ep in episodes if "converted" in ep.attrs]
    if converted:
        warnings.warn(f"{path}: {len(converted)} of {n} demos converted from robomimic's reward convention "
                      f"(reward 1 on every step after success) to reward 1 and done 1 at the first success, "
                      f"cut there ({listing(converted)}); see episode.attrs['converted']", DataWarning, stacklevel=3)
    derived = [ep.attrs["demo"] for ep in episodes if "next_obs" in ep.attrs.get("derived", ())]
    if derived:
        warnings.warn(f"{path}: next_obs missing in {len(derived)} of {n} demos ({listing(derived)}); derived as "
                      "next_obs[t] = obs[t + 1], the last step repeating obs[T - 1] (a stand-in where an "
                      "episode ends at the time limit)", DataWarning, stacklevel=3)


def _demo_number(path: Path, name: str) -> int:
    try:
        return int(name[len("demo_"):])
    except ValueError:
        raise DataError(f"{path}: data/{name}: group name is not demo_<integer>") from None


def _all_obs_keys(data, demos: list[str]) -> list[str]:
    """Every obs key any demo has, sorted: a demo lacking one then fails, naming it."""
    keys = set()
    for demo in demos:
        if isinstance(data[demo], h5py.Group) and isinstance(data[demo].get("obs"), h5py.Group):
            keys.update(data[demo]["obs"].keys())
    return sorted(keys)


def _episode_defaults(file_attrs: dict) -> dict:
    """Per-episode attrs a real robomimic file lacks: task from env_args, env from its type."""
    env_args = file_attrs.get("env_args") if isinstance(file_attrs.get("env_args"), dict) else {}
    env = file_attrs.get("env") or ("robosuite" if env_args.get("type") == 1 else "robomimic")
    return {"env": env, "task": env_args.get("env_name", "unknown"), "operator": "unknown",
            "goal_id": -1, "seed": -1}


def _read_demo(path: Path, data, name: str, obs_keys: list[str], defaults: dict,
               action_tol: float) -> Episode:
    where = f"{path}: data/{name}"
    group = data[name]
    if not isinstance(group, h5py.Group):
        raise DataError(f"{where}: is a dataset, expected a demo group")

    def read(key: str, required: bool = True):
        node = group.get(key)
        if node is None:
            if required:
                raise DataError(f"{where}/{key}: missing")
            return None
        if not isinstance(node, h5py.Dataset):
            raise DataError(f"{where}/{key}: is a group, expected a dataset")
        try:
            return node[()]
        except Exception as e:  # h5py raises OSError/RuntimeError on cut-off or damaged chunks
            if node.fletcher32 and "filter" in str(e):
                # on read the checksum runs before any decompression, so it is what failed
                raise DataError(f"{where}/{key}: unreadable, HDF5's fletcher32 checksum fails: the stored "
                                f"bytes changed after writing ({e})") from None
            raise DataError(f"{where}/{key}: unreadable, the file may be truncated ({e})") from None

    obs = {k: read(f"obs/{k}") for k in obs_keys}
    actions, rewards, dones = read("actions"), read("rewards"), read("dones")
    derived = []
    if "next_obs" in group:
        next_obs = {k: read(f"next_obs/{k}") for k in obs_keys}
    else:  # robomimic files may omit next_obs: the observation after step t is obs[t + 1]
        next_obs = {k: np.concatenate([v[1:], v[-1:]]) if np.ndim(v) >= 1 else v for k, v in obs.items()}
        derived.append("next_obs")
    success = read("success", required=False)
    if success is None:  # robomimic rewards are sparse success rewards
        rewards = _as_float(rewards, f"{where}/rewards")
        success = (rewards > 0).astype(np.uint8)
        derived.append("success")
    dense = read("dense_rewards", required=False)
    if dense is None:
        dense = rewards
        derived.append("dense_rewards")
    attrs = {**defaults, **_read_attrs(group.attrs), "demo": name}
    n = attrs.pop("num_samples", None)
    if n is not None and np.ndim(actions) >= 1 and int(n) != len(actions):
        raise DataError(f"{where}/actions: {len(actions)} steps, but attr num_samples says {int(n)}")
    if derived:
        attrs["derived"] = derived
    ep = Episode(obs=obs, next_obs=next_obs, actions=actions, rewards=rewards, dones=dones,
                 success=success, dense_rewards=dense, attrs=attrs)
    # next_obs is derived before a conversion cuts the episode, so the cut keeps a real obs[t + 1]
    return check_rewards(check_episode(ep, where, action_tol), where, convert=True)


def _read_attrs(attrs) -> dict:
    out = {}
    for key, value in attrs.items():
        if isinstance(value, bytes):
            value = value.decode()
        if isinstance(value, str) and value[:1] in "{[":
            try:
                value = json.loads(value)
            except json.JSONDecodeError:
                pass
        elif isinstance(value, np.ndarray):
            value = value.tolist()
        elif isinstance(value, np.generic):
            value = value.item()
        out[key] = value
    return out


# ----------------------------------------------------------------------------- returns, splits, stats


def mc_returns(rewards, dones, gamma: float) -> np.ndarray:
    """Monte Carlo returns of one episode: G_t = r_t + gamma (1 - d_t) G_{t+1}, G_T = 0.

    After a time-limit end nothing is bootstrapped (G_T = 0): the return is truncated there.
    """
    r = np.asarray(rewards, dtype=np.float64)
    d = np.asarray(dones, dtype=np.float64)
    if r.ndim != 1 or r.shape != d.shape:
        raise ValueError(f"mc_returns: rewards {r.shape} and dones {d.shape} must be equal 1-D shapes")
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"mc_returns: gamma must be in (0, 1], got {gamma}")
    bad = np.flatnonzero(~np.isfinite(r) | ~np.isfinite(d))
    if len(bad):  # one NaN reward would make every earlier return NaN
        raise ValueError(f"mc_returns: rewards or dones are not finite at step(s) {bad[:5].tolist()} "
                         f"(reward {r[bad[0]]}, done {d[bad[0]]})")
    G = np.zeros_like(r)
    g = 0.0
    for t in range(len(r) - 1, -1, -1):
        g = r[t] + gamma * (1.0 - d[t]) * g
        G[t] = g
    return G.astype(np.float32)


def split_episodes(episodes: list[Episode], val_fraction: float, seed: int = 0) -> tuple[list[Episode], list[Episode]]:
    """Split by episode, per task (every task with >= 2 episodes lands in both parts).

    Each task gives round(val_fraction * n) episodes to validation, at least 1 and at most n - 1
    when val_fraction > 0. Order inside each part follows the input order.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"split_episodes: val_fraction must be in [0, 1), got {val_fraction}")
    rng = np.random.default_rng(seed)
    by_task: dict[str, list[int]] = {}
    for i, ep in enumerate(episodes):
        by_task.setdefault(str(ep.attrs.get("task", "unknown")), []).append(i)
    val = set()
    for task in sorted(by_task):
        idx = by_task[task]
        n_val = int(round(val_fraction * len(idx)))
        if val_fraction > 0 and len(idx) >= 2:
            n_val = min(max(n_val, 1), len(idx) - 1)
        val.update(rng.permutation(idx)[:n_val].tolist())
    return ([ep for i, ep in enumerate(episodes) if i not in val],
            [ep for i, ep in enumerate(episodes) if i in val])


def obs_stats(episodes: list[Episode], obs_keys: list[str], min_std: float = 1e-6) -> dict[str, np.ndarray]:
    """Mean and std of the flat context (obs_keys concatenated), std floored for constant dims."""
    x = np.concatenate([flat_obs(ep.obs, obs_keys, "obs_stats") for ep in episodes]).astype(np.float64)
    return {"mean": x.mean(0).astype(np.float32), "std": np.maximum(x.std(0), min_std).astype(np.float32)}


def flat_obs(obs: dict[str, np.ndarray], obs_keys: list[str], where: str = "") -> np.ndarray:
    """Concatenate the chosen observation keys into one (T, sum k) float32 array."""
    missing = [k for k in obs_keys if k not in obs]
    if missing:
        raise KeyError(f"{where}: obs key(s) {missing} not found; available: {sorted(obs)}")
    return np.concatenate([np.asarray(obs[k], dtype=np.float32) for k in obs_keys], axis=1)


# ----------------------------------------------------------------------------- chunk dataset D_H


class ChunkDataset(torch.utils.data.Dataset):
    """D_H of paper eq. 1: one window of H steps for every step t of every episode.

    Per window starting at step t of an episode with T steps::

        obs       (D,)     context c_t: obs_keys concatenated (normalise in the model)
        task      ()       task id, task_index[episode.attrs["task"]]
        actions   (H, d)   a_t .. a_{t+H-1}
        rewards   (H,)     r_{t+j}
        dones     (H,)     d_{t+j}
        next_obs  (H, D)   c_{t+j+1}, the context after prefix j (the prefix TD target's bootstrap)
        mask      (H,)     1 where position j is a real step of this episode
        returns   (H,)     Monte Carlo G_{t+j} (see mc_returns)
        mc_return_next (H,) G_{t+j+1}, the return after step t+j (0 after the episode's last step)
        hubl_rank (H,)     lambda_n / alpha of the window's episode: its score's rank among this
                           dataset's episodes (hubl.rank_lambdas with alpha 1), in (0, 1]
        episode, t ()      which episode (index into `episodes`) and step

    Decisions. Windows never cross episodes. Windows that run past the end are kept (so the last
    steps before a success, the most informative ones, are chunk starts too): position j is valid
    while t + j < T and no earlier position of the window was a terminal; the terminal itself is
    valid (done 1, reward 1). Positions after the last valid one are padding: they repeat the last
    valid step's action, next context, done flag and hubl_rank, with reward, return and
    mc_return_next 0. So after a terminal a prefix target y_j = sum gamma^i r + gamma^(j+1)
    prod(1 - d) V keeps the terminal's value (an absorbing state), and past a time-limit end done
    stays 0 (mask those positions: their bootstrap is unknown). `drop_truncated=True` drops the
    windows cut by a time-limit end (those cut by a terminal are complete and stay). Padded
    actions are stand-ins: mask them out of any per-position loss. HUBL's relabeled reward
    r + gamma (1 - d) lambda G_{t+1} is 0 on padding too and its discount 0 after a terminal, so
    the relabeled prefix targets keep the same absorbing state.

    HUBL ranks the episodes given here (build it from the training split's episodes); the
    returns use this dataset's `gamma`, which must be the critic's.

    All per-step arrays are precomputed over the concatenated episodes (attributes `obs`,
    `next_obs`, `actions`, `rewards`, `dones`, `returns`, `mc_return_next`, `hubl_rank`, `task`,
    `episode`, `t`), so a batch is a
    few numpy gathers. `positions(idx)` gives the step indices behind a batch, to gather other
    per-step arrays (such as HUBL-relabeled rewards) with the same padding.
    """

    def __init__(self, episodes: list[Episode], H: int, obs_keys: list[str], task_index: dict[str, int],
                 gamma: float = 0.99, drop_truncated: bool = False):
        if not episodes:
            raise ValueError("ChunkDataset: no episodes")
        if int(H) != H or H < 1:
            raise ValueError(f"ChunkDataset: chunk length H must be a positive integer, got {H}")
        if not obs_keys:
            raise ValueError("ChunkDataset: obs_keys is empty")
        self.H, self.obs_keys, self.task_index, self.gamma = int(H), list(obs_keys), dict(task_index), gamma
        tasks = []
        for i, ep in enumerate(episodes):
            task = ep.attrs.get("task")
            if task not in self.task_index:
                raise KeyError(f"ChunkDataset: episode {i} ({ep.attrs.get('demo', 'no demo name')}) has task "
                               f"{task!r}, not in task_index ({len(self.task_index)} tasks, e.g. {sorted(self.task_index)[:5]})")
            tasks.append(self.task_index[task])
        where = [f"ChunkDataset episode {i} ({ep.attrs.get('demo', '')})" for i, ep in enumerate(episodes)]
        lengths = np.array([len(ep) for ep in episodes])
        widths = [ep.actions.shape[1] for ep in episodes]
        if len(set(widths)) != 1:
            i = next(i for i, w in enumerate(widths) if w != widths[0])
            raise ValueError(f"{where[i]}: actions have width {widths[i]}, episode 0 has {widths[0]}")
        for ep, w in zip(episodes, where):  # HUBL's returns and ranks need finite rewards
            _check_finite(np.asarray(ep.rewards, dtype=np.float64), f"{w}: rewards")
            _check_finite(np.asarray(ep.dones, dtype=np.float64), f"{w}: dones")
        self.obs = np.concatenate([flat_obs(ep.obs, obs_keys, w) for ep, w in zip(episodes, where)])
        self.next_obs = np.concatenate([flat_obs(ep.next_obs, obs_keys, w) for ep, w in zip(episodes, where)])
        self.actions = np.concatenate([ep.actions for ep in episodes]).astype(np.float32)
        self.rewards = np.concatenate([ep.rewards for ep in episodes]).astype(np.float32)
        self.dones = np.concatenate([ep.dones for ep in episodes]).astype(np.float32)
        from .hubl import next_returns, rank_lambdas, trajectory_scores  # hubl imports mc_returns from here
        returns = [mc_returns(ep.rewards, ep.dones, gamma) for ep in episodes]
        self.returns = np.concatenate(returns)
        self.mc_return_next = np.concatenate([next_returns(G) for G in returns])
        # alpha 1: the rank itself; the learner scales it by its own alpha
        self.hubl_rank = np.repeat(rank_lambdas(trajectory_scores(returns), 1.0), lengths).astype(np.float32)
        self.episode = np.repeat(np.arange(len(episodes)), lengths)
        self.task = np.repeat(np.asarray(tasks, dtype=np.int64), lengths)
        self.t = np.concatenate([np.arange(n) for n in lengths])

        # stop[s]: one past the last step a window starting at s may use (episode end, or the
        # step after the first terminal at or after s).
        n = len(self.actions)
        ep_end = np.repeat(np.cumsum(lengths), lengths)
        terminals = np.append(np.flatnonzero(self.dones), n)  # sentinel n: "no terminal ahead"
        k = np.searchsorted(terminals, np.arange(n))  # first terminal at or after s
        next_term = terminals[k]
        stop = np.minimum(ep_end, next_term + 1)
        n_valid = np.minimum(self.H, stop - np.arange(n))
        keep = np.ones(n, dtype=bool)
        if drop_truncated:  # keep full windows and those that end on a terminal
            keep = (n_valid == self.H) | (self.dones[np.arange(n) + n_valid - 1] == 1)
        self.starts = np.flatnonzero(keep)
        self.n_valid = n_valid[keep]
        self.num_episodes = len(episodes)

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[1])

    def __len__(self) -> int:
        return len(self.starts)

    def positions(self, idx) -> tuple[np.ndarray, np.ndarray]:
        """Per-step indices (B, H) behind windows `idx` (padding repeats the last valid step) and the mask."""
        idx = np.asarray(idx)
        start, n = self.starts[idx], self.n_valid[idx]
        j = np.arange(self.H)
        mask = j < n[..., None]
        return start[..., None] + np.minimum(j, n[..., None] - 1), mask

    def window(self, idx) -> dict[str, np.ndarray]:
        """The windows `idx` as numpy arrays (see the class docstring for keys and shapes)."""
        pos, mask = self.positions(idx)
        start = self.starts[np.asarray(idx)]
        return {
            "obs": self.obs[start], "task": self.task[start],
            "actions": self.actions[pos],
            "rewards": np.where(mask, self.rewards[pos], 0.0).astype(np.float32),
            "dones": self.dones[pos],
            "next_obs": self.next_obs[pos],
            "mask": mask.astype(np.float32),
            "returns": np.where(mask, self.returns[pos], 0.0).astype(np.float32),
            "mc_return_next": np.where(mask, self.mc_return_next[pos], 0.0).astype(np.float32),
            "hubl_rank": self.hubl_rank[pos],
            "episode": self.episode[start], "t": self.t[start],
        }

    def batch(self, idx) -> dict[str, torch.Tensor]:
        """The windows `idx` as torch tensors (float32; task, episode, t as int64)."""
        return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in self.window(idx).items()}

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        return self.window(int(i))

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """A batch of windows drawn uniformly with replacement."""
        return self.batch(rng.integers(len(self), size=batch_size))
