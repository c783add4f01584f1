"""Results schema and statistics: success counts -> rates, group means, intervals, tables.

Results schema (JSON, written by every stage with `save_results`):

    {benchmark: {method: {str(seed): {task: {"successes": int, "episodes": int}}}}}

e.g. {"metaworld": {"RoMAN-Flow NF-IQL": {"0": {"reach": {"successes": 19, "episodes": 20}, ...}}}}.
Rates, group means, the unweighted group mean (the paper's Table 1) and Wilson 95% intervals
are all derived from these counts by the functions below; nothing else needs to be stored.
The statistics take the groups (column name -> tasks) as an argument; the benchmark records
give them (`sim/benchmarks.py`, `result_groups`): MetaWorld's difficulty groups, robosuite's one
column per task.
"""
from __future__ import annotations

import math
from typing import Callable, Mapping, Sequence

import numpy as np

from .files import read_json, write_json

Z95 = 1.959963984540054  # standard normal quantile for a two-sided 95% interval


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
    # at 0 or n successes the bound is exactly 0 or 1; computed, centre - half rounds to 1.7e-18
    # at 0/150, an interval that misses its own rate (and a negative error bar)
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == episodes else min(1.0, centre + half)
    return lo, hi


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


def column_tasks(groups: Mapping[str, Sequence[str]], column: str) -> list[str]:
    """The tasks a column's mean is over: one group's, or every group's for "Mean"."""
    return [t for ts in groups.values() for t in ts] if column == "Mean" else list(groups[column])


def complete_seeds(per_seed: Mapping[str, Mapping], groups: Mapping[str, Sequence[str]], column: str) -> list[str]:
    """The seeds that have every task of `column`: only they have that column's per-seed mean
    (a run of some tasks at extra seeds, e.g. robosuite Square only, leaves the others out)."""
    ts = column_tasks(groups, column)
    return [s for s, counts in per_seed.items() if all(t in counts for t in ts)]


def column_mean(counts: Mapping[str, Mapping], groups: Mapping[str, Sequence[str]], column: str) -> float:
    """One seed's mean for one column (a group, or "Mean" over all groups)."""
    sub = groups if column == "Mean" else {column: groups[column]}
    return group_summary(counts, sub)[column]["mean"]


def method_summary(per_seed: Mapping[str, Mapping], groups: Mapping[str, Sequence[str]]) -> dict:
    """Group summary of the seed-pooled counts, plus the seed-to-seed spread of each group mean.

    Each task pools the seeds that evaluated it. A column's `seeds` and `seed_std` count only the
    seeds with all of that column's tasks, so a seed run on a subset of the tasks adds episodes
    to its tasks without breaking the other columns."""
    out = group_summary(pool_seeds(per_seed), groups)
    for g in out:
        seeds = complete_seeds(per_seed, groups, g)
        means = [column_mean(per_seed[s], groups, g) for s in seeds]
        out[g]["seed_std"] = float(np.std(means, ddof=1)) if len(means) > 1 else 0.0
        out[g]["seeds"] = len(means)
    return out


def t_interval(values: Sequence[float]) -> dict:
    """Mean, sample std and Student-t 95% interval (n - 1 degrees of freedom) of per-seed values;
    no interval for fewer than two. The seed is the unit of replication: with 3 seeds the
    interval is wide, as it should be."""
    from scipy import stats

    values = [float(v) for v in values]
    mean = float(np.mean(values)) if values else math.nan
    if len(values) < 2:
        return dict(mean=mean, std=math.nan, ci=(math.nan, math.nan))
    std = float(np.std(values, ddof=1))
    half = float(stats.t.ppf(0.975, len(values) - 1)) * std / math.sqrt(len(values))
    return dict(mean=mean, std=std, ci=(mean - half, mean + half))


def paired_seeds(per_seed_a: Mapping, per_seed_b: Mapping, groups: Mapping[str, Sequence[str]],
                 column: str = "Mean") -> list[str]:
    """The seeds at which both methods have every task of `column`: what a paired comparison can
    use. Empty in a part of a cluster run that holds one task of a seed while the other tasks'
    rows come from other seeds (its merged notebook has them all)."""
    return sorted(set(complete_seeds(per_seed_a, groups, column)) & set(complete_seeds(per_seed_b, groups, column)),
                  key=str)


def _paired_means(per_seed_a, per_seed_b, groups, column, name):
    seeds = paired_seeds(per_seed_a, per_seed_b, groups, column)
    if not seeds:
        raise ValueError(f"{name}: the two methods share no seed with every task of column {column!r}")
    return seeds, [(column_mean(per_seed_a[s], groups, column), column_mean(per_seed_b[s], groups, column))
                   for s in seeds]


def seed_difference(per_seed_a: Mapping[str, Mapping], per_seed_b: Mapping[str, Mapping],
                    groups: Mapping[str, Sequence[str]], column: str = "Mean") -> dict:
    """Paired difference a - b of one column's group mean over the seeds both have with all of the
    column's tasks: the per-seed differences and their t_interval."""
    seeds, pairs = _paired_means(per_seed_a, per_seed_b, groups, column, "seed_difference")
    diffs = [a - b for a, b in pairs]
    return dict(seeds=seeds, diffs=diffs, **t_interval(diffs))


def seed_ratio(per_seed_a: Mapping, per_seed_b: Mapping, groups: Mapping[str, Sequence[str]],
               column: str = "Mean") -> dict:
    """Per-seed ratio a / b of one column's group mean over the seeds both have (a seed where b
    has no success gives no ratio: listed in undefined_seeds), with the t_interval of the defined
    ratios (One-Step / NF-IQL, the paper's retention claim)."""
    seeds, pairs = _paired_means(per_seed_a, per_seed_b, groups, column, "seed_ratio")
    values = [a / b for a, b in pairs if b > 0]
    undefined = [s for s, (_, b) in zip(seeds, pairs) if not b > 0]
    return dict(seeds=seeds, values=values, undefined_seeds=undefined, **t_interval(values))


def one_run_as_seeds(per_seed: Mapping[str, Mapping], seeds) -> dict:
    """The first seed's counts of a deterministic policy as the counts of each of `seeds`: every
    seed replays the same episodes, so a paired comparison meets the one run at each seed."""
    if not per_seed:
        raise ValueError("one_run_as_seeds: no run")
    first = per_seed[min(per_seed, key=int)]
    return {str(s): first for s in seeds}


def seeds_cell(summary: Mapping, cols: Sequence[str]) -> str:
    """A table's seeds cell: the seed count, or "lo-hi" when columns have different counts
    (some tasks were run at more seeds than others)."""
    counts = [summary[c]["seeds"] for c in cols if c != "Mean"] or [summary["Mean"]["seeds"]]
    return str(counts[0]) if min(counts) == max(counts) else f"{min(counts)}-{max(counts)}"


def markdown_table(results: Mapping, benchmark: str, groups: Mapping[str, Sequence[str]],
                   methods: Sequence[str] | None = None,
                   runs: Callable[[str, str], str] = lambda method, seeds: seeds) -> str:
    """One row per method, one column per group and the unweighted mean:
    "rate [Wilson 95% lo, hi]" over seed-pooled counts, then the episode count and the runs
    cell: runs(method, seeds cell), e.g. what the seeds count (training or sampling seeds)."""
    table = results[benchmark]
    methods = list(table) if methods is None else list(methods)
    cols = list(groups) + ["Mean"]
    lines = ["| method | " + " | ".join(cols) + " | episodes | runs |",
             "|---" * (len(cols) + 3) + "|"]
    for m in methods:
        s = method_summary(table[m], groups)
        cells = [f"{s[c]['mean']:.3f} [{s[c]['ci'][0]:.2f}, {s[c]['ci'][1]:.2f}]" for c in cols]
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {s['Mean']['episodes']} | {runs(m, seeds_cell(s, cols))} |")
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
