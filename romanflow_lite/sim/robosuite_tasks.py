"""robosuite Lift / Can / Square as TaskEnvs, and closed-loop scripted waypoint experts.

The stand-in for RoboMimic's low-dim tasks (the paper's Table 4): a Panda with robosuite's
default BASIC composite controller (OSC_POSE arm + gripper), control at 20 Hz, 500-step
episodes, no cameras in the observation. robosuite 1.5.2 ships no scripted policies, so the
experts below are closed-loop waypoint machines written here; their measured success is in
`environment.md` ("robosuite facts").

Observation. A flat float32 vector, the robomimic low-dim keys concatenated in `OBS_KEYS` order:
robot0_eef_pos (3), robot0_eef_quat (4, xyzw), robot0_gripper_qpos (2), object (Lift 10, Can 14,
Square 14 + 7). `obs_dict` splits it back into those keys; `OBJECT_LAYOUT` names the parts of
"object" (object pos, quat, then relative to the eef, as in RoboMimic's files). Square's object
key ends with 7 numbers RoboMimic's files do not have (`GRASP_LAYOUT`): the vector from the eef
to the nut's handle, and the handle's and the gripper's yaw as (cos 2y, sin 2y). They are a pure
function of the other parts (`square_grasp_geometry`), so they add no information, only the
geometry a small network failed to learn from 600 episodes: lite IL on Square went from 2 to 15
successes of 40 with them at temperature 0.3, 19 at 0.5 (data/findings.md, "Square: the grasp
geometry in the state").

Action. 7-D in [-1, 1]: [dx, dy, dz, drx, dry, drz, gripper]. Position and rotation are deltas
in the robot base frame (identity rotation, so world axes), scaled by 0.05 m and 0.5 rad to give
the OSC goal; gripper -1 opens, +1 closes.

Experts. `scripted_expert(task)` returns a phase machine (go above the object, descend, close,
lift, carry, lower, release, retreat) that reads only the observation plus two constants that a
learned policy also never needs to see but that are fixed by the scene: the square peg's xy
(`PEG_XY`) and a reachable drop point in the Can's bin quadrant (`CAN_BIN_XY`). `RobosuiteTaskEnv`
reads both from the simulator and the tests check they agree. Proficiency knobs are in
`ExpertParams`; `EXPERT_PRESETS` holds three measured presets in RoboMimic's MH naming.

Placements. They are continuous (`reset(goal_id)` seeds them), so every episode gets its own
id: training data from 10000 up (`train_placement_ids`), evaluation from 40 up
(`eval_placement_ids`), so the two never meet.
"""
from __future__ import annotations

import logging
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

ROBOSUITE_TASKS = ["Lift", "PickPlaceCan", "NutAssemblySquare"]
SHORT_NAMES = {"lift": "Lift", "can": "PickPlaceCan", "square": "NutAssemblySquare"}
HORIZON = 500
CONTROL_FREQ = 20
ACTION_DIM = 7
OBS_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object")

# The named parts of the "object" key, in the order of RoboMimic's low-dim files (object pose,
# then its pose relative to the eef). robosuite 1.5's own "object-state" holds the same parts
# but lists the relative pose first for Can and Square; `object_layout_matches` checks the parts.
OBJECT_LAYOUT = {
    "Lift": (("cube_pos", 3), ("cube_quat", 4), ("gripper_to_cube_pos", 3)),
    "PickPlaceCan": (("Can_pos", 3), ("Can_quat", 4),
                     ("Can_to_robot0_eef_pos", 3), ("Can_to_robot0_eef_quat", 4)),
    "NutAssemblySquare": (("SquareNut_pos", 3), ("SquareNut_quat", 4),
                          ("SquareNut_to_robot0_eef_pos", 3), ("SquareNut_to_robot0_eef_quat", 4)),
}
OBJECT_NAME = {"Lift": "cube", "PickPlaceCan": "Can", "NutAssemblySquare": "SquareNut"}
# Parts appended to "object" that are computed from the observation itself (see the docstring).
GRASP_LAYOUT = {"NutAssemblySquare": (("eef_to_handle_pos", 3), ("handle_yaw2", 2), ("gripper_yaw2", 2))}
NUT_HANDLE = np.array([0.054, 0.0, 0.0])  # handle_site in the nut's frame (robosuite's square-nut.xml)

# Scene constants the experts need (not in the observation; see the module docstring).
PEG_XY = np.array([0.23, 0.10])       # square peg (peg1) centre
CAN_BIN_XY = np.array([0.15, 0.36])   # inside the can's bin quadrant x (0.10, 0.295), y (0.28, 0.525);
                                      # the quadrant centre (0.1975, 0.4025) is out of reach with the
                                      # gripper pointing down, the arm stalls short of it


# robosuite.make arguments of every env here. ignore_done: this wrapper owns the time limit.
# seed: the model is built once (hard_reset=False) from env.rng, which draws e.g. Lift's cube size;
# unseeded, every new env had another cube, so generated data differed from process to process.
CONTROLLER = "BASIC"
MAKE_KWARGS = dict(robots="Panda", has_renderer=False, use_camera_obs=False, use_object_obs=True,
                   reward_shaping=True, control_freq=CONTROL_FREQ, horizon=HORIZON, hard_reset=False,
                   ignore_done=True, seed=0)


def env_args(tasks) -> dict:
    """robomimic's `env_args` of a one-task dataset: env_name, env_type (1 = robosuite), env_kwargs."""
    (task,) = [resolve_task(t) for t in tasks]
    return {"env_name": task, "env_type": 1,
            "env_kwargs": {**MAKE_KWARGS, "has_offscreen_renderer": False,
                           "controller_configs": {"type": CONTROLLER}}}


TRAIN_PLACEMENT_BASE = 10_000
EVAL_PLACEMENT_BASE = 40


def train_placement_ids(n: int) -> list[int]:
    """Placement ids of n training episodes: 10000, 10001, ..."""
    return [TRAIN_PLACEMENT_BASE + i for i in range(int(n))]


def eval_placement_ids(n: int) -> list[int]:
    """Placement ids of n held-out evaluation episodes: 40, 41, ... (below the training ids)."""
    return [EVAL_PLACEMENT_BASE + i for i in range(int(n))]


def short_name(task: str) -> str:
    """The class name -> 'lift' / 'can' / 'square' (file and dataset names)."""
    task = resolve_task(task)
    return next(short for short, cls in SHORT_NAMES.items() if cls == task)


def resolve_task(task: str) -> str:
    """'lift' / 'can' / 'square' or the robosuite class name -> the class name."""
    if task in ROBOSUITE_TASKS:
        return task
    if isinstance(task, str) and task.lower() in SHORT_NAMES:
        return SHORT_NAMES[task.lower()]
    raise ValueError(f"unknown robosuite task {task!r}: choose one of "
                     f"{ROBOSUITE_TASKS} or the short names {sorted(SHORT_NAMES)}")


def obs_shapes(task: str) -> dict[str, int]:
    """Width of each observation key for `task`."""
    task = resolve_task(task)
    return {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2,
            "object": sum(n for _, n in OBJECT_LAYOUT[task] + GRASP_LAYOUT.get(task, ()))}


def square_grasp_geometry(eef_pos, eef_quat, nut_pos, nut_quat) -> np.ndarray:
    """(..., 7): eef -> handle vector (world frame, m), then (cos 2y, sin 2y) of the handle's yaw
    and of the gripper's. The fingers close across the handle, so a gripper turned by pi grasps
    the same way: doubled angles make both yaws continuous under that symmetry."""
    R_nut = quat_to_matrix(np.reshape(nut_quat, (-1, 4)))
    handle = np.reshape(nut_pos, (-1, 3)) + R_nut @ NUT_HANDLE
    yaw_nut = object_yaw(R_nut)
    yaw_eef = gripper_yaw(quat_to_matrix(np.reshape(eef_quat, (-1, 4))))
    out = np.concatenate([handle - np.reshape(eef_pos, (-1, 3)),
                          np.stack([np.cos(2 * yaw_nut), np.sin(2 * yaw_nut),
                                    np.cos(2 * yaw_eef), np.sin(2 * yaw_eef)], axis=-1)], axis=-1)
    return out.reshape(np.shape(eef_pos)[:-1] + (7,)).astype(np.float32)


def split_obs(task: str, obs: np.ndarray) -> dict[str, np.ndarray]:
    """Split flat observations (..., obs_dim) into the OBS_KEYS parts (views, no copy)."""
    shapes = obs_shapes(task)
    obs = np.asarray(obs)
    if obs.ndim == 0 or obs.shape[-1] != sum(shapes.values()):
        raise ValueError(f"{resolve_task(task)}: observation has shape {obs.shape}, expected "
                         f"(..., {sum(shapes.values())}) = {shapes}")
    out, start = {}, 0
    for key, width in shapes.items():
        out[key] = obs[..., start:start + width]
        start += width
    return out


def join_obs(task: str, parts: dict[str, np.ndarray]) -> np.ndarray:
    """Inverse of `split_obs`: concatenate the OBS_KEYS parts into a flat float32 vector."""
    shapes = obs_shapes(task)
    missing = [k for k in shapes if k not in parts]
    if missing:
        raise KeyError(f"{resolve_task(task)}: observation parts {missing} missing; have {sorted(parts)}")
    for key, width in shapes.items():
        if np.shape(parts[key])[-1:] != (width,):
            raise ValueError(f"{resolve_task(task)}: {key} has shape {np.shape(parts[key])}, "
                             f"expected (..., {width})")
    return np.concatenate([np.asarray(parts[k], dtype=np.float32) for k in shapes], axis=-1)


def seen_positions(task: str) -> list[slice]:
    """Where the object's position sits in the flat obs: what a mis-calibrated operator sees
    shifted (the targets, peg and bin, are scene constants of the expert, not observations)."""
    task = resolve_task(task)
    start = sum(obs_shapes(task)[k] for k in OBS_KEYS[:-1])   # "object" comes last
    for name, width in OBJECT_LAYOUT[task]:
        if name == f"{OBJECT_NAME[task]}_pos":
            return [slice(start, start + 3)]
        start += width
    raise AssertionError(f"{task}: no object position in OBJECT_LAYOUT")


# ---------------------------------------------------------------------------------------------
# The environment


@contextmanager
def _quiet_robosuite():
    """robosuite logs controller-config warnings on every make; they are expected for a Panda."""
    logger = logging.getLogger("robosuite_logs")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


class RobosuiteTaskEnv:
    """One robosuite task behind the TaskEnv protocol (see envs.py / the data contract).

    reset(goal_id) -> obs;  step(action) -> (obs, dense reward, success);  obs_dict(obs);
    render() -> (size, size, 3) uint8 upright frame (only with render=True).
    `goal_id` (int >= 0) seeds robosuite's generator, which draws both the object placement and
    the robot's initial joint noise, so a goal_id always gives the same start.
    """

    horizon = HORIZON
    action_dim = ACTION_DIM

    def __init__(self, task: str, render: bool = False, size: int = 224, camera: str = "agentview"):
        import robosuite
        from robosuite.controllers import load_composite_controller_config

        self.task = resolve_task(task)
        self.obs_keys = OBS_KEYS
        self.obs_shapes = obs_shapes(self.task)
        self.obs_dim = sum(self.obs_shapes.values())
        self.render_enabled, self.size, self.camera = bool(render), int(size), camera
        if self.render_enabled and self.size <= 0:
            raise ValueError(f"render size must be positive, got {size}")
        with _quiet_robosuite():
            self._env = robosuite.make(
                self.task, **MAKE_KWARGS, has_offscreen_renderer=self.render_enabled,
                controller_configs=load_composite_controller_config(controller=CONTROLLER,
                                                                    robot=MAKE_KWARGS["robots"]))
        if self.render_enabled:
            self._fast_render_settings()
        self.place_target = self._place_target()
        self._raw: dict | None = None
        self.t = 0

    # -- protocol ------------------------------------------------------------------------------
    def reset(self, goal_id: int) -> np.ndarray:
        if isinstance(goal_id, bool) or not isinstance(goal_id, (int, np.integer)) or goal_id < 0:
            raise ValueError(f"{self.task}: goal_id must be an int >= 0, got {goal_id!r}")
        # Reseed robosuite's own generator in place: the placement samplers and the robot hold
        # references to this very object, so replacing env.rng would not reach them.
        self._env.rng.bit_generator.state = np.random.default_rng(int(goal_id)).bit_generator.state
        with _quiet_robosuite():
            self._env.reset()
        # The "<obj>_to_robot0_eef_*" sensors are computed before "<obj>_pos" fills the freshly
        # cleared cache, so reset() returns them as zeros; a second forced update fills them.
        self._raw = self._env._get_observations(force_update=True)
        self.t = 0
        return self._flat(self._raw)

    def step(self, action) -> tuple[np.ndarray, float, bool]:
        if self._raw is None:
            raise RuntimeError(f"{self.task}: call reset(goal_id) before step()")
        if self.t >= self.horizon:
            raise RuntimeError(f"{self.task}: episode is over ({self.horizon} steps); call reset()")
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (self.action_dim,):
            raise ValueError(f"{self.task}: action has shape {action.shape}, expected ({self.action_dim},)")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"{self.task}: action has NaN or Inf: {action}")
        self._raw, reward, _, _ = self._env.step(np.clip(action, -1.0, 1.0))
        self.t += 1
        return self._flat(self._raw), float(reward), bool(self._env._check_success())

    def obs_dict(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        return split_obs(self.task, obs)

    def render(self) -> np.ndarray:
        if not self.render_enabled:
            raise RuntimeError(f"{self.task}: built with render=False; use make_env(..., render=True)")
        # robosuite draws into whichever EGL context is current without selecting its own, so
        # after another renderer (a MetaWorld env's, say) has run or been freed, its frames
        # would come out as noise: select ours first (mujoco.Renderer does this itself)
        context = getattr(self._env.sim, "_render_context_offscreen", None)
        if context is not None:
            context.gl_ctx.make_current()
        frame = self._env.sim.render(width=self.size, height=self.size, camera_name=self.camera)
        return np.ascontiguousarray(frame[::-1])  # OpenGL rows run bottom-up; agentview is upright after a flip

    def close(self):
        self._env.close()

    # -- helpers -------------------------------------------------------------------------------
    def _flat(self, raw: dict) -> np.ndarray:
        parts = {k: raw[k] for k in OBS_KEYS[:3]}
        named = [raw[name] for name, _ in OBJECT_LAYOUT[self.task]]
        if self.task in GRASP_LAYOUT:
            named.append(square_grasp_geometry(raw["robot0_eef_pos"], raw["robot0_eef_quat"],
                                               raw["SquareNut_pos"], raw["SquareNut_quat"]))
        parts["object"] = np.concatenate(named)
        return join_obs(self.task, parts)

    def object_layout_matches(self) -> bool:
        """True if OBJECT_LAYOUT's parts are exactly the pieces of robosuite's "object-state"."""
        raw = self._raw if self._raw is not None else self._env._get_observations(force_update=True)
        state = np.asarray(raw["object-state"])
        parts = [np.asarray(raw[name]) for name, _ in OBJECT_LAYOUT[self.task]]
        return (len(state) == sum(len(p) for p in parts)
                and all(_contains(state, p) for p in parts))

    def _place_target(self) -> np.ndarray | None:
        """The xy the expert carries the object to, read from the scene (None for Lift)."""
        env = self._env
        if self.task == "NutAssemblySquare":
            return np.array(env.sim.data.body_xpos[env.peg1_body_id][:2])
        if self.task == "PickPlaceCan":
            return CAN_BIN_XY.copy()
        return None

    def _fast_render_settings(self):
        """No multisampling, shadows or reflections: about 10x faster software (Mesa) EGL frames."""
        import mujoco
        sim = self._env.sim
        sim.model.vis.quality.offsamples = 0
        ctx = sim._render_context_offscreen
        ctx.con.free()  # the GL context reads offsamples only when it is created
        ctx._set_mujoco_context_and_buffers()
        ctx.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0


def _contains(vector: np.ndarray, piece: np.ndarray) -> bool:
    """Whether `piece` occurs as a contiguous run inside `vector`."""
    n = len(piece)
    return any(np.array_equal(vector[i:i + n], piece) for i in range(len(vector) - n + 1))


def make_env(task: str, render: bool = False, size: int = 224) -> RobosuiteTaskEnv:
    """A TaskEnv for 'lift' / 'can' / 'square' (or Lift / PickPlaceCan / NutAssemblySquare)."""
    return RobosuiteTaskEnv(task, render=render, size=size)


# ---------------------------------------------------------------------------------------------
# Geometry of a gripper pointing straight down

DOWN = np.diag([1.0, -1.0, -1.0])  # eef rotation at yaw 0: 180 deg about world x


def quat_to_matrix(quat_xyzw: np.ndarray) -> np.ndarray:
    return Rotation.from_quat(np.asarray(quat_xyzw, dtype=float)).as_matrix()


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def gripper_yaw(R: np.ndarray) -> float | np.ndarray:
    """Yaw of a downward gripper: R = Rz(yaw) @ DOWN, so R @ DOWN = Rz(yaw) (DOWN is its own inverse).
    R may be a stack (..., 3, 3); one matrix gives one float."""
    M = R @ DOWN
    return np.arctan2(M[..., 1, 0], M[..., 0, 0])[()]


def object_yaw(R: np.ndarray) -> float | np.ndarray:
    """Yaw of an object frame R (..., 3, 3); one matrix gives one float."""
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])[()]


def wrap(angle: float, period: float = 2 * np.pi) -> float:
    """`angle` moved into [-period/2, period/2) by whole periods (object symmetry)."""
    return float((angle + period / 2) % period - period / 2)


def rotation_action(yaw_des: float, R: np.ndarray, gain: float = 2.0) -> np.ndarray:
    """Axis-angle step toward Rz(yaw_des) @ DOWN, in the OSC's 0.5 rad action units."""
    error = Rotation.from_matrix(rot_z(yaw_des) @ DOWN @ R.T).as_rotvec()
    return np.clip(gain * error / 0.5, -1.0, 1.0)


# ---------------------------------------------------------------------------------------------
# Scripted experts


@dataclass(frozen=True)
class ExpertParams:
    """Proficiency knobs of a scripted operator. Defaults are the measured noise-free expert.

    gain        position gain: action = gain * (target - eef). 20 = 1/0.05 m puts the OSC goal on
                the target; lower gains leave a steady offset and make phases run to their limits.
    speed       cap on each position action (1 = full 5 cm goal offset per step); 0.5 moves about
                half as fast. Phase step limits stretch by 1/speed.
    gate, gate_floor, gate_width
                descent gating: while descending onto the object the z action is scaled by
                gate * clip(1 - xy_error / gate_width, gate_floor, 1), so the fingers only drop
                as fast as xy alignment allows. gate=gate_floor=1 turns it off (faster, sloppier:
                the fingertip can land on the object).
    hover       height (m) of the approach waypoint above the object.
    pause_prob, pause_steps
                hesitation: when a phase begins, with this probability the operator holds still
                for a number of steps drawn from [pause_steps[0], pause_steps[1]].
    noise       std of Gaussian noise added to all 7 action dims each step (then clipped).
    jitter      per-episode random offset (m, uniform +-jitter) of the grasp point, the drop
                point and (x3) the hover height: each episode's waypoints differ a little.
    grasp_steps steps spent closing the gripper.
    """

    gain: float = 20.0
    speed: float = 1.0
    gate: float = 0.6
    gate_floor: float = 0.25
    gate_width: float = 0.015
    hover: float = 0.10
    pause_prob: float = 0.0
    pause_steps: tuple[int, int] = (5, 20)
    noise: float = 0.0
    jitter: float = 0.0
    grasp_steps: int = 10

    def __post_init__(self):
        checks = {"gain": self.gain > 0, "speed": 0 < self.speed <= 1, "gate": 0 < self.gate <= 1,
                  "gate_floor": 0 < self.gate_floor <= 1, "gate_width": self.gate_width > 0,
                  "hover": self.hover > 0, "pause_prob": 0 <= self.pause_prob <= 1,
                  "pause_steps": 0 <= self.pause_steps[0] <= self.pause_steps[1],
                  "noise": self.noise >= 0, "jitter": 0 <= self.jitter <= 0.03,
                  "grasp_steps": self.grasp_steps >= 1}
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"ExpertParams: invalid {bad}: {self}")


# Three operators of different proficiency, named like RoboMimic's multi-human groups.
EXPERT_PRESETS = {
    "better": ExpertParams(),
    "okay": ExpertParams(speed=0.7, pause_prob=0.2, noise=0.1, jitter=0.01),
    "worse": ExpertParams(speed=0.5, gate=1.0, gate_floor=0.5, pause_prob=0.4, noise=0.25, jitter=0.015),
}

OPEN, CLOSE = -1.0, 1.0


class Goal(NamedTuple):
    """What one phase asks for this step."""

    pos: np.ndarray          # eef position target (world, m)
    yaw: float               # gripper yaw target (rad)
    grip: float              # OPEN or CLOSE
    done: bool = False       # phase finished: go to the next one
    gated: bool = False      # apply descent gating to z
    next: str | None = None  # jump to this phase instead of the following one (re-grasp)


class ScriptedExpert:
    """Closed-loop waypoint phase machine for one robosuite task.

    act(env_or_obs) takes a RobosuiteTaskEnv (its latest observation is used) or a flat
    observation of that task, and returns a float32 action (7,). Call reset(seed) at the start of
    each episode: it rewinds the phases and draws this episode's jitter, pauses and noise.
    Subclasses list PHASES as (name, step limit) and implement one `_<name>(s)` -> Goal each.
    A phase ends when its Goal says done or at its step limit (scaled by 1/speed), which keeps a
    stalled arm from waiting forever; grasp and release end by their own step counts.
    """

    task: str = ""
    PHASES: tuple[tuple[str, int], ...] = ()

    def __init__(self, params: ExpertParams | None = None, seed: int = 0):
        self.params = params or ExpertParams()
        self.seed = seed
        self.reset(seed)

    def reset(self, seed: int | None = None):
        self.rng = np.random.default_rng(self.seed if seed is None else seed)
        j = self.params.jitter
        self.offset = self.rng.uniform(-j, j, size=3)  # grasp / drop / hover offsets for this episode
        self.attempts = 0   # grasp attempts so far (re-grasps + 1)
        self.history: list[str] = []
        self._enter(self.PHASES[0][0], None)

    # -- the loop ------------------------------------------------------------------------------
    def act(self, env_or_obs) -> np.ndarray:
        s = self._state(env_or_obs)
        if self.entry is None:
            self.entry = s
        goal = getattr(self, "_" + self.phase)(s)
        p = self.params
        pos = np.clip(p.gain * (goal.pos - s["eef_pos"]), -p.speed, p.speed)
        if goal.gated:
            xy_err = np.linalg.norm(goal.pos[:2] - s["eef_pos"][:2])
            pos[2] *= p.gate * np.clip(1.0 - xy_err / p.gate_width, p.gate_floor, 1.0)
        action = np.concatenate([pos, rotation_action(goal.yaw, s["eef_R"]), [goal.grip]])
        if self.pause > 0:      # hesitating: hold the arm still, keep the gripper as it is
            self.pause -= 1
            action[:6] = 0.0
        else:
            self.steps += 1
            if goal.done or self.steps >= self._limit():
                self._enter(goal.next or self._following(), s)
        if p.noise > 0:
            action = action + self.rng.normal(0.0, p.noise, size=ACTION_DIM)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def _enter(self, phase: str, s: dict | None):
        if phase == self.PHASES[0][0]:
            self.attempts += 1
        self.phase, self.steps, self.entry = phase, 0, s
        self.history.append(phase)
        lo, hi = self.params.pause_steps
        pausing = len(self.history) > 1 and self.rng.random() < self.params.pause_prob
        self.pause = int(self.rng.integers(lo, hi + 1)) if pausing else 0

    def _following(self) -> str:
        names = [n for n, _ in self.PHASES]
        return names[min(names.index(self.phase) + 1, len(names) - 1)]

    def _limit(self) -> float:
        return dict(self.PHASES)[self.phase] / self.params.speed

    def _state(self, env_or_obs) -> dict:
        if isinstance(env_or_obs, RobosuiteTaskEnv):
            if env_or_obs.task != self.task:
                raise ValueError(f"{type(self).__name__} is for {self.task}, got a {env_or_obs.task} env")
            if env_or_obs._raw is None:
                raise RuntimeError(f"{self.task}: reset the env before asking the expert for an action")
            obs = env_or_obs._flat(env_or_obs._raw)
        else:
            obs = np.asarray(env_or_obs, dtype=float)
            if obs.ndim != 1:
                raise ValueError(f"{type(self).__name__}.act takes one observation (obs_dim,), got shape {obs.shape}")
        parts = split_obs(self.task, obs)
        named, start = {}, 0
        for name, width in OBJECT_LAYOUT[self.task]:
            named[name] = parts["object"][start:start + width]
            start += width
        obj = OBJECT_NAME[self.task]
        obj_R = quat_to_matrix(named[f"{obj}_quat"])
        return {"eef_pos": parts["robot0_eef_pos"].astype(float),
                "eef_R": quat_to_matrix(parts["robot0_eef_quat"]),
                "obj_pos": named[f"{obj}_pos"].astype(float), "obj_R": obj_R, "obj_yaw": object_yaw(obj_R)}

    # -- shared phases -------------------------------------------------------------------------
    def _grasp_point(self, s) -> np.ndarray:
        """Where the fingers close (object centre; the nut overrides it with its handle)."""
        return s["obj_pos"] + np.array([self.offset[0], self.offset[1], 0.0])

    def _grasp_yaw(self, s) -> float:
        return 0.0

    def _hover(self) -> float:
        return self.params.hover + 3 * self.offset[2]

    def _above(self, s) -> Goal:
        target = self._grasp_point(s) + np.array([0.0, 0.0, self._hover()])
        yaw = self._grasp_yaw(s)
        done = (np.linalg.norm(target - s["eef_pos"]) < 0.01
                and abs(wrap(yaw - gripper_yaw(s["eef_R"]))) < 0.08)
        return Goal(target, yaw, OPEN, done)

    def _descend(self, s) -> Goal:
        target = self._grasp_point(s)
        err = target - s["eef_pos"]
        done = abs(err[2]) < 0.008 and np.linalg.norm(err[:2]) < 0.012
        return Goal(target, self._grasp_yaw(s), OPEN, done, gated=True)

    def _grasp(self, s) -> Goal:
        # Hold where the descent ended, at the yaw reached, while the fingers close.
        return Goal(self.entry["eef_pos"], gripper_yaw(self.entry["eef_R"]), CLOSE,
                    done=self.steps + 1 >= self.params.grasp_steps)

    def _carry_yaw(self) -> float:
        return self.carry_yaw

    def _lift_z(self) -> float:
        return self.LIFT_Z

    def _lift(self, s) -> Goal:
        self.carry_yaw = gripper_yaw(self.entry["eef_R"])  # keep the yaw the grasp ended with
        target = np.array([*self.entry["eef_pos"][:2], self._lift_z()])
        reached = np.linalg.norm(target - s["eef_pos"]) < 0.015
        ending = reached or self.steps + 1 >= self._limit()
        dropped = s["obj_pos"][2] < self.RAISED_Z
        return Goal(target, self._carry_yaw(), CLOSE, done=reached,
                    next=self.PHASES[0][0] if (ending and dropped) else None)

    def _holding(self, s) -> bool:
        return s["obj_pos"][2] > self.RAISED_Z - 0.03

    def _release(self, s) -> Goal:
        return Goal(self.entry["eef_pos"], self._carry_yaw(), OPEN,
                    done=self.steps + 1 >= self.RELEASE_STEPS)

    def _retreat(self, s) -> Goal:
        return Goal(np.array([*self.entry["eef_pos"][:2], 1.10]), self._carry_yaw(), OPEN)

    def _hold(self, s) -> Goal:
        return Goal(self.entry["eef_pos"], self._carry_yaw(), CLOSE)


class LiftExpert(ScriptedExpert):
    """Above the cube (yaw = cube yaw mod 90 deg), gated descent, close, lift 20 cm, hold."""

    task = "Lift"
    PHASES = (("above", 100), ("descend", 150), ("grasp", 100), ("lift", 60), ("hold", 10**9))
    RAISED_Z = 0.845  # cube resting z is about 0.82; success is z > table (0.8) + 0.04

    def _grasp_yaw(self, s) -> float:
        return wrap(s["obj_yaw"], np.pi / 2)  # the cube looks the same every 90 deg

    def _lift_z(self) -> float:
        return self.entry["eef_pos"][2] + 0.20  # 20 cm above the grasp point


class CanExpert(ScriptedExpert):
    """Pick the can from above, carry it at z 1.05 to CAN_BIN_XY, lower, open, retreat."""

    task = "PickPlaceCan"
    PHASES = (("above", 100), ("descend", 150), ("grasp", 100), ("lift", 60), ("carry", 150),
              ("lower", 60), ("release", 10), ("retreat", 10**9))
    RAISED_Z, LIFT_Z, LOWER_Z, RELEASE_STEPS = 0.95, 1.05, 0.93, 10

    def _carry(self, s) -> Goal:
        if not self._holding(s):
            return Goal(s["eef_pos"], self._carry_yaw(), OPEN, done=True, next="above")
        target = np.array([*(CAN_BIN_XY + self.offset[:2]), self.LIFT_Z])
        return Goal(target, self._carry_yaw(), CLOSE, done=np.linalg.norm(target - s["eef_pos"]) < 0.015)

    def _lower(self, s) -> Goal:
        target = np.array([*(CAN_BIN_XY + self.offset[:2]), self.LOWER_Z])
        return Goal(target, self._carry_yaw(), CLOSE, done=abs(target[2] - s["eef_pos"][2]) < 0.01)


class SquareExpert(ScriptedExpert):
    """Grasp the nut by its handle, turn it to a reachable yaw, slide it over the peg, release."""

    task = "NutAssemblySquare"
    PHASES = (("above", 100), ("descend", 150), ("grasp", 100), ("lift", 60), ("rotate", 60),
              ("transport", 200), ("lower", 100), ("release", 15), ("retreat", 10**9))
    RAISED_Z, LIFT_Z, LOWER_Z, RELEASE_STEPS = 0.95, 1.05, 0.88, 15
    HANDLE = float(NUT_HANDLE[0])  # handle_site offset along the nut's x axis
    # Nut yaws that put the nut centre on the peg within the arm's reach; 0 (handle toward +x)
    # would need the eef at x of about 0.284, beyond where the arm stalls (about 0.26).
    PLACE_YAWS = (np.pi / 2, np.pi, -np.pi / 2)

    def _grasp_point(self, s) -> np.ndarray:
        along = self.HANDLE + self.offset[0]  # jitter slides the grasp along the handle
        return s["obj_pos"] + rot_z(s["obj_yaw"]) @ np.array([along, 0.0, 0.0])

    def _grasp_yaw(self, s) -> float:
        return wrap(s["obj_yaw"], np.pi)  # fingers close across the handle's 3.2 cm width

    def _rotate(self, s) -> Goal:
        # Turn the gripper by the nut's yaw error, both measured when the turn began.
        start = self.entry
        self.turn_to = min(self.PLACE_YAWS, key=lambda y: abs(wrap(y - start["obj_yaw"])))
        self.carry_yaw = gripper_yaw(start["eef_R"]) + wrap(self.turn_to - start["obj_yaw"])
        done = abs(wrap(self.turn_to - s["obj_yaw"])) < 0.05
        return Goal(self.entry["eef_pos"], self.carry_yaw, CLOSE, done=done)

    def _transport(self, s) -> Goal:
        if not self._holding(s):
            return Goal(s["eef_pos"], self._carry_yaw(), OPEN, done=True, next="above")
        # Closed loop on the nut centre, not the eef: the grasp point on the handle varies.
        miss = PEG_XY - s["obj_pos"][:2]
        target = np.array([*(s["eef_pos"][:2] + miss), self.LIFT_Z])
        return Goal(target, self._carry_yaw(), CLOSE, done=self.steps >= 20 and np.linalg.norm(miss) < 0.004)

    def _lower(self, s) -> Goal:
        miss = PEG_XY - s["obj_pos"][:2]
        target = np.array([*(s["eef_pos"][:2] + miss), self.LOWER_Z])
        return Goal(target, self._carry_yaw(), CLOSE, done=s["obj_pos"][2] < 0.90)


EXPERTS = {"Lift": LiftExpert, "PickPlaceCan": CanExpert, "NutAssemblySquare": SquareExpert}


def scripted_expert(task: str, params: ExpertParams | str | None = None, seed: int = 0, **overrides) -> ScriptedExpert:
    """The scripted expert of `task`; `params` is an ExpertParams or an EXPERT_PRESETS name, and
    keyword overrides change single knobs, e.g. scripted_expert("can", "okay", noise=0.2)."""
    task = resolve_task(task)
    if isinstance(params, str):
        if params not in EXPERT_PRESETS:
            raise ValueError(f"unknown operator {params!r}: choose one of {sorted(EXPERT_PRESETS)}")
        params = EXPERT_PRESETS[params]
    params = replace(params or ExpertParams(), **overrides)
    return EXPERTS[task](params, seed=seed)


# ---------------------------------------------------------------------------------------------
# Measuring an operator: `python -m romanflow_lite.sim.robosuite_tasks --episodes 10 --noise 0.1`


def rollout(env: RobosuiteTaskEnv, expert: ScriptedExpert, goal_id: int, seed: int = 0) -> dict:
    """Play one episode until the first success or the horizon: success, steps, grasp attempts."""
    expert.reset(seed)
    env.reset(goal_id)
    for t in range(env.horizon):
        _, _, success = env.step(expert.act(env))
        if success:
            break
    return {"success": success, "steps": t + 1, "attempts": expert.attempts}


def measure(task: str, episodes: int, operator: str = "better", first_goal: int = 0, **overrides) -> dict:
    """Success count, mean length of successes and env steps/s (expert included) of an operator."""
    import time
    from tqdm import tqdm

    env = make_env(task)
    expert = scripted_expert(task, operator, **overrides)
    start, runs = time.perf_counter(), []
    label = " ".join([env.task, operator] + [f"{k}={v}" for k, v in overrides.items()])
    for i in tqdm(range(episodes), desc=label, leave=False):
        runs.append(rollout(env, expert, goal_id=first_goal + i, seed=first_goal + i))
    seconds = time.perf_counter() - start
    env.close()
    wins = [r["steps"] for r in runs if r["success"]]
    return {"task": env.task, "operator": operator, **overrides, "successes": len(wins), "episodes": episodes,
            "mean_steps_success": float(np.mean(wins)) if wins else None,
            "regrasp_episodes": sum(r["attempts"] > 1 for r in runs),
            "steps_per_s": sum(r["steps"] for r in runs) / seconds}


def main(argv=None):
    import argparse
    import json

    parser = argparse.ArgumentParser(description="Success and speed of the scripted robosuite operators.")
    parser.add_argument("--tasks", nargs="+", default=list(SHORT_NAMES))
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--operator", default="better", choices=sorted(EXPERT_PRESETS))
    parser.add_argument("--noise", type=float, default=None, help="override the operator's action noise std")
    parser.add_argument("--first-goal", type=int, default=0, help="goal_id of the first episode")
    args = parser.parse_args(argv)
    overrides = {} if args.noise is None else {"noise": args.noise}
    for task in args.tasks:
        print(json.dumps(measure(task, args.episodes, args.operator, args.first_goal, **overrides)))


if __name__ == "__main__":
    main()
