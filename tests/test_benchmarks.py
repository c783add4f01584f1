"""The benchmark records: one place for everything that differs between MetaWorld and robosuite."""
import pathlib
import re

import pytest

import romanflow_lite  # noqa: F401
from romanflow_lite.config import CollectConfig, EvalConfig, ILConfig, NFIQLConfig
from romanflow_lite.sim import mt50
from romanflow_lite.sim import robosuite_tasks as rt
from romanflow_lite.sim.benchmarks import BENCHMARKS, METAWORLD, ROBOSUITE, benchmark, of_dataset, of_task

ROOT = pathlib.Path(__file__).resolve().parent.parent


def test_records_hold_the_paper_shapes_and_their_task_ids():
    assert (METAWORLD.chunk, METAWORLD.action_dim, METAWORLD.horizon) == (5, 4, 200)
    assert (ROBOSUITE.chunk, ROBOSUITE.action_dim, ROBOSUITE.horizon) == (10, 7, 500)
    assert len(METAWORLD.tasks) == 50 and ROBOSUITE.tasks == ("Lift", "PickPlaceCan", "NutAssemblySquare")
    for b in BENCHMARKS.values():
        assert len(set(b.tasks)) == len(b.tasks)
        assert [b.task_id(t) for t in b.tasks] == list(range(len(b.tasks)))
        assert b.task_index() == {t: i for i, t in enumerate(b.tasks)}
    # MT50's groups partition its tasks (Seo et al. 2022: 28 / 11 / 6 / 5)
    assert sorted(t for ts in METAWORLD.groups.values() for t in ts) == sorted(METAWORLD.tasks)
    assert [len(ts) for ts in METAWORLD.groups.values()] == [28, 11, 6, 5]
    env = METAWORLD.make_env("reach")
    assert (env.action_dim, env.horizon) == (METAWORLD.action_dim, METAWORLD.horizon)


def test_groups_of_restricts_and_robosuite_has_one_column_per_task():
    assert METAWORLD.groups_of(["pick-place", "reach", "drawer-open"]) == {
        "Easy": ["drawer-open", "reach"], "Hard": ["pick-place"]}
    assert ROBOSUITE.groups_of(["square", "Lift"]) == {"Lift": ["Lift"], "NutAssemblySquare": ["NutAssemblySquare"]}
    assert METAWORLD.group_of("assembly") == "Hard" and ROBOSUITE.group_of("can") == "PickPlaceCan"


def test_evaluation_layouts_never_meet_training_layouts():
    assert METAWORLD.eval_ids(12) == list(range(40, 52))           # distinct, no cycling
    assert not set(METAWORLD.eval_ids(50)) & set(METAWORLD.train_ids(200))
    assert METAWORLD.train_ids(45)[40:] == [0, 1, 2, 3, 4]          # 40 training goals, cycled
    assert ROBOSUITE.eval_ids(50) == list(range(40, 90))
    assert ROBOSUITE.train_ids(3) == [10_000, 10_001, 10_002]
    assert not set(ROBOSUITE.eval_ids(5000)) & set(ROBOSUITE.train_ids(5000))


def test_config_applies_the_records_overrides_then_the_callers():
    assert ROBOSUITE.config(NFIQLConfig, "lite").gamma == 0.997
    assert ROBOSUITE.config(NFIQLConfig, "lite").clip == 20.0
    assert METAWORLD.config(NFIQLConfig, "lite").gamma == 0.995
    assert (ROBOSUITE.config(NFIQLConfig, "smoke").warmup_steps, ROBOSUITE.config(NFIQLConfig, "smoke").steps) == (5, 5)
    assert METAWORLD.config(ILConfig, "smoke").steps == 30 and (ROBOSUITE.config(ILConfig, "lite").steps, ROBOSUITE.config(ILConfig, "lite").batch_size) == (2000, 128)
    # the scale's shared preset still applies (smoke batch), and an explicit change wins
    assert ROBOSUITE.config(ILConfig, "smoke").batch_size == ILConfig.at("smoke").batch_size
    assert ROBOSUITE.config(ILConfig, "lite", steps=7).steps == 7
    assert ROBOSUITE.config(EvalConfig, "lite").episodes_per_task == 50 and METAWORLD.config(EvalConfig, "lite").episodes_per_task == 20
    smoke = METAWORLD.config(CollectConfig, "smoke")
    assert smoke.tasks == ("reach", "drawer-open", "pick-place") and smoke.episodes_per_task == 3
    robo = ROBOSUITE.config(CollectConfig, "lite")
    assert (robo.episodes_per_task, robo.cal_episodes, robo.cal_iters) == (60, 6, 3)
    with pytest.raises(ValueError, match="unknown scale"):
        METAWORLD.config(ILConfig, "huge")


def test_a_task_of_a_per_task_benchmark_gets_its_own_overrides_unless_the_caller_chose():
    # lite Square: 600 episodes and 12000 IL steps, Can 150 and 4000; Lift keeps the benchmark's 60 and 2000
    assert ROBOSUITE.config(CollectConfig, "lite", task="square").episodes_per_task == 600
    assert ROBOSUITE.config(CollectConfig, "lite", task="NutAssemblySquare").cal_iters == 3   # shared part kept
    assert ROBOSUITE.config(CollectConfig, "lite", task="lift").episodes_per_task == 60
    assert ROBOSUITE.config(ILConfig, "lite", task="square").steps == 12000
    assert ROBOSUITE.config(ILConfig, "lite", task="lift").steps == 2000
    assert ROBOSUITE.config(ILConfig, "lite", task="can").steps == 4000
    assert ROBOSUITE.config(ILConfig, "smoke", task="square").steps == 20   # another scale's entry never leaks
    assert ROBOSUITE.config(ILConfig, "lite", task="square", steps=5).steps == 5
    with pytest.raises(ValueError, match="unknown robosuite task 'stack'"):
        ROBOSUITE.config(ILConfig, "lite", task="stack")
    # for_task: the task's value where the caller left the scale's, the caller's value otherwise
    scale_cfg = ROBOSUITE.config(CollectConfig, "lite")
    assert ROBOSUITE.for_task(scale_cfg, "lite", "square").episodes_per_task == 600
    assert ROBOSUITE.for_task(scale_cfg, "lite", "lift") == scale_cfg
    chosen = ROBOSUITE.config(CollectConfig, "lite", episodes_per_task=10, workers=1)
    assert ROBOSUITE.for_task(chosen, "lite", "square") == chosen
    assert METAWORLD.for_task(METAWORLD.config(ILConfig, "lite"), "lite", "reach").steps == 8000


def test_names_files_and_lookups():
    assert METAWORLD.dataset_names() == ["metaworld"]
    assert ROBOSUITE.dataset_names(["can"]) == ["robosuite/can"]
    assert METAWORLD.dataset_file() == "metaworld_mt50.hdf5"
    assert ROBOSUITE.dataset_file("PickPlaceCan") == "robosuite_can.hdf5"
    assert of_dataset("robosuite/square") == (ROBOSUITE, "NutAssemblySquare")
    assert of_dataset("metaworld") == (METAWORLD, None)
    assert of_task("reach-v3") is METAWORLD and of_task("lift") is ROBOSUITE
    assert benchmark("robosuite") is ROBOSUITE and repr(ROBOSUITE) == "Benchmark('robosuite')"
    with pytest.raises(ValueError, match="unknown benchmark 'libero'"):
        benchmark("libero")
    with pytest.raises(ValueError, match="one dataset per task"):
        of_dataset("robosuite")
    with pytest.raises(ValueError, match="unknown task 'stack'"):
        of_task("stack")
    with pytest.raises(ValueError, match="name the task"):
        ROBOSUITE.dataset_file()


def test_miscal_slices_point_at_object_positions():
    assert METAWORLD.miscal_slices("reach") == list(mt50.SEEN_POSITIONS)
    for task in ROBOSUITE.tasks:
        (sl,) = ROBOSUITE.miscal_slices(task)
        parts = rt.split_obs(task, rt.join_obs(task, {k: [float(i)] * w for i, (k, w) in
                                                      enumerate(rt.obs_shapes(task).items())}))
        start = sum(rt.obs_shapes(task)[k] for k in rt.OBS_KEYS[:-1])
        assert sl == slice(start, start + 3) and parts["object"].shape[-1] >= 3


def test_env_args_follow_robomimics_layout():
    for b, tasks in ((METAWORLD, ["reach"]), (ROBOSUITE, ["Lift"])):
        args = b.env_args(tasks)
        assert set(args) == {"env_name", "env_type", "env_kwargs"}
    assert ROBOSUITE.env_args(["Lift"])["env_type"] == 1      # robomimic's EnvType.ROBOSUITE_TYPE
    assert ROBOSUITE.env_args(["Lift"])["env_kwargs"]["control_freq"] == 20
    assert METAWORLD.env_args(list(METAWORLD.tasks))["env_name"] == "MT50"


def test_no_benchmark_is_told_apart_by_its_name_outside_the_records():
    """Every consumer asks the record; a string test would be a second registry."""
    pattern = re.compile(r"""[=!]=\s*["'](metaworld|robosuite)["']|["'](metaworld|robosuite)["']\s*[=!]=""")
    files = [p for p in (ROOT / "romanflow_lite").rglob("*.py") if p.name != "benchmarks.py"]
    files += sorted((ROOT / "notebooks").glob("*.py"))
    hits = [f"{p.relative_to(ROOT)}:{i}" for p in files
            for i, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert not hits, f"benchmark names compared outside sim/benchmarks.py: {hits}"
