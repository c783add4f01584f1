"""Mixed-quality offline datasets: scripted experts played by perturbed "operators".

    python -m romanflow_lite.sim.collect metaworld --scale smoke|lite|full [--tasks a,b] [--out FILE] [--force]
    python -m romanflow_lite.sim.collect robosuite [--tasks lift,can|all] --scale ... [--force]
    python -m romanflow_lite.sim.collect bench [--episodes 2] [--tasks a,b,...]

Why mixed quality. Offline RL can only beat cloning the data when the data holds good and bad
actions in similar states and the reward says which is which. So, like RoboMimic's multi-human
(MH) data, every episode is played by one *operator* drawn from a fixed mix:

| operator | share | what it does (k = the task's calibrated strength)                      |
|----------|-------|------------------------------------------------------------------------|
| clean    | 10 %  | the scripted expert, untouched                                          |
| gauss    | 15 %  | expert + N(0, sigma^2) on every action dim, sigma = 0.5 k (cap 2)       |
| eps      | 20 %  | at each step, with probability eps = 0.25 k (cap 1), a ~ U[-1, 1]^d       |
| sloppy   | 40 %  | random-action segments of U{10..40} steps; one starts with probability  |
|          |       | p = 0.03 k (cap 0.5) per step while none runs; expert steps in between  |
| miscal   | 15 %  | the expert sees object and goal positions shifted by one offset         |
|          |       | ~ N(0, s^2) per axis drawn per episode, s = 0.03 k m (cap 0.25 m)        |

The clean share is small on purpose (a prototype with 25 % clean episodes was beaten by
"clone the successful episodes", 0.64 against 0.38 success for plain cloning on 8 tasks), and most perturbation happens
*inside* episodes (eps, sloppy): good and bad segments share an episode, so only per-chunk
rewards, not episode labels, can tell them apart. Counts per task follow the shares exactly
(largest remainder) in a shuffled order.

Calibration. No fixed perturbation gives mixed success on every task (reach survives sigma 1,
assembly collapses at sigma 0.5; `environment.md`, "MetaWorld facts"). So each task gets one
strength multiplier k, found by a short bisection on log k over [1/8, 8]: each probe plays
`cal_episodes` perturbed episodes (the clean operator excluded) on training goal ids with the
same seeds at every probe (common random numbers, so success moves with k, not with luck) and
aims the perturbed success at (target - clean share) / (1 - clean share), which puts the task's
overall success near `target` (0.5) when the clean expert succeeds. The result is cached in
`<data dir>/<benchmark>_calibration.json` with every probe, and reused while the settings match.

Rewards. The RL reward is sparse: r = 1 and done = 1 at the first success step, where the
episode ends; an episode that reaches the time limit (200 MetaWorld / 500 robosuite steps) ends
with done = 0. The env's dense reward and the per-step success flag are stored for analysis
only: paired with done-at-success, dense reward makes a failure that hovers near the goal worth
more than a quick success, so it is never the RL reward here.

Episodes come from training goal ids only (MetaWorld 0..39, cycled); each records its operator,
goal id, seed, strength and the fraction of its steps that departed from the expert. Workers:
each task (robosuite: each slice of episodes) is one job of a multiprocessing pool.

This module knows the simulators (through the benchmark records) and the dataset format
(through data), and nothing of the models.
"""
from __future__ import annotations

import argparse
import errno
import json
import math
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
from tqdm.auto import tqdm

from ..base.files import project_path, read_json, write_json
from ..config import CollectConfig, check_scale
from .benchmarks import BENCHMARKS, METAWORLD, Benchmark, benchmark, of_dataset

GENERATOR_VERSION = "romanflow-collect-1"
EXIT_DISK_FULL = 3  # as the pipeline's

OPERATOR_MIX: dict[str, float] = {"clean": 0.10, "gauss": 0.15, "eps": 0.20, "sloppy": 0.40, "miscal": 0.15}
OPERATORS: tuple[str, ...] = tuple(OPERATOR_MIX)
BASE_PARAM: dict[str, float] = {"clean": 0.0, "gauss": 0.5, "eps": 0.25, "sloppy": 0.03, "miscal": 0.03}
PARAM_CAP: dict[str, float] = {"clean": 0.0, "gauss": 2.0, "eps": 1.0, "sloppy": 0.5, "miscal": 0.25}
SEGMENT_STEPS = (10, 40)          # sloppy random segments last U{10..40} steps
STRENGTH_RANGE = (1 / 8, 8.0)     # bracket of the strength bisection
CAL_TOLERANCE = 0.05              # a probe this close to the target ends the bisection


def check_count(name: str, value, minimum: int = 1) -> int:
    """`value` as an int if it is an integer >= minimum, else a ValueError naming `name`.

    Counts are never "0 means the default": a zero is a mistake said out loud.
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_config(cfg: CollectConfig) -> CollectConfig:
    """The counts of a CollectConfig: episodes, workers and probe sizes >= 1, probes >= 0
    (cal_iters = 0 is legitimate: no calibration, strength 1)."""
    for name, minimum in (("episodes_per_task", 1), ("workers", 1), ("cal_episodes", 1), ("cal_iters", 0)):
        check_count(f"CollectConfig.{name}", getattr(cfg, name), minimum)
    if not 0 < cfg.target_success < 1:
        raise ValueError(f"CollectConfig.target_success must be in (0, 1), got {cfg.target_success!r}")
    return cfg


# ----------------------------------------------------------------------------- operators

def operator_param(kind: str, strength: float) -> float:
    """The operator's own parameter (sigma, eps, p or s) at strength multiplier k."""
    check_operator(kind)
    if not (strength >= 0 and math.isfinite(strength)):
        raise ValueError(f"strength must be a finite number >= 0, got {strength!r}")
    return min(BASE_PARAM[kind] * strength, PARAM_CAP[kind])


def check_operator(kind: str) -> str:
    if kind not in OPERATOR_MIX:
        raise ValueError(f"unknown operator {kind!r}; operators are {', '.join(OPERATORS)}")
    return kind


def shift_positions(slices: Sequence[slice]) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """A mis-calibrated view: add the same 3-d offset to each position slice of a flat obs."""
    def see(obs: np.ndarray, offset: np.ndarray) -> np.ndarray:
        seen = np.array(obs, dtype=np.float64, copy=True)
        for s in slices:
            seen[s] += offset
        return seen
    return see


class Operator:
    """One episode's operator: the expert's action, perturbed the way `kind` prescribes.

    `expert` has `reset()` and `act(obs) -> action`; `see(obs, offset)` is how a mis-calibrated
    operator's offset enters what the expert observes. The expert is queried at every step,
    also inside random segments, so a stateful (phase-based) expert keeps its own clock.
    """

    def __init__(self, kind: str, param: float, expert, action_dim: int, rng: np.random.Generator,
                 see: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None):
        self.kind, self.param = check_operator(kind), float(param)
        if self.param < 0 or not math.isfinite(self.param):
            raise ValueError(f"operator {kind}: param must be finite and >= 0, got {param!r}")
        if kind == "miscal" and see is None:
            raise ValueError("operator miscal needs a `see(obs, offset)` function")
        self.expert, self.action_dim, self.rng, self.see = expert, int(action_dim), rng, see
        self.offset = np.zeros(3)
        self.segment_left = 0

    def reset(self) -> None:
        """Start an episode: reset the expert, end any segment, draw this episode's offset."""
        self.expert.reset()
        self.segment_left = 0
        self.offset = self.rng.normal(0.0, self.param, 3) if self.kind == "miscal" else np.zeros(3)

    def _random_action(self) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, self.action_dim)

    def act(self, obs) -> tuple[np.ndarray, bool]:
        """(action in [-1, 1] as float32, whether it departs from what the expert would do)."""
        seen = self.see(obs, self.offset) if self.kind == "miscal" else obs
        a = np.asarray(self.expert.act(seen), dtype=np.float64)
        perturbed = False
        if self.kind == "gauss" and self.param > 0:
            a, perturbed = a + self.rng.normal(0.0, self.param, self.action_dim), True
        elif self.kind == "eps" and self.rng.random() < self.param:
            a, perturbed = self._random_action(), True
        elif self.kind == "sloppy":
            if self.segment_left == 0 and self.rng.random() < self.param:
                self.segment_left = int(self.rng.integers(SEGMENT_STEPS[0], SEGMENT_STEPS[1] + 1))
            if self.segment_left > 0:
                self.segment_left -= 1
                a, perturbed = self._random_action(), True
        elif self.kind == "miscal":
            perturbed = self.param > 0
        return np.clip(a, -1.0, 1.0).astype(np.float32), perturbed


def assign_operators(n: int, rng: np.random.Generator, mix: dict[str, float] = OPERATOR_MIX) -> list[str]:
    """n operator labels whose counts follow `mix` exactly (largest remainder), shuffled."""
    if n < 0:
        raise ValueError(f"number of episodes must be >= 0, got {n}")
    names = list(mix)
    shares = np.array([mix[k] for k in names], dtype=np.float64)
    if (shares < 0).any() or shares.sum() <= 0:
        raise ValueError(f"operator mix must have non-negative shares with a positive sum, got {mix}")
    quota = n * shares / shares.sum()
    counts = np.floor(quota).astype(int)
    # hand the leftover episodes to the largest remainders (ties: the order of `mix`)
    for i in np.argsort(-(quota - counts), kind="stable")[: n - counts.sum()]:
        counts[i] += 1
    labels = [k for k, c in zip(names, counts) for _ in range(c)]
    rng.shuffle(labels)
    return labels


# ----------------------------------------------------------------------------- rewards

def sparse_reward(success) -> tuple[np.ndarray, np.ndarray]:
    """(rewards float32, dones uint8) of an episode that ends at its first success.

    r = 1 and done = 1 at the first success step, 0 elsewhere; an episode without success
    (a time-limit end) has done = 0 everywhere. Success before the last step is an error: the
    episode should have ended there.
    """
    s = np.asarray(success).astype(bool)
    if s.ndim != 1 or len(s) == 0:
        raise ValueError(f"success must be a non-empty 1-d array, got shape {s.shape}")
    rewards = np.zeros(len(s), np.float32)
    dones = np.zeros(len(s), np.uint8)
    if s.any():
        first = int(np.argmax(s))
        if first != len(s) - 1:
            raise ValueError(f"first success at step {first} but the episode runs to step {len(s) - 1}; "
                             "episodes must end at their first success")
        rewards[first], dones[first] = 1.0, 1
    return rewards, dones


# ----------------------------------------------------------------------------- episodes

@dataclass(frozen=True)
class EpisodeSpec:
    """Everything that fixes one generated episode (with the task's strength)."""

    task: str
    index: int          # episode number within its task (data) or probe set (calibration)
    operator: str
    goal_id: int
    seed: int


def episode_seed(seed: int, sim_code: int, task_index: int, stream: int, index: int) -> int:
    """A 32-bit seed per episode, from independent streams (0: data, 1: calibration)."""
    return int(np.random.SeedSequence([seed, sim_code, task_index, stream, index]).generate_state(1)[0])


def plan_episodes(sim: Benchmark, task: str, n: int, seed: int, stream: int = 0,
                  mix: dict[str, float] = OPERATOR_MIX) -> list[EpisodeSpec]:
    """n episode specs for `task`: operators per `mix`, training goal ids cycled, own seeds."""
    task_index = sim.tasks.index(task)
    rng = np.random.default_rng([seed, sim.code, task_index, stream])  # the shuffle's own stream
    operators = assign_operators(n, rng, mix)
    goals = sim.train_ids(n)
    return [EpisodeSpec(task, i, op, int(g), episode_seed(seed, sim.code, task_index, stream, i))
            for i, (op, g) in enumerate(zip(operators, goals))]


def rollout(env, operator: Operator, goal_id: int):
    """Play one episode until the first success or the env's horizon; returns (Episode, perturbed mask)."""
    from ..datasets import Episode
    obs = env.reset(goal_id)
    operator.reset()
    rows = {"obs": [], "next_obs": [], "actions": [], "dense": [], "success": [], "perturbed": []}
    for _ in range(env.horizon):
        action, perturbed = operator.act(obs)
        next_obs, dense, success = env.step(action)
        for key, value in zip(rows, (obs, next_obs, action, dense, success, perturbed)):
            rows[key].append(value)
        obs = next_obs
        if success:
            break
    success = np.asarray(rows["success"], np.uint8)
    rewards, dones = sparse_reward(success)
    episode = Episode(
        obs=env.obs_dict(np.stack(rows["obs"]).astype(np.float32)),
        next_obs=env.obs_dict(np.stack(rows["next_obs"]).astype(np.float32)),
        actions=np.stack(rows["actions"]).astype(np.float32),
        rewards=rewards, dones=dones, success=success,
        dense_rewards=np.asarray(rows["dense"], np.float32),
        attrs={},
    )
    return episode, np.asarray(rows["perturbed"], bool)


def play(sim: Benchmark, env, expert, spec: EpisodeSpec, strength: float):
    """Play `spec` with its operator at `strength`; the Episode carries its attrs."""
    param = operator_param(spec.operator, strength)
    op = Operator(spec.operator, param, expert, env.action_dim, np.random.default_rng(spec.seed),
                  shift_positions(sim.miscal_slices(spec.task)))
    episode, perturbed = rollout(env, op, spec.goal_id)
    episode.attrs.update(env=sim.name, task=spec.task, operator=spec.operator, goal_id=spec.goal_id,
                         seed=spec.seed, index=spec.index, strength=float(strength), operator_param=float(param),
                         perturbed_fraction=float(perturbed.mean()))
    return episode


# ----------------------------------------------------------------------------- calibration

def bisect_strength(measure: Callable[[float], float], target: float, iters: int,
                    lo: float = STRENGTH_RANGE[0], hi: float = STRENGTH_RANGE[1],
                    tol: float = CAL_TOLERANCE) -> tuple[float, list[tuple[float, float]]]:
    """Strength k with measure(k) near `target`, assuming success falls as k grows.

    Bisection on log k: probe the bracket's geometric midpoint, keep the half that still
    straddles the target. Stops early when a probe is within `tol`. Returns (k, probes).
    """
    if not 0 < lo < hi:
        raise ValueError(f"strength bracket must satisfy 0 < lo < hi, got ({lo}, {hi})")
    if iters < 0:
        raise ValueError(f"iters must be >= 0, got {iters}")
    a, b = math.log(lo), math.log(hi)
    probes: list[tuple[float, float]] = []
    for _ in range(iters):
        k = math.exp((a + b) / 2)
        s = float(measure(k))
        probes.append((k, s))
        if abs(s - target) <= tol:
            return k, probes
        if s > target:       # still too successful: perturb harder
            a = math.log(k)
        else:
            b = math.log(k)
    return math.exp((a + b) / 2), probes


def perturbed_target(target: float, mix: dict[str, float] = OPERATOR_MIX) -> float:
    """Success the perturbed operators must reach so the whole mix lands on `target`
    (taking the clean expert as always successful)."""
    if not 0 < target < 1:
        raise ValueError(f"target success must be in (0, 1), got {target}")
    clean = mix["clean"] / sum(mix.values())
    return max(0.0, (target - clean) / (1 - clean))


def calibration_settings(cfg: CollectConfig) -> dict:
    """What a cached strength depends on; a cache entry is reused only when all of it matches."""
    return dict(generator_version=GENERATOR_VERSION, target=cfg.target_success, seed=cfg.seed,
                episodes=cfg.cal_episodes, iters=cfg.cal_iters,
                mix=OPERATOR_MIX, base=BASE_PARAM, cap=PARAM_CAP, bracket=list(STRENGTH_RANGE))


# ----------------------------------------------------------------------------- worker jobs

_WORKER_CACHE: dict = {}   # per process: the last (benchmark, task) env and expert, reused


def _env_and_expert(sim: Benchmark, task: str):
    key = (sim.name, task)
    if key not in _WORKER_CACHE:
        for env, _ in _WORKER_CACHE.values():
            getattr(env, "close", lambda: None)()
        _WORKER_CACHE.clear()
        _WORKER_CACHE[key] = (sim.make_env(task), sim.make_expert(task))
    return _WORKER_CACHE[key]


def _calibrate_job(job: tuple) -> dict:
    sim_name, task, settings = job
    sim = benchmark(sim_name)
    env, expert = _env_and_expert(sim, task)
    perturbed_mix = {k: v for k, v in OPERATOR_MIX.items() if k != "clean"}
    specs = plan_episodes(sim, task, settings["episodes"], settings["seed"], stream=1, mix=perturbed_mix)
    steps, t0, c0 = 0, time.perf_counter(), time.process_time()

    def measure(k: float) -> float:
        nonlocal steps
        eps = [play(sim, env, expert, s, k) for s in specs]
        steps += sum(len(e.actions) for e in eps)
        return float(np.mean([e.success.any() for e in eps]))

    k, probes = bisect_strength(measure, perturbed_target(settings["target"]), settings["iters"])
    return dict(task=task, strength=k, probes=[[pk, ps] for pk, ps in probes],
                steps=steps, seconds=time.perf_counter() - t0, cpu_seconds=time.process_time() - c0)


def _generate_job(job: tuple) -> dict:
    sim_name, specs, strength = job
    sim = benchmark(sim_name)
    env, expert = _env_and_expert(sim, specs[0].task)
    t0, c0 = time.perf_counter(), time.process_time()
    episodes = [play(sim, env, expert, s, strength) for s in specs]
    return dict(task=specs[0].task, episodes=episodes, steps=sum(len(e.actions) for e in episodes),
                seconds=time.perf_counter() - t0, cpu_seconds=time.process_time() - c0)


def run_jobs(fn: Callable, jobs: list, workers: int, desc: str, unit_of: Callable[[tuple], int]) -> list[dict]:
    """Run `fn` over `jobs` on a pool of `workers` processes (in-process when workers <= 1),
    with a tqdm bar counted in `unit_of(job)` units (episodes)."""
    results = []
    with tqdm(total=sum(unit_of(j) for j in jobs), desc=desc, unit="ep", smoothing=0.05) as bar:
        if workers <= 1 or len(jobs) <= 1:
            for job in jobs:
                results.append(fn(job))
                bar.update(unit_of(job))
        else:
            # fork: workers inherit the imported modules (no re-import per job); they never render.
            # Results arrive as jobs finish (the bar moves even when an early job is slow).
            with mp.get_context("fork").Pool(min(workers, len(jobs))) as pool:
                for i, res in pool.imap_unordered(partial(_indexed, fn), enumerate(jobs)):
                    results.append(res)
                    bar.update(unit_of(jobs[i]))
    return results


def _indexed(fn: Callable, item: tuple):
    i, job = item
    return i, fn(job)


# ----------------------------------------------------------------------------- calibrate + generate

def calibrate(sim: Benchmark, tasks: Sequence[str], cfg: CollectConfig, cache_path: Path,
              recalibrate: bool = False) -> dict[str, dict]:
    """Per-task strength entries {task: {"strength", "probes", ...}}, from the cache when valid."""
    settings = calibration_settings(check_config(cfg))
    cache = {}
    if cache_path.exists() and not recalibrate:
        cached = read_json(cache_path)
        if cached.get("settings") == json.loads(json.dumps(settings)):
            cache = cached.get("tasks", {})
    missing = [t for t in tasks if t not in cache]
    if missing:
        if settings["iters"] == 0:  # no calibration asked for: strength 1 everywhere
            results = [dict(task=t, strength=1.0, probes=[], steps=0, seconds=0.0) for t in missing]
        else:
            jobs = [(sim.name, t, settings) for t in missing]
            results = run_jobs(_calibrate_job, jobs, cfg.workers, f"calibrate {sim.name}",
                               lambda j: j[2]["episodes"] * j[2]["iters"])
        for r in results:
            cache[r.pop("task")] = r
        write_json(cache_path, {"settings": settings, "tasks": cache})
    return {t: cache[t] for t in tasks}


def generate(sim: Benchmark, tasks: Sequence[str], episodes_per_task: int, strengths: dict[str, float],
             seed: int, workers: int, episodes_per_job: int | None = None) -> tuple[list, dict]:
    """Play every task's planned episodes; returns (episodes in task order, timing stats)."""
    check_count("episodes_per_task", episodes_per_task)
    check_count("workers", workers)
    jobs = []
    for task in tasks:
        specs = plan_episodes(sim, task, episodes_per_task, seed)
        size = episodes_per_job or max(1, len(specs))
        jobs += [(sim.name, specs[i:i + size], strengths[task]) for i in range(0, len(specs), size)]
    t0 = time.perf_counter()
    results = run_jobs(_generate_job, jobs, workers, f"generate {sim.name}", lambda j: len(j[1]))
    wall = time.perf_counter() - t0
    order = {t: i for i, t in enumerate(tasks)}
    episodes = sorted((e for r in results for e in r["episodes"]),
                      key=lambda e: (order[e.attrs["task"]], e.attrs["index"]))
    steps = sum(r["steps"] for r in results)
    busy = sum(r["seconds"] for r in results)
    cpu = sum(r["cpu_seconds"] for r in results)
    # steps per CPU-second is what a process gets on a core of its own: on a shared machine the
    # wall-clock rates fall with the load, this one does not (much)
    stats = dict(env_steps=steps, wall_seconds=wall, steps_per_second=steps / max(wall, 1e-9),
                 steps_per_second_per_process=steps / max(busy, 1e-9),
                 steps_per_cpu_second=steps / max(cpu, 1e-9), workers=workers)
    return episodes, stats


# ----------------------------------------------------------------------------- summaries

def success_table(episodes: Iterable) -> dict[str, dict[str, list[int]]]:
    """{task: {operator: [successes, episodes]}} plus an "all" column per task."""
    table: dict[str, dict[str, list[int]]] = {}
    for e in episodes:
        row = table.setdefault(e.attrs["task"], {})
        for col in (e.attrs["operator"], "all"):
            cell = row.setdefault(col, [0, 0])
            cell[0] += int(np.asarray(e.success).any())
            cell[1] += 1
    return table


def format_success_table(table: dict[str, dict[str, list[int]]]) -> str:
    """A plain-text table: one row per task plus a pooled row, one column per operator."""
    present = {c for row in table.values() for c in row}
    cols = [c for c in OPERATORS if c in present] + sorted(present - set(OPERATORS) - {"all"}) + ["all"]
    pooled = {c: [sum(row.get(c, [0, 0])[i] for row in table.values()) for i in (0, 1)] for c in cols}
    width = max([len(t) for t in table] + [8])
    lines = [f"{'task':<{width}} " + " ".join(f"{c:>11}" for c in cols)]
    for task, row in list(table.items()) + [("ALL TASKS", pooled)]:
        cells = []
        for c in cols:
            s, n = row.get(c, [0, 0])
            cells.append(f"{s / n:5.2f} ({n:3d})" if n else f"{'-':>11}")
        lines.append(f"{task:<{width}} " + " ".join(cells))
    return "\n".join(lines)


def summary_rows(episodes: Iterable, benchmark: str, group_of: dict[str, str] | None = None) -> list[dict]:
    """One row per (task, operator) and per task ("all"): counts, success, lengths, perturbation."""
    groups: dict[tuple[str, str], list] = {}
    for e in episodes:
        for op in (e.attrs["operator"], "all"):
            groups.setdefault((e.attrs["task"], op), []).append(e)
    tasks = list(dict.fromkeys(task for task, _ in groups))
    rank = {**{op: i for i, op in enumerate(OPERATORS)}, "all": 99}   # other labels (robomimic) in between
    rows = []
    for (task, op), eps in sorted(groups.items(), key=lambda kv: (tasks.index(kv[0][0]), rank.get(kv[0][1], 50))):
        lengths = np.array([len(e.actions) for e in eps])
        succ = np.array([np.asarray(e.success).any() for e in eps])
        rows.append(dict(
            benchmark=benchmark, task=task, group=(group_of or {}).get(task, ""), operator=op,
            episodes=len(eps), successes=int(succ.sum()), success_rate=round(float(succ.mean()), 4),
            mean_length=round(float(lengths.mean()), 1),
            mean_success_length=round(float(lengths[succ].mean()), 1) if succ.any() else "",
            steps=int(lengths.sum()),
            perturbed_fraction=round(float(np.mean([e.attrs.get("perturbed_fraction", 0.0) for e in eps])), 4),
            strength=round(float(np.mean([e.attrs.get("strength", 0.0) for e in eps])), 4)))
    return rows


def replay(env, goal_id: int, actions: np.ndarray, frames_at: Iterable[int] = ()):
    """Re-execute stored actions from goal `goal_id`: (next observations, success flags, frames).

    MetaWorld is deterministic given the goal variation, so this reproduces a stored episode
    exactly (a check of the data, and how notebook 00 renders frames without storing images).
    `frames_at` lists the steps to render, 0 being the initial state (env built with render=True).
    """
    want = set(int(t) for t in frames_at)
    env.reset(goal_id)
    obs, success, frames = [], [], []
    if 0 in want:
        frames.append(env.render())
    for t, a in enumerate(np.asarray(actions), start=1):
        o, _, s = env.step(a)
        obs.append(o)
        success.append(s)
        if t in want:
            frames.append(env.render())
    return np.stack(obs), np.asarray(success, np.uint8), frames


# ----------------------------------------------------------------------------- one benchmark

def dataset_path(data_dir, scale: str, name: str) -> Path:
    """Where dataset `name` ("metaworld", "robosuite/lift") lives: data/<scale>/<record's file>."""
    check_scale(scale)
    record, task = of_dataset(name)
    return project_path(data_dir) / scale / record.dataset_file(task)


def dataset_tasks(name: str, cfg: CollectConfig) -> list[str]:
    """The tasks in dataset `name`: its one task, or the config's (all of the benchmark's if ())."""
    record, task = of_dataset(name)
    return [task] if task else [record.canonical(t) for t in cfg.tasks] or list(record.tasks)


def existing_dataset(data_dir, scale: str, name: str) -> Path:
    """The path of notebook 00's dataset `name`, its observation layout checked against today's
    records; a FileNotFoundError saying how to make it if it is missing (nothing is generated
    here: a training or evaluation never starts a data generation of its own)."""
    path = dataset_path(data_dir, scale, name)
    record, task = of_dataset(name)
    if not path.exists():
        raise FileNotFoundError(
            f"{path}: no dataset {name!r} at scale {scale}; run notebook 00 first (same DATA_DIR and "
            f"SCALE), or: python -m romanflow_lite.sim.collect {record.name} --scale {scale} "
            f"--data-dir {data_dir}" + (f" --tasks {task}" if task else ""))
    check_obs_layout(path, record, [task] if task else list(record.tasks))
    return path


def collect(name: str, tasks: Sequence[str], episodes_per_task: int, cfg: CollectConfig, out,
            scale: str, force: bool = False, recalibrate: bool = False, quiet: bool = False) -> dict:
    """Calibrate (or load the cache), generate, write `out` atomically; returns a report dict.

    `name` is the benchmark; `cfg` its CollectConfig (`benchmark(name).config(CollectConfig, scale)`).
    An existing `out` is left alone unless `force`: the report then comes from its manifest.
    """
    check_count("episodes_per_task", episodes_per_task)
    check_config(cfg)
    out = Path(out)
    sim = benchmark(name)
    if out.exists() and not force:
        from ..datasets import load_dataset
        check_existing(out, sim, tasks, episodes_per_task, cfg.seed)
        ds = load_dataset(out)
        report = dict(out=str(out), skipped=True, table=success_table(ds.episodes))
        if not quiet:
            print(f"{out} exists (use --force to regenerate)")
            print(format_success_table(report["table"]))
        return report
    tasks = [sim.canonical(t) for t in tasks]
    t0 = time.perf_counter()
    cal = calibrate(sim, tasks, cfg, out.parent / f"{sim.name}_calibration.json", recalibrate)
    cal_seconds = time.perf_counter() - t0
    strengths = {t: cal[t]["strength"] for t in tasks}
    # one dataset per task (robosuite): few, slow episodes, so jobs of 5 keep both workers busy
    per_job = 5 if sim.per_task else None
    episodes, stats = generate(sim, tasks, episodes_per_task, strengths, cfg.seed, cfg.workers, per_job)
    attrs = dict(env=sim.name, env_args=json.dumps(sim.env_args(tasks)),
                 generator_version=GENERATOR_VERSION, scale=scale, seed=cfg.seed,
                 tasks=json.dumps(list(tasks)), operator_mix=json.dumps(OPERATOR_MIX),
                 operator_base_param=json.dumps(BASE_PARAM), operator_param_cap=json.dumps(PARAM_CAP),
                 strengths=json.dumps(strengths), target_success=cfg.target_success,
                 reward="sparse: 1 and done at the first success, episode ends there; time limit: done 0")
    from ..datasets import write_dataset
    manifest = write_dataset(out, episodes, attrs)
    table = success_table(episodes)
    report = dict(out=str(out), skipped=False, table=table, strengths=strengths,
                  calibration_seconds=cal_seconds, calibration_steps=sum(c.get("steps", 0) for c in cal.values()),
                  calibration_cpu_seconds=sum(c.get("cpu_seconds", 0.0) for c in cal.values()),
                  total_seconds=time.perf_counter() - t0, manifest=manifest, **stats)
    if not quiet:
        print(f"wrote {out}: {len(episodes)} episodes, {stats['env_steps']} env steps")
        print(format_success_table(table))
        print(f"generation: {stats['steps_per_second']:.0f} env steps/s with {stats['workers']} workers "
              f"({stats['steps_per_second_per_process']:.0f} per process, {stats['steps_per_cpu_second']:.0f} "
              f"per CPU-second), {stats['wall_seconds']:.1f} s; "
              f"calibration {cal_seconds:.1f} s; total {report['total_seconds']:.1f} s")
    return report


def collect_benchmark(name: str, cfg: CollectConfig, data_dir, scale: str, tasks: Sequence[str] | None = None,
                      force: bool = False, recalibrate: bool = False, out=None, quiet: bool = False) -> dict:
    """Every dataset of benchmark `name` at `scale` (`tasks`: default the config's); {dataset: report}.

    A per-task benchmark (robosuite) gets one file per task; the tasks still to generate are then
    calibrated side by side first (one pool job each), since each file is generated on its own.
    """
    check_config(cfg)
    sim = benchmark(name)
    tasks = [sim.canonical(t) for t in (tasks or cfg.tasks)] or list(sim.tasks)
    if not sim.per_task:
        path = Path(out) if out else dataset_path(data_dir, scale, sim.name)
        return {sim.name: collect(sim.name, tasks, cfg.episodes_per_task, cfg, path, scale, force,
                                  recalibrate, quiet)}
    names = sim.dataset_names(tasks)
    if out and len(names) > 1:
        raise ValueError(f"out={out} names one file: give a single task of {sim.name}")
    outs = {n: Path(out) if out else dataset_path(data_dir, scale, n) for n in names}
    todo = [t for t, n in zip(tasks, names) if force or not outs[n].exists()]
    if len(todo) > 1:
        calibrate(sim, todo, cfg, outs[names[0]].parent / f"{sim.name}_calibration.json", recalibrate)
        recalibrate = False
    cfgs = {t: sim.for_task(cfg, scale, t) for t in tasks}   # e.g. Square's own episode count
    return {n: collect(sim.name, [t], cfgs[t].episodes_per_task, cfgs[t], outs[n], scale, force, recalibrate,
                       quiet) for t, n in zip(tasks, names)}


def check_obs_layout(out: Path, sim: Benchmark, tasks: Sequence[str]) -> None:
    """Refuse a generated dataset whose observation keys or widths are not what the envs give
    now (e.g. Square's state before its grasp geometry was added): a policy trained on it would
    fail on the first evaluation step."""
    from ..datasets import DataError, manifest_path
    mpath = manifest_path(out)
    if not mpath.exists():
        return
    have = read_json(mpath).get("obs_keys")
    want = sim.obs_shapes(sim.canonical(tasks[0]))
    if have is not None and have != want:
        raise DataError(f"{out}: observation {have}, but the {sim.name} envs now give {want}; the file "
                        "was generated by an older version: regenerate it with --force (force=True)")


def check_existing(out: Path, sim: Benchmark, tasks: Sequence[str], episodes_per_task: int,
                   seed: int) -> None:
    """Refuse to reuse a dataset made with other settings (its manifest says which)."""
    from ..datasets import DataError, manifest_path
    mpath = manifest_path(out)
    if not mpath.exists():
        return  # a file without a manifest (e.g. a real robomimic file) is the user's choice
    check_obs_layout(out, sim, tasks)
    manifest = read_json(mpath)
    attrs = manifest.get("attrs", {})
    want = sorted(sim.canonical(t) for t in tasks)
    have = sorted(manifest.get("per_task", {}))
    counts = sorted({v["episodes"] for v in manifest.get("per_task", {}).values()})
    diff = []
    if attrs.get("env") != sim.name:
        diff.append(f"env {attrs.get('env')!r} != {sim.name!r}")
    if attrs.get("seed") != seed:
        diff.append(f"seed {attrs.get('seed')!r} != {seed!r}")
    if attrs.get("generator_version") != GENERATOR_VERSION:
        diff.append(f"generator_version {attrs.get('generator_version')!r} != {GENERATOR_VERSION!r}")
    if have != want:
        diff.append(f"tasks {have[:4]}... ({len(have)}) != requested {want[:4]}... ({len(want)})")
    if counts != [episodes_per_task]:
        diff.append(f"episodes per task {counts} != {episodes_per_task}")
    if diff:
        raise DataError(f"{out}: exists but was made with other settings ({'; '.join(diff)}); "
                        "use --force (force=True) to regenerate it, or another --out")


def bench(tasks: Sequence[str], episodes: int, strength: float = 1.0, workers: Sequence[int] = (1, 2),
          seed: int = 0) -> list[dict]:
    """Generation throughput (env steps/s incl. the operator) at a fixed strength, per worker count."""
    check_count("episodes", episodes)
    for w in workers:
        check_count("workers", w)
    tasks = [METAWORLD.canonical(t) for t in tasks]
    rows = []
    for w in workers:
        _, stats = generate(METAWORLD, tasks, episodes, {t: strength for t in tasks}, seed, w)
        rows.append(dict(tasks=len(tasks), episodes_per_task=episodes, **stats))
    return rows


# ----------------------------------------------------------------------------- CLI

def _count_arg(text: str) -> int:
    """argparse type of --episodes / --workers: an integer >= 1 (argparse names the option)."""
    try:
        value = int(text)
    except ValueError:
        value = 0  # not an integer: the same message
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


def _counts_arg(text: str) -> list[int]:
    """argparse type of bench --workers: comma-separated integers >= 1."""
    return [_count_arg(part) for part in text.split(",")]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m romanflow_lite.sim.collect", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for name, record in BENCHMARKS.items():
        q = sub.add_parser(name, help=f"generate the {record.title} dataset(s)")
        q.add_argument("--scale", default="lite")
        q.add_argument("--out", default=None, help="dataset file (default data/<scale>/...)")
        q.add_argument("--data-dir", default="data")
        q.add_argument("--episodes", type=_count_arg, default=None, help="episodes per task (default: scale preset)")
        q.add_argument("--workers", type=_count_arg, default=None, help="processes (default: scale preset)")
        q.add_argument("--force", action="store_true", help="overwrite an existing dataset")
        q.add_argument("--recalibrate", action="store_true", help="ignore the cached strengths")
        q.add_argument("--tasks", "--task", default=None,
                       help="comma-separated tasks (default: the scale preset; 'all': every task)")
    b = sub.add_parser("bench", help="generation throughput in env steps/s (MetaWorld)")
    b.add_argument("--tasks", default=None, help="comma-separated tasks (default: all 50)")
    b.add_argument("--episodes", type=_count_arg, default=2)
    b.add_argument("--strength", type=float, default=1.0)
    b.add_argument("--workers", type=_counts_arg, default=[1, 2], help="worker counts to time, e.g. 1,2")
    b.add_argument("--out", default=None, help="also write the rows as JSON here")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """The CLI. Bad arguments exit with status 2 (argparse), other errors in the input (a
    ValueError or DataError, or a file that cannot be read or written) with status 1, a full
    disk with status 3 (EXIT_DISK_FULL); each prints one `...: error: ...` line, no traceback."""
    args = _parser().parse_args(argv)
    try:
        if args.cmd == "bench":
            _bench_cli(args)
        else:
            scale = check_scale(args.scale)
            sim = benchmark(args.cmd)
            # None means "the scale preset"; a 0 never gets here (argparse refuses it)
            over = {k: v for k, v in (("workers", args.workers), ("episodes_per_task", args.episodes))
                    if v is not None}
            if args.tasks:
                over["tasks"] = tuple(sim.tasks) if args.tasks == "all" else tuple(args.tasks.split(","))
            cfg = sim.config(CollectConfig, scale, **over)
            collect_benchmark(sim.name, cfg, args.data_dir, scale, force=args.force,
                              recalibrate=args.recalibrate, out=args.out)
    except OSError as e:
        if e.errno in (errno.ENOSPC, errno.EDQUOT):  # the pipeline's status for a full disk, too
            print(f"collect: error: disk full: cannot write {e.filename or 'the dataset'} ({e.strerror})",
                  file=sys.stderr)
            raise SystemExit(EXIT_DISK_FULL) from None
        raise SystemExit(f"collect: error: {e}") from None
    except ValueError as e:
        raise SystemExit(f"collect: error: {e}") from None
    return 0


def _bench_cli(args) -> None:
    tasks = args.tasks.split(",") if args.tasks else list(METAWORLD.tasks)
    rows = bench(tasks, args.episodes, args.strength, args.workers)
    for r in rows:
        print(f"workers {r['workers']}: {r['env_steps']} env steps in {r['wall_seconds']:.1f} s = "
              f"{r['steps_per_second']:.0f} steps/s ({r['steps_per_second_per_process']:.0f} per process, "
              f"{r['steps_per_cpu_second']:.0f} per CPU-second)")
    if args.out:
        write_json(args.out, rows)


if __name__ == "__main__":
    sys.exit(main())
