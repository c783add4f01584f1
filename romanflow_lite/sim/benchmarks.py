"""One record per benchmark: everything that differs between MetaWorld MT50 and robosuite.

    record       tasks            groups (Table)        H   d  horizon  networks   layouts (train / eval)
    METAWORLD    50 MT50 tasks    4 difficulty (T. 1)   5   4  200      one, all   goals 0-39 / 40, 41, ...
    ROBOSUITE    Lift, Can, Sq.   one per task (T. 4)  10   7  500      one/task   10000 + i / 40 + k

Every consumer (data generation, rollouts, results tables, the stages and the notebooks) asks
the record instead of testing a benchmark's name: `benchmark("robosuite").chunk`,
`METAWORLD.make_env("reach")`, `ROBOSUITE.config(NFIQLConfig, "lite")` (the scale's preset
with the benchmark's own steps, discount, clip and HUBL alpha). Adding a benchmark means adding a record.

A task's id, the integer a multitask policy is conditioned on, is its index in `tasks`.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Callable, Mapping, Sequence

from ..config import CollectConfig, DistillConfig, EvalConfig, FlowConfig, ILConfig, NFIQLConfig, check_scale
from . import mt50
from . import robosuite_tasks as rt


@dataclass(frozen=True, repr=False)
class Benchmark:
    """What a stage needs to know about one benchmark."""

    name: str                       # key in results files and dataset names: "metaworld"
    title: str                      # for tables and figures: "MetaWorld MT50"
    code: int                       # enters the data seeds, so two benchmarks never share a stream
    tasks: tuple[str, ...]          # canonical task names, in task-id order
    groups: Mapping[str, Sequence[str]] | None  # result columns; None: one column per task
    chunk: int                      # H, actions per chunk
    action_dim: int                 # d
    obs_label: str                  # what the observation is, in words
    obs_shapes: Callable[[str], dict]  # task -> {observation key: width}, as a dataset stores them
    horizon: int                    # steps per episode (a failure when reached)
    per_task: bool                  # one dataset file and one network per task
    make_env: Callable              # (task, render=False, size=224) -> TaskEnv
    make_expert: Callable           # task -> scripted expert with reset() and act(obs)
    expert_policy: Callable | None  # tasks -> the experts as a rollout policy (None: they keep state)
    canonical: Callable[[str], str]  # any accepted spelling -> canonical name, else ValueError
    short: Callable[[str], str]     # canonical name -> the name in file and dataset names
    miscal_slices: Callable[[str], list]  # task -> the obs slices a mis-calibrated operator sees shifted
    env_args: Callable[[Sequence[str]], dict]  # tasks -> robomimic's env_args of their dataset
    train_ids: Callable[[int], list]  # n -> layout ids of n training episodes of a task
    eval_ids: Callable[[int], list]   # n -> layout ids of n held-out evaluation episodes
    overrides: Mapping[type, Mapping[str, dict]]  # {config class: {"*" or scale: {field: value}}}

    def __repr__(self) -> str:
        return f"Benchmark({self.name!r})"

    def task_id(self, task: str) -> int:
        return self.tasks.index(self.canonical(task))

    def task_index(self) -> dict[str, int]:
        """Task name -> the id the policy sees."""
        return {t: i for i, t in enumerate(self.tasks)}

    def groups_of(self, tasks: Sequence[str]) -> dict[str, list[str]]:
        """The result columns restricted to `tasks`: difficulty groups, or one per task."""
        tasks = [self.canonical(t) for t in tasks]
        if self.groups is None:
            return {t: [t] for t in self.tasks if t in tasks}
        groups = {g: [t for t in ts if t in tasks] for g, ts in self.groups.items()}
        return {g: ts for g, ts in groups.items() if ts}

    def group_of(self, task: str) -> str:
        """The result column of `task`: its difficulty group, or the task itself."""
        task = self.canonical(task)
        if self.groups is None:
            return task
        return next(g for g, ts in self.groups.items() if task in ts)

    def config(self, cls: type, scale: str, task: str | None = None, **changes):
        """`cls.at(scale)` with this benchmark's overrides ("*", the scale's, then with `task` the
        "<scale>/<short task name>" entry of a per-task benchmark), then `changes`, applied."""
        check_scale(scale)
        table = self.overrides.get(cls, {})
        own = table.get(f"{scale}/{self.short(self.canonical(task))}", {}) if task is not None else {}
        return cls.at(scale, **{**table.get("*", {}), **table.get(scale, {}), **own, **changes})

    def for_task(self, cfg, scale: str, task: str):
        """`cfg` with `task`'s own overrides applied to every field the caller left at the
        scale's value (a value the caller chose, e.g. `--episodes 10`, wins for every task)."""
        base, own = self.config(type(cfg), scale), self.config(type(cfg), scale, task=task)
        return replace(cfg, **{f.name: getattr(own, f.name) for f in fields(cfg)
                               if getattr(cfg, f.name) == getattr(base, f.name)})

    def dataset_names(self, tasks: Sequence[str] | None = None) -> list[str]:
        """The dataset keys of `tasks` (default: all): "metaworld", or "robosuite/lift" per task."""
        if not self.per_task:
            return [self.name]
        tasks = self.tasks if tasks is None else [self.canonical(t) for t in tasks]
        return [f"{self.name}/{self.short(t)}" for t in tasks]

    def dataset_file(self, task: str | None = None) -> str:
        """metaworld_mt50.hdf5, or robosuite_<short>.hdf5 for a per-task benchmark."""
        if not self.per_task:
            return f"{self.name}_mt50.hdf5"
        if task is None:
            raise ValueError(f"{self.name}: one dataset per task; name the task ({', '.join(self.tasks)})")
        return f"{self.name}_{self.short(self.canonical(task))}.hdf5"


def _identity(task: str) -> str:
    return task


METAWORLD = Benchmark(
    name="metaworld", title="MetaWorld MT50", code=0, tasks=tuple(mt50.MT50_TASKS),
    groups=mt50.GROUPS, chunk=5, action_dim=4, obs_label="39-dim state",
    obs_shapes=lambda task: {"state": mt50.OBS_DIM}, horizon=mt50.HORIZON,
    per_task=False, make_env=mt50.make_env, make_expert=mt50.ScriptedExpert,
    expert_policy=mt50.expert_policy,
    canonical=mt50.check_task, short=_identity,
    miscal_slices=lambda task: list(mt50.SEEN_POSITIONS),
    env_args=mt50.env_args, train_ids=mt50.train_goal_ids, eval_ids=mt50.eval_goal_ids,
    overrides={
        ILConfig: {"smoke": dict(steps=30), "lite": dict(steps=8000), "full": dict(steps=50000)},
        NFIQLConfig: {"*": dict(gamma=0.995, clip=5.0, hubl_alpha=0.0),
                      "smoke": dict(warmup_steps=10, steps=10),
                      "lite": dict(warmup_steps=2000, steps=2000),
                      "full": dict(warmup_steps=5000, steps=30000)},
        EvalConfig: {"smoke": dict(episodes_per_task=2), "lite": dict(episodes_per_task=20),
                     "full": dict(episodes_per_task=50)},
        CollectConfig: {"smoke": dict(tasks=("reach", "drawer-open", "pick-place"), episodes_per_task=3,
                                      cal_episodes=4, cal_iters=2),
                        "lite": dict(episodes_per_task=50, cal_episodes=10, cal_iters=4),
                        "full": dict(episodes_per_task=100, cal_episodes=20, cal_iters=5)},
    },
)

# robosuite: one network per task (Lift, Can and Square observe objects of different sizes, as in
# RoboMimic's per-task training), ~30x less data than MT50, so far fewer steps; evaluation episodes
# are 500 steps long, so 10 envs step together (EvalConfig's max_envs below).
ROBOSUITE = Benchmark(
    name="robosuite", title="robosuite Lift/Can/Square", code=1, tasks=tuple(rt.ROBOSUITE_TASKS),
    groups=None, chunk=10, action_dim=rt.ACTION_DIM, obs_label="low-dim state (robomimic keys; Square adds its grasp geometry)",
    obs_shapes=rt.obs_shapes,
    horizon=rt.HORIZON, per_task=True, make_env=rt.make_env, make_expert=rt.scripted_expert,
    expert_policy=None,
    canonical=rt.resolve_task, short=rt.short_name, miscal_slices=rt.seen_positions,
    env_args=rt.env_args, train_ids=rt.train_placement_ids, eval_ids=rt.eval_placement_ids,
    overrides={
        # lite steps, batch and per-task data: data/findings.md, "robosuite: the imitation-learning recipe"
        ILConfig: {"smoke": dict(steps=20), "lite": dict(steps=2000, batch_size=128),
                   "lite/can": dict(steps=4000), "lite/square": dict(steps=12000), "full": dict(steps=20000)},
        NFIQLConfig: {"*": dict(gamma=0.997, clip=20.0, hubl_alpha=0.15),  # the paper's RoboMimic HUBL
                      "smoke": dict(warmup_steps=5, steps=5),
                      # lite schedule: data/findings.md, "NF-IQL schedule on robosuite"
                      "lite": dict(warmup_steps=2000, steps=3000),
                      "full": dict(warmup_steps=5000, steps=20000)},
        # 10 envs at a time: data/findings.md, "robosuite evaluation: 10 envs at a time"; the
        # stage seeds are EvalConfig's (lite, full: 0-2), as MetaWorld's
        EvalConfig: {"*": dict(max_envs=10), "smoke": dict(episodes_per_task=1),
                     "lite": dict(episodes_per_task=50), "full": dict(episodes_per_task=50)},
        CollectConfig: {"*": dict(cal_episodes=6),
                        "smoke": dict(tasks=("lift",), episodes_per_task=2, cal_iters=0),
                        "lite": dict(episodes_per_task=60, cal_iters=3),
                        "lite/can": dict(episodes_per_task=150),      # data/findings.md, "Can from 150 episodes"
                        "lite/square": dict(episodes_per_task=600),   # data/findings.md, "Square: the grasp geometry in the state"
                        "full": dict(episodes_per_task=200, cal_episodes=10, cal_iters=4)},
    },
)

BENCHMARKS: dict[str, Benchmark] = {b.name: b for b in (METAWORLD, ROBOSUITE)}


def benchmark(name: str | Benchmark) -> Benchmark:
    """The record called `name` ("metaworld", "robosuite"), or a ValueError listing them."""
    if isinstance(name, Benchmark):
        return name
    if name not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r}: choose one of {', '.join(BENCHMARKS)}")
    return BENCHMARKS[name]


def of_task(task: str) -> Benchmark:
    """The record whose tasks include `task` (in any spelling its record accepts)."""
    for b in BENCHMARKS.values():
        try:
            b.canonical(task)
            return b
        except ValueError:
            continue
    raise ValueError(f"unknown task {task!r}: not a task of {', '.join(BENCHMARKS)} "
                     f"(MetaWorld: {', '.join(METAWORLD.tasks[:3])}, ...; robosuite: "
                     f"{', '.join(ROBOSUITE.tasks)} or {', '.join(map(ROBOSUITE.short, ROBOSUITE.tasks))})")


PRESET_CLASSES = (CollectConfig, FlowConfig, EvalConfig, ILConfig, NFIQLConfig, DistillConfig)


def resolved_configs(scale: str) -> dict:
    """Every config the series runs with at `scale`: {dataset name: {config class: its fields}}
    (a per-task benchmark's tasks each with their own overrides). The pipeline's stamp holds
    it, so an edit of a preset here or in config.py reruns what it changes."""
    out = {}
    for record in BENCHMARKS.values():
        for name in record.dataset_names():
            task = of_dataset(name)[1]
            out[name] = {cls.__name__: record.config(cls, scale, task=task).to_dict()
                         for cls in PRESET_CLASSES}
    return out


def of_dataset(name: str) -> tuple[Benchmark, str | None]:
    """A dataset key ("metaworld", "robosuite/lift") -> (its record, its task or None)."""
    bench, _, task = name.partition("/")
    record = benchmark(bench)
    if record.per_task != bool(task):
        raise ValueError(f"dataset name {name!r}: {record.name} has "
                         + ("one dataset per task, e.g. " + record.dataset_names()[0] if record.per_task
                            else f"one dataset for all tasks, {record.name!r}"))
    return record, (record.canonical(task) if task else None)


def result_groups(results: Mapping, name: str) -> dict[str, list[str]]:
    """The default groups (columns) of every task that any method of benchmark `name` has
    results for, in the results schema of `base/results.py`."""
    tasks = sorted({t for m in results[name].values() for c in m.values() for t in c})
    return benchmark(name).groups_of(tasks)
