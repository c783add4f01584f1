"""Batched evaluation rollouts: any policy, many envs at once, on held-out layouts.

Protocol (the paper's evaluation, state-based). A policy is any callable

    policy(obs: (N, obs_dim) float32, task_ids: (N,) int) -> actions (N, H, action_dim)

called once per chunk for all envs that need a new chunk; the whole chunk of H actions is
executed before the policy is asked again (no replanning inside a chunk). An episode ends at
its first success (counted as success: "success at any step") or at the env's horizon
(MetaWorld 200 steps, robosuite 500), which is a failure. Task ids are the task's index in
its benchmark record's `tasks` (`sim/benchmarks.py`).

Layouts. Every episode gets its own held-out layout from the record's `eval_ids` (MetaWorld:
goal variations 40, 41, ..., never the training ids 0-39; robosuite: placements 40 + k, below
the training placements from 10000), one distinct id per episode: MetaWorld resets are fixed by
the goal id alone, so a repeated id would replay the same episode under a deterministic policy.
Noise. A policy with `episode_keys = True` (il.policy_fn's) is called as
`policy(obs, task_ids, keys=keys)`, keys (N, 2) the [episode index, chunk index within the
episode] of each row; it draws each row's noise from a generator of (seed, task, episode, chunk)
(`noise.EpisodeNoise`), so an episode gets the same noise in any batch (alone, with a subset of
its tasks, or with another number of envs) and the same actions up to a matrix product's
rounding at another batch size. `seed` also seeds Python's, numpy's and (if
imported) torch's global generators once at the start of the call, so a policy that uses them
gives the same numbers for the same seed, task list and batch layout.

Processes. The envs may live in worker processes (`make_env_pool(..., workers=W)`, an
`EnvProcesses` of `sim/env_processes.py`) while the policy, the episode queue and the batch stay
here: the same loop drives both, so the episodes are the same ones with any number of workers.

The per-task counts an evaluation returns go into the results schema of `base/results.py`.
"""
from __future__ import annotations

import argparse
import random
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from . import mt50
from .benchmarks import METAWORLD, of_task
from .env_processes import EnvProcesses, LocalEnvs
from .. import series
from ..base.files import write_json

Policy = Callable[[np.ndarray, np.ndarray], np.ndarray]


# ----------------------------------------------------------------------------- rollouts

@dataclass
class EvalRun:
    """What one `evaluate` call measured.

    counts: {task: {"successes", "episodes"}} (the results-schema leaf);
    episodes: one record per episode (task, goal_id, success, first success step or None, steps);
    frames: {(task, episode_index): (T+1, H, W, 3) uint8} for the recorded episodes;
    env_steps and wall_s: total env steps and seconds (throughput = env_steps / wall_s).
    """

    benchmark: str            # the record's name
    seed: int
    chunk: int
    counts: dict = field(default_factory=dict)
    episodes: list = field(default_factory=list)
    frames: dict = field(default_factory=dict)
    env_steps: int = 0
    wall_s: float = 0.0
    policy_calls: int = 0


def envs_per_task(n_tasks: int, episodes_per_task: int, max_envs: int) -> int:
    """Env instances per task of a pool: max(1, min(episodes, max_envs // n_tasks))."""
    return max(1, min(episodes_per_task, max_envs // n_tasks))


def make_env_pool(tasks: Sequence[str], episodes_per_task: int, max_envs: int = 50,
                  render: bool = False, size: int = 224, workers: int = 1):
    """`envs_per_task` envs of each task, which play that task's episodes in turn. Build it
    once to reuse across methods and seeds.

    workers <= 1: {task: [TaskEnv, ...]} in this process; workers > 1: an `EnvProcesses` whose
    min(workers, envs) worker processes hold them (no rendering; close it when done)."""
    per_task = envs_per_task(len(tasks), episodes_per_task, max_envs)
    names = [of_task(t).canonical(t) for t in tasks]
    if min(workers, per_task * len(names)) > 1:
        if render:
            raise ValueError(f"make_env_pool: render=True needs in-process envs (workers=1), "
                             f"got workers={workers}")
        return EnvProcesses({t: per_task for t in names}, workers)
    return {t: [of_task(t).make_env(t, render=render, size=size) for _ in range(per_task)] for t in names}


def close_pool(envs) -> None:
    """Close a pool of `make_env_pool`: the workers of an EnvProcesses, or each env of a dict."""
    if isinstance(envs, EnvProcesses):
        envs.close()
        return
    for task_envs in envs.values():
        for env in task_envs:
            getattr(env, "close", lambda: None)()


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    if "torch" in sys.modules:  # evaluation itself never needs torch; seed it if the policy uses it
        sys.modules["torch"].manual_seed(seed)


def _check_chunk(actions, n: int, chunk: int, action_dim: int) -> np.ndarray:
    a = np.asarray(actions, dtype=np.float32)
    if a.shape != (n, chunk, action_dim):
        raise ValueError(f"policy returned actions of shape {a.shape}; expected (N, H, action_dim) = "
                         f"({n}, {chunk}, {action_dim}) for {n} live envs and chunk={chunk}")
    if not np.isfinite(a).all():
        raise ValueError("policy returned NaN or Inf actions")
    return a


def evaluate(policy: Policy, tasks: Sequence[str], episodes_per_task: int, goal_ids=None,
             seed: int = 0, chunk: int = 5, max_envs: int = 50, render: bool = False,
             render_episodes: int = 1, size: int = 224, envs: Mapping[str, list] | EnvProcesses | None = None,
             progress: bool = True, max_steps: int | None = None, workers: int = 1) -> EvalRun:
    """Roll `policy` out on every task for `episodes_per_task` episodes, many envs at once.

    goal_ids: None -> the benchmark record's `eval_ids(episodes_per_task)`; or a list used for
        every task (cycled if shorter than episodes_per_task).
    max_envs: at most this many envs are stepped together; each task gets
        max(1, min(episodes, max_envs // n_tasks)) env instances that play its episodes in turn.
    render: record the first `render_episodes` episodes of each task (frame after reset and
        after every step) into `EvalRun.frames`.
    envs: optional pre-built pool to reuse (e.g. across seeds): {task: [TaskEnv, ...]}, or the
        `EnvProcesses` of `make_env_pool(..., workers=W)`, which steps its envs in W processes
        to exactly the same episodes (no rendering). Envs must be built with render=True when
        render is requested.
    max_steps: end episodes after this many steps (a failure, like the env's own horizon,
        whichever comes first); None: the env's horizon. Only the smoke scale shortens them.
    workers: processes of the pool built here when `envs` is None (closed at the end).
    """
    if not tasks:
        raise ValueError("evaluate: tasks is empty")
    if max_steps is not None and not (isinstance(max_steps, int) and max_steps >= 1):
        raise ValueError(f"evaluate: max_steps must be None or an integer >= 1, got {max_steps!r}")
    if episodes_per_task < 1 or chunk < 1 or max_envs < 1:
        raise ValueError(f"evaluate: episodes_per_task={episodes_per_task}, chunk={chunk} and "
                         f"max_envs={max_envs} must all be >= 1")
    benchmarks = {of_task(t).name: of_task(t) for t in tasks}
    if len(benchmarks) != 1:
        raise ValueError(f"evaluate: tasks mix benchmarks {sorted(benchmarks)}; evaluate one at a time")
    (benchmark,) = benchmarks.values()
    tasks = [benchmark.canonical(t) for t in tasks]
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"evaluate: tasks contains duplicates: {tasks}")
    goal_ids = benchmark.eval_ids(episodes_per_task) if goal_ids is None else list(goal_ids)
    if not goal_ids:
        raise ValueError("evaluate: goal_ids is empty")
    if len(goal_ids) < episodes_per_task:
        goal_ids = [goal_ids[i % len(goal_ids)] for i in range(episodes_per_task)]
    if render and isinstance(envs, EnvProcesses):
        raise ValueError("evaluate: render=True renders in this process only; pass envs built with "
                         "make_env_pool(..., render=True, workers=1)")

    own = envs is None
    if own:
        envs = make_env_pool(tasks, episodes_per_task, max_envs, render, size, workers)
    try:
        return _run(policy, benchmark, tasks, episodes_per_task, goal_ids, seed, chunk, render,
                    render_episodes, envs if isinstance(envs, EnvProcesses) else LocalEnvs(envs),
                    progress, max_steps)
    finally:
        if own:
            close_pool(envs)


def _run(policy, benchmark, tasks, episodes_per_task, goal_ids, seed, chunk, render, render_episodes,
         envs: LocalEnvs | EnvProcesses, progress, max_steps) -> EvalRun:
    """`evaluate`'s loop on a checked setup: the same for envs in this process or in workers."""
    from tqdm.auto import tqdm

    missing = [t for t in tasks if not envs.sizes.get(t)]
    if missing:
        raise ValueError(f"evaluate: the envs pool has no env for task(s) {missing}; "
                         f"it covers {sorted(envs.sizes)}")
    pool = [(t, k) for t in tasks for k in range(envs.sizes[t])]  # slots, in batch order
    info = [envs.info(slot) for slot in pool]
    if render and not all(i.render_enabled for i in info):
        raise ValueError("evaluate: render=True needs envs built with render=True")
    action_dim = info[0].action_dim
    last = [min(i.horizon, max_steps or i.horizon) for i in info]  # an episode's final step
    queue = {t: list(range(episodes_per_task)) for t in tasks}  # episode indices still to play
    ids = {t: benchmark.task_id(t) for t in tasks}
    keyed = bool(getattr(policy, "episode_keys", False))

    seed_everything(seed)
    run = EvalRun(benchmark=benchmark.name, seed=seed, chunk=chunk,
                  counts={t: {"successes": 0, "episodes": 0} for t in tasks})
    state: list[dict | None] = [None] * len(pool)  # per env: the running episode, or None
    bar = tqdm(total=len(tasks) * episodes_per_task, desc="evaluate", disable=not progress, leave=False)
    t0 = time.perf_counter()
    while True:
        # Chunk boundary: idle envs take the next episode of their task.
        starts = []
        for i, (task, _) in enumerate(pool):
            if state[i] is None and queue[task]:
                k = queue[task].pop(0)
                state[i] = dict(k=k, obs=None, t=0, calls=0,
                                frames=[] if render and k < render_episodes else None)
                starts.append(i)
        if starts:
            first = envs.reset([(pool[i], goal_ids[state[i]["k"]]) for i in starts],
                               _recorded(pool, state, starts))
            for i, obs in zip(starts, first):
                state[i]["obs"] = obs
        live = [i for i in range(len(pool)) if state[i] is not None]
        if not live:
            break
        obs = np.stack([state[i]["obs"] for i in live]).astype(np.float32)
        task_ids = np.array([ids[pool[i][0]] for i in live], dtype=np.int64)
        if keyed:  # (episode, chunk) of each row: its noise does not depend on the batch
            keys = np.array([[state[i]["k"], state[i]["calls"]] for i in live], dtype=np.int64)
            actions = policy(obs, task_ids, keys=keys)
        else:
            actions = policy(obs, task_ids)
        actions = _check_chunk(actions, len(live), chunk, action_dim)
        run.policy_calls += 1
        for i in live:
            state[i]["calls"] += 1
        # the whole chunk, unless the episode ends inside it
        played = envs.play([(pool[i], actions[row], last[i] - state[i]["t"]) for row, i in enumerate(live)],
                           _recorded(pool, state, live))
        for i, p in zip(live, played):
            st = state[i]
            st["obs"] = p.obs
            st["t"] += p.steps
            run.env_steps += p.steps
            if p.success or st["t"] >= last[i]:
                _finish(run, pool[i][0], goal_ids[st["k"]], st, p.success, st["t"])
                state[i] = None
                bar.update(1)
    run.wall_s = time.perf_counter() - t0
    bar.close()
    run.episodes.sort(key=lambda r: (tasks.index(r["task"]), r["episode"]))
    return run


def _recorded(pool: list, state: list, rows: list) -> dict:
    """{slot: its episode's frame list} for the envs among `rows` that record their episode."""
    return {pool[i]: state[i]["frames"] for i in rows if state[i]["frames"] is not None}


def _finish(run: EvalRun, task: str, goal_id: int, st: dict, success: bool, steps: int) -> None:
    run.counts[task]["episodes"] += 1
    run.counts[task]["successes"] += int(success)
    run.episodes.append(dict(task=task, episode=st["k"], goal_id=int(goal_id), success=bool(success),
                             first_success_step=steps if success else None, steps=steps))
    if st["frames"] is not None:
        run.frames[(task, st["k"])] = np.stack(st["frames"])


def outcomes(run: EvalRun) -> dict[str, str]:
    """{task: one character per episode in episode order, "1" a success, "0" a failure}: the
    evaluation log's per-episode record, compared episode by episode by the reference check."""
    out: dict[str, list[str]] = {}
    for r in sorted(run.episodes, key=lambda r: r["episode"]):
        out.setdefault(r["task"], []).append("1" if r["success"] else "0")
    return {t: "".join(v) for t, v in out.items()}


# ----------------------------------------------------------------------------- sanity policies

def random_policy(action_dim: int, chunk: int, seed: int = 0) -> Policy:
    """Uniform random actions in [-1, 1]^d, from its own generator (a lower bound row)."""
    rng = np.random.default_rng(seed)

    def policy(obs, task_ids):
        return rng.uniform(-1.0, 1.0, size=(len(obs), chunk, action_dim)).astype(np.float32)
    return policy


def zero_policy(action_dim: int, chunk: int) -> Policy:
    """All-zero actions: the trivial policy of the throughput benchmark."""
    def policy(obs, task_ids):
        return np.zeros((len(obs), chunk, action_dim), np.float32)
    return policy


# ----------------------------------------------------------------------------- benchmark CLI

def _raw_loop(task_envs: Sequence, steps: int, goal_id: int) -> float:
    """Steps/s of the plain metaworld envs (under the TaskEnvs), zero actions, one reset each,
    no harness and no wrapper: the ceiling the harness is measured against."""
    raw = []
    for e in task_envs:
        e._set_goal(goal_id)
        raw.append(e.env)
    a = np.zeros(METAWORLD.action_dim, np.float32)
    t0 = time.perf_counter()
    for e in raw:
        e.reset()
    for _ in range(steps):
        for e in raw:
            e.step(a)
    wall = time.perf_counter() - t0
    return steps * len(raw) / wall


def bench(n_tasks: int = 50, repeats: int = 3, chunk: int = 5) -> dict:
    """Raw env step rate vs harness throughput at one env per task, zero policy, 200 steps."""
    tasks = list(METAWORLD.tasks[:n_tasks])
    for t in tasks:
        mt50.goal_rand_vecs(t)  # build the goal cache outside the timings
    pool = {t: [METAWORLD.make_env(t)] for t in tasks}
    policy = zero_policy(METAWORLD.action_dim, chunk)
    raw, harness = [], []
    for _ in range(repeats):  # interleaved, so drifts in machine load hit both alike
        raw.append(_raw_loop([pool[t][0] for t in tasks], METAWORLD.horizon, METAWORLD.eval_ids(1)[0]))
        run = evaluate(policy, tasks, 1, goal_ids=METAWORLD.eval_ids(1), chunk=chunk,
                       max_envs=len(tasks), envs=pool, progress=False)
        harness.append(run.env_steps / run.wall_s)
    r, h = float(np.median(raw)), float(np.median(harness))
    return dict(envs=len(tasks), chunk=chunk, repeats=repeats, raw_steps_per_s=r, harness_steps_per_s=h,
                overhead_pct=100.0 * (1 - h / r), raw_all=raw, harness_all=harness)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m romanflow_lite.sim.rollout")
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("bench", help="harness overhead vs raw env step rate (zero policy)")
    b.add_argument("--envs", type=int, default=50, help="number of MT50 tasks, one env each")
    b.add_argument("--repeats", type=int, default=3)
    b.add_argument("--chunk", type=int, default=5)
    b.add_argument("--out", default=None, help="optional JSON file for the numbers")
    e = sub.add_parser("expert", help="sanity rows: MetaWorld's experts and a random policy")
    e.add_argument("--tasks", nargs="*", default=None, help="MT50 task names (default: all 50)")
    e.add_argument("--episodes", type=int, default=10)
    e.add_argument("--out", default=None, help="optional results JSON")
    args = ap.parse_args(argv)
    if args.cmd == "bench":
        res = bench(args.envs, args.repeats, args.chunk)
        print(f"envs={res['envs']} chunk={res['chunk']} repeats={res['repeats']} (medians)")
        print(f"raw env loop     : {res['raw_steps_per_s']:8.0f} steps/s")
        print(f"evaluate harness : {res['harness_steps_per_s']:8.0f} steps/s")
        print(f"overhead         : {res['overhead_pct']:8.1f} %  (target <= 20 %)")
        if args.out:
            write_json(args.out, res)
    else:
        from ..base.results import add_result, markdown_table, save_results
        tasks = args.tasks or list(METAWORLD.tasks)
        results: dict = {}
        rand = random_policy(METAWORLD.action_dim, METAWORLD.chunk)
        for name, pol, H in ((series.EXPERT, mt50.expert_policy(tasks), 1), ("random", rand, METAWORLD.chunk)):
            run = evaluate(pol, tasks, args.episodes, chunk=H)
            add_result(results, METAWORLD.name, name, 0, run.counts)
        print(markdown_table(results, METAWORLD.name, METAWORLD.groups_of(tasks)))
        if args.out:
            save_results(args.out, results)


if __name__ == "__main__":
    main()
