"""Batched evaluation rollouts and the success tables every stage reports.

Protocol (DESIGN.md sections 2 and 8). A policy is any callable

    policy(obs: (N, obs_dim) float32, task_ids: (N,) int) -> actions (N, H, action_dim)

called once per chunk for all envs that need a new chunk; the whole chunk of H actions is
executed before the policy is asked again (no replanning inside a chunk). An episode ends at
its first success (counted as success: "success at any step") or at the env's horizon
(MetaWorld 200 steps, robosuite 500), which is a failure. Task ids are the task's index in
its benchmark's list (`envs.MT50_TASKS` or `robosuite_tasks.ROBOSUITE_TASKS`).

Goal variations (`default_goal_ids`). MetaWorld: the held-out ids 40, 41, ... (`envs.eval_goal_ids`:
40-49, then extra layouts from further MT1 seeds), never the training ids 0-39, one distinct id
per episode. MetaWorld resets are fixed by the goal id alone, so a repeated id would replay the
same episode under a deterministic policy: that is why ids do not cycle. robosuite: placements are continuous
(the goal id seeds them), so episode k gets its own id 40 + k; training data uses ids from
10000 up (collect.ROBOSUITE_TRAIN_GOAL_BASE), so the two never meet. `seed` seeds Python's, numpy's and (if imported)
torch's global generators once at the start of the call, so a sampling policy that uses them
gives the same numbers for the same seed, task list and batch layout.

Results schema (JSON, written by every stage with `save_results`):

    {benchmark: {method: {str(seed): {task: {"successes": int, "episodes": int}}}}}

e.g. {"metaworld": {"nf-iql": {"0": {"reach": {"successes": 19, "episodes": 20}, ...}}}}.
Rates, group means, the unweighted group mean (Table 1 style) and Wilson 95% intervals are all
derived from these counts by the functions below; nothing else needs to be stored.
"""
from __future__ import annotations

import argparse
import math
import random
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from . import mt50 as mw
from ..tools.files import read_json, write_json

Policy = Callable[[np.ndarray, np.ndarray], np.ndarray]
Z95 = 1.959963984540054  # standard normal quantile for a two-sided 95% interval


# ----------------------------------------------------------------------------- benchmarks

def benchmark_of(task: str) -> str:
    """'metaworld' for an MT50 task name, 'robosuite' for Lift/Can/Square (any spelling)."""
    if task.removesuffix("-v3") in mw.GROUP_OF:
        return "metaworld"
    from . import robosuite_tasks as rs
    rs.resolve_task(task)  # raises with the valid names
    return "robosuite"


def canonical_task(task: str) -> str:
    if benchmark_of(task) == "metaworld":
        return mw.check_task(task)
    from . import robosuite_tasks as rs
    return rs.resolve_task(task)


def task_index(task: str) -> int:
    """The id a multitask policy sees: the task's index in its benchmark's task list."""
    if benchmark_of(task) == "metaworld":
        return mw.task_id(task)
    from . import robosuite_tasks as rs
    return rs.ROBOSUITE_TASKS.index(rs.resolve_task(task))


def make_env(task: str, render: bool = False, size: int = 224):
    """A TaskEnv for a MetaWorld or robosuite task."""
    if benchmark_of(task) == "metaworld":
        return mw.make_metaworld_env(task, render=render, size=size)
    from . import robosuite_tasks as rs
    return rs.make_robosuite_env(task, render=render, size=size)


def default_groups(benchmark: str, tasks: Sequence[str]) -> dict[str, list[str]]:
    """MetaWorld: the four difficulty groups (restricted to `tasks`); else one group per task."""
    if benchmark == "metaworld":
        groups = {g: [t for t in ts if t in tasks] for g, ts in mw.GROUPS.items()}
        return {g: ts for g, ts in groups.items() if ts}
    return {t: [t] for t in tasks}


def default_goal_ids(benchmark: str, episodes: int) -> list[int]:
    """Held-out goal ids for `episodes` evaluation episodes of one task (see module docstring)."""
    if benchmark == "metaworld":
        return mw.eval_goal_ids(episodes)
    return list(range(mw.N_TRAIN_GOALS, mw.N_TRAIN_GOALS + episodes))


# ----------------------------------------------------------------------------- rollouts

@dataclass
class EvalRun:
    """What one `evaluate` call measured.

    counts: {task: {"successes", "episodes"}} (the results-schema leaf);
    episodes: one record per episode (task, goal_id, success, first success step or None, steps);
    frames: {(task, episode_index): (T+1, H, W, 3) uint8} for the recorded episodes;
    env_steps and wall_s: total env steps and seconds (throughput = env_steps / wall_s).
    """

    benchmark: str
    seed: int
    chunk: int
    counts: dict = field(default_factory=dict)
    episodes: list = field(default_factory=list)
    frames: dict = field(default_factory=dict)
    env_steps: int = 0
    wall_s: float = 0.0
    policy_calls: int = 0


def make_env_pool(tasks: Sequence[str], episodes_per_task: int, max_envs: int = 50,
                  render: bool = False, size: int = 224) -> dict[str, list]:
    """{task: [TaskEnv, ...]}: max(1, min(episodes, max_envs // n_tasks)) envs per task, which
    play that task's episodes in turn. Build it once to reuse across methods and seeds."""
    per_task = max(1, min(episodes_per_task, max_envs // len(tasks)))
    return {canonical_task(t): [make_env(t, render=render, size=size) for _ in range(per_task)]
            for t in tasks}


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
             render_episodes: int = 1, size: int = 224, envs: Mapping[str, list] | None = None,
             progress: bool = True) -> EvalRun:
    """Roll `policy` out on every task for `episodes_per_task` episodes, many envs at once.

    goal_ids: None -> `default_goal_ids(benchmark, episodes_per_task)`; or a list used for
        every task (cycled if shorter than episodes_per_task).
    max_envs: at most this many envs are stepped together; each task gets
        max(1, min(episodes, max_envs // n_tasks)) env instances that play its episodes in turn.
    render: record the first `render_episodes` episodes of each task (frame after reset and
        after every step) into `EvalRun.frames`.
    envs: optional pre-built {task: [TaskEnv, ...]} to reuse (e.g. across seeds); they must be
        built with render=True when render is requested.
    """
    from tqdm.auto import tqdm

    if not tasks:
        raise ValueError("evaluate: tasks is empty")
    if episodes_per_task < 1 or chunk < 1 or max_envs < 1:
        raise ValueError(f"evaluate: episodes_per_task={episodes_per_task}, chunk={chunk} and "
                         f"max_envs={max_envs} must all be >= 1")
    tasks = [canonical_task(t) for t in tasks]
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"evaluate: tasks contains duplicates: {tasks}")
    benchmarks = {benchmark_of(t) for t in tasks}
    if len(benchmarks) != 1:
        raise ValueError(f"evaluate: tasks mix benchmarks {sorted(benchmarks)}; evaluate one at a time")
    benchmark = benchmarks.pop()
    goal_ids = default_goal_ids(benchmark, episodes_per_task) if goal_ids is None else list(goal_ids)
    if not goal_ids:
        raise ValueError("evaluate: goal_ids is empty")
    if len(goal_ids) < episodes_per_task:
        goal_ids = [goal_ids[i % len(goal_ids)] for i in range(episodes_per_task)]

    if envs is None:
        envs = make_env_pool(tasks, episodes_per_task, max_envs, render, size)
    missing = [t for t in tasks if not envs.get(t)]
    if missing:
        raise ValueError(f"evaluate: the envs pool has no env for task(s) {missing}; it covers {sorted(envs)}")
    if render and not all(getattr(e, "render_enabled", True) for t in tasks for e in envs[t]):
        raise ValueError("evaluate: render=True needs envs built with render=True")
    pool = [(t, e) for t in tasks for e in envs[t]]
    action_dim = pool[0][1].action_dim
    queue = {t: list(range(episodes_per_task)) for t in tasks}  # episode indices still to play
    ids = {t: task_index(t) for t in tasks}

    seed_everything(seed)
    run = EvalRun(benchmark=benchmark, seed=seed, chunk=chunk,
                  counts={t: {"successes": 0, "episodes": 0} for t in tasks})
    state: list[dict | None] = [None] * len(pool)  # per env: the running episode, or None
    bar = tqdm(total=len(tasks) * episodes_per_task, desc="evaluate", disable=not progress, leave=False)
    t0 = time.perf_counter()
    while True:
        # Chunk boundary: idle envs take the next episode of their task.
        for i, (task, env) in enumerate(pool):
            if state[i] is None and queue[task]:
                k = queue[task].pop(0)
                obs = env.reset(goal_ids[k])
                rec = render and k < render_episodes
                state[i] = dict(k=k, obs=obs, t=0, frames=[env.render()] if rec else None)
        live = [i for i in range(len(pool)) if state[i] is not None]
        if not live:
            break
        obs = np.stack([state[i]["obs"] for i in live]).astype(np.float32)
        task_ids = np.array([ids[pool[i][0]] for i in live], dtype=np.int64)
        actions = _check_chunk(policy(obs, task_ids), len(live), chunk, action_dim)
        run.policy_calls += 1
        for row, i in enumerate(live):
            task, env = pool[i]
            st = state[i]
            for j in range(chunk):  # the whole chunk, unless the episode ends inside it
                st["obs"], _, success = env.step(actions[row, j])
                st["t"] += 1
                run.env_steps += 1
                if st["frames"] is not None:
                    st["frames"].append(env.render())
                if success or st["t"] >= env.horizon:
                    _finish(run, task, goal_ids[st["k"]], st, success, st["t"])
                    state[i] = None
                    bar.update(1)
                    break
    run.wall_s = time.perf_counter() - t0
    bar.close()
    run.episodes.sort(key=lambda r: (tasks.index(r["task"]), r["episode"]))
    return run


def _finish(run: EvalRun, task: str, goal_id: int, st: dict, success: bool, steps: int) -> None:
    run.counts[task]["episodes"] += 1
    run.counts[task]["successes"] += int(success)
    run.episodes.append(dict(task=task, episode=st["k"], goal_id=int(goal_id), success=bool(success),
                             first_success_step=steps if success else None, steps=steps))
    if st["frames"] is not None:
        run.frames[(task, st["k"])] = np.stack(st["frames"])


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


def expert_policy(tasks: Sequence[str] | None = None) -> Policy:
    """metaworld's scripted experts as a policy callable (chunk 1: re-plans every step).

    They are memoryless functions of the observation, so one instance per task serves every
    env of that task.
    """
    tasks = mw.MT50_TASKS if tasks is None else [mw.check_task(t) for t in tasks]
    experts = {mw.task_id(t): mw.scripted_expert(t) for t in tasks}

    def policy(obs, task_ids):
        out = np.empty((len(obs), 1, 4), np.float32)
        for n, (o, tid) in enumerate(zip(obs, task_ids)):
            if int(tid) not in experts:
                raise ValueError(f"expert_policy: no expert for task id {int(tid)}; built for {tasks}")
            out[n, 0] = experts[int(tid)].act(o)
        return out
    return policy


# ----------------------------------------------------------------------------- statistics

def wilson_interval(successes: int, episodes: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial rate (95% by default); (0, 1) when episodes == 0."""
    if episodes < 0 or not 0 <= successes <= episodes:
        raise ValueError(f"wilson_interval: need 0 <= successes <= episodes, got {successes}/{episodes}")
    if episodes == 0:
        return 0.0, 1.0
    p, n = successes / episodes, episodes
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def agresti_coull_var(successes: int, episodes: int) -> float:
    """Variance of a success-rate estimate with two pseudo-successes and two pseudo-failures."""
    p = (successes + 2) / (episodes + 4)
    return p * (1 - p) / (episodes + 4)


def _check_counts(counts: Mapping, where: str) -> None:
    for task, c in counts.items():
        if not isinstance(c, Mapping) or set(c) != {"successes", "episodes"}:
            raise ValueError(f"{where}: task {task!r} must map to {{'successes', 'episodes'}}, got {c!r}")
        s, n = c["successes"], c["episodes"]
        ints = all(isinstance(x, int) and not isinstance(x, bool) for x in (s, n))
        if not (ints and 0 <= s <= n and n > 0):
            raise ValueError(f"{where}: task {task!r} has invalid counts {s}/{n}")


def group_summary(counts: Mapping[str, Mapping], groups: Mapping[str, Sequence[str]]) -> dict:
    """Per group: mean of its tasks' success rates, pooled counts and their Wilson interval;
    "Mean": the unweighted mean over groups (Table 1), with a normal-approximation 95% interval
    from per-task binomial variances (a mean of means has no Wilson form). Each task's variance
    uses the Agresti-Coull rate (s + 2) / (n + 4) over n + 4 trials, so tasks at 0/n or n/n
    still count as uncertain (the plug-in p(1 - p)/n would give them zero width).

    Every task of every group must be in `counts`.
    """
    _check_counts(counts, "group_summary")
    out, var_of_mean = {}, 0.0
    for g, ts in groups.items():
        missing = [t for t in ts if t not in counts]
        if missing:
            raise KeyError(f"group_summary: group {g!r} has tasks without results: {missing}")
        rates = [counts[t]["successes"] / counts[t]["episodes"] for t in ts]
        s = sum(counts[t]["successes"] for t in ts)
        n = sum(counts[t]["episodes"] for t in ts)
        out[g] = dict(mean=float(np.mean(rates)), successes=s, episodes=n, tasks=len(ts),
                      ci=wilson_interval(s, n))
        var_of_mean += sum(agresti_coull_var(counts[t]["successes"], counts[t]["episodes"])
                           for t in ts) / len(ts) ** 2
    G = len(groups)
    mean = float(np.mean([v["mean"] for v in out.values()]))
    half = Z95 * math.sqrt(var_of_mean) / G
    out["Mean"] = dict(mean=mean, successes=sum(v["successes"] for v in out.values()),
                       episodes=sum(v["episodes"] for v in out.values()), tasks=sum(v["tasks"] for v in out.values()),
                       ci=(max(0.0, mean - half), min(1.0, mean + half)))
    return out


def pool_seeds(per_seed: Mapping[str, Mapping]) -> dict:
    """Sum each task's counts over seeds: {seed: {task: counts}} -> {task: counts}."""
    pooled: dict = {}
    for seed, counts in per_seed.items():
        _check_counts(counts, f"seed {seed}")
        for t, c in counts.items():
            p = pooled.setdefault(t, {"successes": 0, "episodes": 0})
            p["successes"] += c["successes"]
            p["episodes"] += c["episodes"]
    return pooled


def method_summary(per_seed: Mapping[str, Mapping], groups: Mapping[str, Sequence[str]]) -> dict:
    """Group summary of the seed-pooled counts, plus the seed-to-seed spread of each group mean."""
    out = group_summary(pool_seeds(per_seed), groups)
    per = [group_summary(c, groups) for c in per_seed.values()]
    for g in out:
        out[g]["seed_std"] = float(np.std([p[g]["mean"] for p in per], ddof=1)) if len(per) > 1 else 0.0
        out[g]["seeds"] = len(per)
    return out


def result_groups(results: Mapping, benchmark: str) -> dict[str, list[str]]:
    """The default groups of every task that any method of `benchmark` has results for."""
    tasks = sorted({t for m in results[benchmark].values() for c in m.values() for t in c})
    return default_groups(benchmark, tasks)


def seed_difference(per_seed_a: Mapping[str, Mapping], per_seed_b: Mapping[str, Mapping],
                    groups: Mapping[str, Sequence[str]], column: str = "Mean") -> dict:
    """Paired difference a - b of one column's group mean over the seeds both have.

    Returns the per-seed differences, their mean, sample std and a Student-t 95% interval over
    seeds (n - 1 degrees of freedom; none for a single seed). The seed is the unit of
    replication: with 3 seeds the interval is wide, as it should be.
    """
    from scipy import stats

    seeds = sorted(set(per_seed_a) & set(per_seed_b), key=str)
    diffs = [group_summary(per_seed_a[s], groups)[column]["mean"]
             - group_summary(per_seed_b[s], groups)[column]["mean"] for s in seeds]
    if not diffs:
        raise ValueError("seed_difference: the two methods share no seed")
    mean = float(np.mean(diffs))
    if len(diffs) < 2:
        return dict(seeds=seeds, diffs=diffs, mean=mean, std=math.nan, ci=(math.nan, math.nan))
    std = float(np.std(diffs, ddof=1))
    half = float(stats.t.ppf(0.975, len(diffs) - 1)) * std / math.sqrt(len(diffs))
    return dict(seeds=seeds, diffs=diffs, mean=mean, std=std, ci=(mean - half, mean + half))


def markdown_table(results: Mapping, benchmark: str, groups: Mapping[str, Sequence[str]] | None = None,
                   methods: Sequence[str] | None = None) -> str:
    """One row per method, one column per group and the unweighted mean:
    "rate [Wilson 95% lo, hi]" over seed-pooled counts, then the episode count."""
    table = results[benchmark]
    methods = list(table) if methods is None else list(methods)
    if groups is None:
        tasks = sorted({t for m in methods for c in table[m].values() for t in c})
        groups = default_groups(benchmark, tasks)
    cols = list(groups) + ["Mean"]
    lines = ["| method | " + " | ".join(cols) + " | episodes | seeds |",
             "|---" * (len(cols) + 3) + "|"]
    for m in methods:
        s = method_summary(table[m], groups)
        cells = [f"{s[c]['mean']:.3f} [{s[c]['ci'][0]:.2f}, {s[c]['ci'][1]:.2f}]" for c in cols]
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {s['Mean']['episodes']} | {s['Mean']['seeds']} |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- results files

def add_result(results: dict, benchmark: str, method: str, seed: int, counts: Mapping) -> dict:
    """Insert one evaluation's per-task counts into the nested results dict (in place).

    Tasks already there for the same benchmark, method and seed are kept, so per-task runs
    (robosuite: one network and one evaluation per task) add up to one row; a task evaluated
    again replaces its earlier counts.
    """
    _check_counts(counts, f"{benchmark}/{method}/seed {seed}")
    row = results.setdefault(benchmark, {}).setdefault(method, {}).setdefault(str(seed), {})
    row.update({t: dict(c) for t, c in counts.items()})
    return results


def save_results(path, results: Mapping) -> None:
    validate_results(results, str(path))
    write_json(path, results)


def load_results(path) -> dict:
    results = read_json(path)
    validate_results(results, str(path))
    return results


def validate_results(results, where: str = "results") -> None:
    if not isinstance(results, Mapping):
        raise ValueError(f"{where}: expected {{benchmark: {{method: {{seed: {{task: counts}}}}}}}}")
    for b, methods in results.items():
        for m, seeds in methods.items():
            for s, counts in seeds.items():
                _check_counts(counts, f"{where}: {b}/{m}/seed {s}")


# ----------------------------------------------------------------------------- benchmark CLI

def _raw_loop(task_envs: Sequence, steps: int, goal_id: int) -> float:
    """Steps/s of the plain metaworld envs (under the TaskEnvs), zero actions, one reset each,
    no harness and no wrapper: the ceiling the harness is measured against."""
    raw = []
    for e in task_envs:
        e._set_goal(goal_id)
        raw.append(e.env)
    a = np.zeros(4, np.float32)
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
    tasks = mw.MT50_TASKS[:n_tasks]
    for t in tasks:
        mw.goal_rand_vecs(t)  # build the goal cache outside the timings
    pool = {t: [mw.make_metaworld_env(t)] for t in tasks}
    policy = zero_policy(4, chunk)
    raw, harness = [], []
    for _ in range(repeats):  # interleaved, so drifts in machine load hit both alike
        raw.append(_raw_loop([pool[t][0] for t in tasks], mw.HORIZON, mw.eval_goal_ids()[0]))
        run = evaluate(policy, tasks, 1, goal_ids=[mw.eval_goal_ids()[0]], chunk=chunk,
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
    e = sub.add_parser("expert", help="sanity rows: scripted expert and random policy")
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
        tasks = args.tasks or mw.MT50_TASKS
        results: dict = {}
        for name, pol, H in (("scripted expert", expert_policy(tasks), 1), ("random", random_policy(4, 5), 5)):
            run = evaluate(pol, tasks, args.episodes, chunk=H)
            add_result(results, "metaworld", name, 0, run.counts)
        print(markdown_table(results, "metaworld"))
        if args.out:
            save_results(args.out, results)


if __name__ == "__main__":
    main()
