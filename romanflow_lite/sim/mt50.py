"""MetaWorld MT50 tasks behind one small env protocol (`TaskEnv`) shared by data collection
and evaluation.

What this module fixes for the MetaWorld benchmark record (`sim/benchmarks.py`); the measured
facts behind it are in `environment.md` ("MetaWorld facts"):

* Task list and ids. `MT50_TASKS` holds the 50 v3 task names without the "-v3" suffix, in
  metaworld's own MT50 order; a task's integer id (the one a multitask policy is conditioned
  on) is its index in that list, `task_id(name)`.
* Difficulty groups `GROUPS` (Seo et al. 2022: Easy 28 / Medium 11 / Hard 6 / Very Hard 5).
* Goal variations. Each task has 50 goal variations (the initial object and goal layout),
  made as `metaworld.MT1(task, seed=GOAL_SEED).train_tasks` and numbered 0..49. Ids 0-39
  are reserved for training data (`train_goal_ids`), ids 40-49 for evaluation
  (`eval_goal_ids`), so held-out evaluation never sees a training layout. Evaluations with
  more than 10 episodes per task go on with ids 50, 51, ...: id 50 + 50 m + i is variation i
  of `MT1(task, seed=GOAL_SEED + 1 + m)`, fresh random layouts that no training episode uses,
  so that every evaluation episode is a distinct layout (a deterministic policy would
  otherwise replay the same 10 episodes and inflate the episode count). Building the 50
  variations costs about 1 s per task (MT50() would cost 39 s for all), so their `rand_vec`s
  are cached as .npy files under `cache_dir()` (a plain float array, no pickle).
* Episodes. MetaWorld's `reset` ignores its seed: an episode is fully fixed by its goal
  variation. Two episodes of the same goal id with a deterministic policy are identical;
  only a stochastic policy (or action noise) makes them differ, and then its own seed
  matters. The env never terminates and refuses to step past 500; the protocol horizon
  here is 200 steps and `TaskEnv.step` refuses to go past it.
* Rendering. The `corner` camera of the v3 XML has an inverted up vector, so its image is
  upside-down; a 180 degree rotation gives the physically right view. We render through
  `mujoco.Renderer`, which makes its own GL context current on every call: gymnasium's
  viewer does not, which is why several envs rendering in one process corrupt each other's
  frames (a problem known upstream, in metaworld's own tracker). Multisampling, shadows and
  reflections are off (~10x faster).
"""
from __future__ import annotations

import atexit
import os
import pickle
import warnings
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ..base.files import atomic_path

GOAL_SEED = 0            # seed of metaworld.MT1 that draws the 50 goal variations per task
N_GOALS = 50             # goal variations per task
N_TRAIN_GOALS = 40       # ids 0..39 train, 40..49 evaluation
HORIZON = 200            # MetaWorld protocol episode length (success at any step <= 200)
CAMERA = "corner"

# MetaWorld's 39-dim observation: [hand 0:3, gripper 3, obj1 pos 4:7, obj1 quat 7:11,
# obj2 pos 11:14, obj2 quat 14:18, previous frame 18:36, goal 36:39]. The scripted policies read
# object positions from 4:7 and 11:14 and the goal from 36:39: what a mis-calibrated operator
# (sim/collect.py) sees shifted.
SEEN_POSITIONS = (slice(4, 7), slice(11, 14), slice(36, 39))
OBS_DIM = 39

# metaworld's policies warn on every call whose raw action exceeds [-1, 1]; they are clipped.
warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", category=UserWarning)

# Renderers still alive at exit must be closed before mujoco's own atexit hook terminates the
# EGL display (registered when the first GL context is made); freeing them later, in __del__
# during interpreter teardown, prints EGLError tracebacks. atexit runs hooks last-in first-out,
# so ours is registered right after the first renderer exists.
_LIVE_RENDERERS: "weakref.WeakSet" = weakref.WeakSet()
_CLEANUP_REGISTERED = False


def _close_renderers() -> None:
    for r in list(_LIVE_RENDERERS):
        try:
            r.close()
        except Exception:
            pass

GROUPS: dict[str, list[str]] = {
    "Easy": [
        "button-press", "button-press-topdown", "button-press-topdown-wall", "button-press-wall",
        "coffee-button", "dial-turn", "door-close", "door-lock", "door-open", "door-unlock",
        "drawer-close", "drawer-open", "faucet-close", "faucet-open", "handle-press",
        "handle-press-side", "handle-pull", "handle-pull-side", "lever-pull", "plate-slide",
        "plate-slide-back", "plate-slide-back-side", "plate-slide-side", "reach", "reach-wall",
        "window-close", "window-open", "peg-unplug-side",
    ],
    "Medium": [
        "basketball", "bin-picking", "box-close", "coffee-pull", "coffee-push", "hammer",
        "peg-insert-side", "push-wall", "soccer", "sweep", "sweep-into",
    ],
    "Hard": ["assembly", "hand-insert", "pick-out-of-hole", "pick-place", "push", "push-back"],
    "Very Hard": ["shelf-place", "disassemble", "stick-pull", "stick-push", "pick-place-wall"],
}
GROUP_OF: dict[str, str] = {t: g for g, ts in GROUPS.items() for t in ts}


def _mt50_names() -> list[str]:
    from metaworld.env_dict import MT50_V3
    return [name[: -len("-v3")] for name in MT50_V3]


MT50_TASKS: list[str] = _mt50_names()
assert sorted(MT50_TASKS) == sorted(GROUP_OF), "GROUPS must partition metaworld's MT50 tasks"


def check_task(task: str) -> str:
    """Return the MT50 task name (a trailing "-v3" is accepted), else raise naming the task."""
    name = task[:-3] if task.endswith("-v3") else task
    if name not in GROUP_OF:
        raise ValueError(f"unknown MetaWorld task {task!r}; MT50 tasks are: {', '.join(MT50_TASKS)}")
    return name


def task_id(task: str) -> int:
    """The integer id of a task: its index in metaworld's MT50 order."""
    return MT50_TASKS.index(check_task(task))


# ----------------------------------------------------------------------------- goal split

def _check_count(n, what: str) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"{what}: n must be a non-negative integer, got {n!r}")
    return int(n)


def train_goal_ids(n: int | None = None) -> list[int]:
    """Goal-variation ids reserved for training data: 0..39.

    `n=None` gives all 40; an integer n gives n ids cycling 0..39 (one per episode: episode i
    gets id i % 40), for when a task needs more episodes than layouts.
    """
    if n is None:
        return list(range(N_TRAIN_GOALS))
    return [i % N_TRAIN_GOALS for i in range(_check_count(n, "train_goal_ids"))]


def eval_goal_ids(n: int | None = None) -> list[int]:
    """Goal-variation ids reserved for evaluation, never used for training data.

    `n=None` gives the 10 held-out variations 40..49; an integer n gives 40, 41, ... up to
    40 + n - 1, all distinct: ids from 50 on are extra layouts from further MT1 seeds (see the
    module docstring).
    """
    if n is None:
        return list(range(N_TRAIN_GOALS, N_GOALS))
    return list(range(N_TRAIN_GOALS, N_TRAIN_GOALS + _check_count(n, "eval_goal_ids")))


def cache_dir() -> Path:
    """Where goal variations are cached: $ROMANFLOW_CACHE or ~/.cache/romanflow_lite."""
    return Path(os.environ.get("ROMANFLOW_CACHE", Path.home() / ".cache" / "romanflow_lite"))


def goal_rand_vecs(task: str, seed: int = GOAL_SEED) -> np.ndarray:
    """(50, k) float64: the `rand_vec` (initial object/goal layout) of each goal variation.

    The same numbers as `metaworld.MT1(task + "-v3", seed=seed).train_tasks`, computed
    once and cached (atomically, as .npy) because building them resets the env 50 times.
    """
    name = check_task(task)
    path = cache_dir() / f"metaworld_goals_seed{seed}" / f"{name}.npy"
    if path.exists():
        try:
            vecs = np.load(path, allow_pickle=False)
            if vecs.ndim == 2 and vecs.shape[0] == N_GOALS and np.isfinite(vecs).all():
                return vecs
        except (ValueError, OSError):
            pass  # a corrupt cache entry is rebuilt below
    import metaworld
    tasks = metaworld.MT1(f"{name}-v3", seed=seed).train_tasks
    vecs = np.stack([pickle.loads(t.data)["rand_vec"] for t in tasks]).astype(np.float64)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, vecs, allow_pickle=False)
    return vecs


def goal_rand_vec(task: str, goal_id: int) -> np.ndarray:
    """The layout of goal id `goal_id`: ids 0..49 from MT1 seed GOAL_SEED, then 50 per seed."""
    if not (isinstance(goal_id, (int, np.integer)) and goal_id >= 0):
        raise ValueError(f"{task}: goal_id must be a non-negative integer, got {goal_id!r}")
    if goal_id < N_GOALS:
        return goal_rand_vecs(task)[goal_id]
    extra, i = divmod(int(goal_id) - N_GOALS, N_GOALS)
    return goal_rand_vecs(task, GOAL_SEED + 1 + extra)[i]


# ----------------------------------------------------------------------------- protocol

@runtime_checkable
class TaskEnv(Protocol):
    """One task's simulator, the interface collect and evaluate are written against."""

    task: str
    obs_dim: int
    action_dim: int
    horizon: int

    def reset(self, goal_id: int) -> np.ndarray: ...
    def step(self, action) -> tuple[np.ndarray, float, bool]: ...
    def obs_dict(self, obs) -> dict[str, np.ndarray]: ...
    def render(self) -> np.ndarray: ...


def check_action(action, action_dim: int, where: str) -> np.ndarray:
    """A finite float64 action of shape (action_dim,), clipped to [-1, 1]; else a ValueError."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (action_dim,):
        raise ValueError(f"{where}: action must have shape ({action_dim},), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{where}: action contains NaN or Inf: {a}")
    return np.clip(a, -1.0, 1.0)


@dataclass
class MetaWorldEnv:
    """A MetaWorld v3 task as a `TaskEnv`: float32 obs (39,), action (4,), 200-step episodes.

    `reset(goal_id)` sets goal variation `goal_id` (0..49) and resets; `step(a)` clips `a` to
    [-1, 1] and returns (obs, dense reward in [0, 10], success flag of this step).
    """

    task: str
    render_enabled: bool = False
    size: int = 224
    horizon: int = HORIZON
    obs_dim: int = OBS_DIM
    action_dim: int = 4
    t: int = field(default=0, init=False)  # steps taken in the current episode
    goal_id: int | None = field(default=None, init=False)

    def __post_init__(self):
        import metaworld
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
        self.task = check_task(self.task)
        self._env_cls = ALL_V3_ENVIRONMENTS[f"{self.task}-v3"]
        self.env = self._env_cls()
        goal_rand_vecs(self.task)  # build (or load) the cache now, not in the first reset
        self._Task = metaworld.Task
        self._renderer = None
        if self.horizon > self.env.max_path_length:
            raise ValueError(f"{self.task}: horizon {self.horizon} exceeds MetaWorld's "
                             f"max_path_length {self.env.max_path_length}")

    def _set_goal(self, goal_id: int) -> None:
        data = dict(rand_vec=goal_rand_vec(self.task, goal_id), env_cls=self._env_cls,
                    partially_observable=False)  # MT50 convention: the goal is in obs[36:39]
        self.env.set_task(self._Task(env_name=f"{self.task}-v3", data=pickle.dumps(data)))

    def reset(self, goal_id: int) -> np.ndarray:
        self._set_goal(int(goal_id))
        obs, _ = self.env.reset()
        self.t, self.goal_id = 0, int(goal_id)
        return obs.astype(np.float32)

    def step(self, action) -> tuple[np.ndarray, float, bool]:
        if self.goal_id is None:
            raise RuntimeError(f"{self.task}: call reset(goal_id) before step()")
        if self.t >= self.horizon:
            raise RuntimeError(f"{self.task}: episode is over ({self.horizon} steps); call reset()")
        a = check_action(action, self.action_dim, f"{self.task} step {self.t}")
        obs, reward, _, _, info = self.env.step(a)
        self.t += 1
        return obs.astype(np.float32), float(reward), bool(info["success"])

    def obs_dict(self, obs) -> dict[str, np.ndarray]:
        obs = np.asarray(obs, dtype=np.float32)
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"{self.task}: obs last dim must be {self.obs_dim}, got shape {obs.shape}")
        return {"state": obs}

    def render(self) -> np.ndarray:
        """(size, size, 3) uint8 frame of the corner camera, upright."""
        if not self.render_enabled:
            raise RuntimeError(f"{self.task}: built with render=False; use make_env(..., render=True)")
        if self._renderer is None:
            import mujoco
            self.env.model.vis.quality.offsamples = 0  # no MSAA buffer: much faster on Mesa
            self.env.model.vis.global_.offwidth = max(self.env.model.vis.global_.offwidth, self.size)
            self.env.model.vis.global_.offheight = max(self.env.model.vis.global_.offheight, self.size)
            self._renderer = mujoco.Renderer(self.env.model, self.size, self.size)
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            _LIVE_RENDERERS.add(self._renderer)
            global _CLEANUP_REGISTERED
            if not _CLEANUP_REGISTERED:
                atexit.register(_close_renderers)
                _CLEANUP_REGISTERED = True
        self._renderer.update_scene(self.env.data, camera=CAMERA)
        frame = self._renderer.render()
        return np.ascontiguousarray(frame[::-1, ::-1])  # undo the camera's inverted up vector

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.env.close()


def make_env(task: str, render: bool = False, size: int = 224) -> MetaWorldEnv:
    """A MetaWorld MT50 task as a `TaskEnv` (200-step horizon, goal ids 0..49)."""
    if int(size) != size or size < 16:
        raise ValueError(f"size must be an integer >= 16 pixels, got {size!r}")
    return MetaWorldEnv(task, render_enabled=render, size=int(size))


def env_args(tasks) -> dict:
    """robomimic-style `env_args` of a dataset: MetaWorld is no robomimic env type, so env_type
    is "metaworld" and env_kwargs say how `make_env` builds each task."""
    return {"env_name": "MT50" if len(tasks) == len(MT50_TASKS) else "metaworld",
            "env_type": "metaworld",
            "env_kwargs": {"tasks": [check_task(t) for t in tasks], "version": "v3",
                           "horizon": HORIZON, "goal_seed": GOAL_SEED, "partially_observable": False}}


# ----------------------------------------------------------------------------- expert

class ScriptedExpert:
    """metaworld's hand-written policy for one task: `act(obs) -> (4,) float32` in [-1, 1].

    It is memoryless (a function of the current 39-dim observation), so `reset()` does
    nothing; it exists to match the robosuite experts, which keep a phase.
    """

    def __init__(self, task: str):
        from metaworld.policies import ENV_POLICY_MAP
        self.task = check_task(task)
        self._policy = ENV_POLICY_MAP[f"{self.task}-v3"]()

    def reset(self) -> None:
        pass

    def act(self, obs) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape != (39,):
            raise ValueError(f"{self.task} expert: obs must have shape (39,), got {obs.shape}")
        with warnings.catch_warnings():  # pytest and notebooks reset the module-level filter
            warnings.simplefilter("ignore", UserWarning)
            action = self._policy.get_action(obs)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


def expert_policy(tasks=None):
    """The scripted experts as a rollout policy, (obs (N, 39), task ids (N,)) -> (N, 1, 4):
    chunk 1, so it re-plans every step. They are memoryless functions of the observation, so
    one instance per task serves every env of that task."""
    tasks = MT50_TASKS if tasks is None else [check_task(t) for t in tasks]
    experts = {task_id(t): ScriptedExpert(t) for t in tasks}

    def policy(obs, task_ids):
        out = np.empty((len(obs), 1, 4), np.float32)
        for n, (o, tid) in enumerate(zip(obs, task_ids)):
            if int(tid) not in experts:
                raise ValueError(f"expert_policy: no expert for task id {int(tid)}; built for {tasks}")
            out[n, 0] = experts[int(tid)].act(o)
        return out
    return policy
