"""Offline datasets: robomimic-layout HDF5 files, validation on load, the split by episode.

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

Warnings are `DataWarning`s. The chunk dataset D_H (paper eq. 1, chunks.py) turns these
episodes into overlapping windows of H steps.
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
from tqdm.auto import tqdm

from . import __version__
from .base.files import read_json, sha256_file, write_bytes, write_json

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
        check_finite(arr, f"{where}/{name}")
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


def check_finite(arr: np.ndarray, where: str) -> None:
    """A DataError naming `where`, the kind (NaN or Inf) and the first step, if `arr` is not finite."""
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


# ----------------------------------------------------------------------------- splits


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
