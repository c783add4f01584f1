"""The run layer: data preparation, the run folder (names, seeds, checkpoints, summaries, tables),
run options, and the evaluator (held-out rollouts, reuse across notebooks, merged results)."""
import json
from dataclasses import replace

import numpy as np
import pytest

import romanflow_lite  # noqa: F401
from romanflow_lite import il, prepare, series
from romanflow_lite.evaluator import Evaluator
from romanflow_lite.run_folder import RunFolder
from romanflow_lite.run_options import OPTIONS_ENV, RunOptions
from romanflow_lite.config import EvalConfig
from romanflow_lite.datasets import Dataset, write_dataset
from romanflow_lite.sim.benchmarks import METAWORLD
from romanflow_lite.sim.rollout import zero_policy
from romanflow_lite.base.results import load_results

from conftest import make_episode


def fake_episodes(tasks=("reach", "push"), per_task=4, T=15, seed=0):
    rng = np.random.default_rng(seed)
    return [make_episode(rng, T, 39, 4, task=task, operator="clean" if i % 2 else "eps", goal_id=i,
                         seed=i, demo=f"demo_{n}")
            for n, (task, i) in enumerate((t, i) for t in tasks for i in range(per_task))]

def test_prepare_windows_with_the_records_chunk_and_restrict_keeps_the_split():
    ds = Dataset(path="fake.hdf5", attrs={}, episodes=fake_episodes(per_task=6))
    data = prepare.prepare(ds, METAWORLD, val_fraction=0.34)
    assert data.train.H == METAWORLD.chunk and data.n_tasks == 50 and data.obs_dim == 39
    assert data.tasks == ["push", "reach"] and data.task_index == METAWORLD.task_index()
    sub = prepare.restrict(data, lambda ep: ep.attrs["operator"] == "clean")
    assert all(ep.attrs["operator"] == "clean" for ep in sub.train_episodes + sub.val_episodes)
    assert {id(e) for e in sub.train_episodes} <= {id(e) for e in data.train_episodes}
    assert {id(e) for e in sub.val_episodes} <= {id(e) for e in data.val_episodes}
    assert len(sub.train) == sum(len(ep) for ep in sub.train_episodes)
    with pytest.raises(ValueError, match="pass the filter"):
        prepare.restrict(data, lambda ep: False)
    with pytest.raises(ValueError, match="too few episodes"):
        prepare.prepare(Dataset(path="one.hdf5", attrs={}, episodes=fake_episodes(per_task=1)), METAWORLD, 0.1)


def test_run_options_come_from_the_environment_and_unknown_ones_are_refused(monkeypatch):
    monkeypatch.setenv(OPTIONS_ENV, json.dumps({"seeds": [1, 2], "baselines": False}))
    opts = RunOptions.from_env()
    assert opts.seeds == (1, 2) and opts.baselines is False and opts.skip_evaluated is False
    assert opts.ablation_benchmarks is None
    assert RunOptions.make(ablation_benchmarks=["metaworld"]).ablation_benchmarks == ("metaworld",)
    with pytest.raises(ValueError, match=r"unknown run option\(s\) \['seed'\]"):
        RunOptions.make(seed=3)
    monkeypatch.setenv(OPTIONS_ENV, "{not json")
    with pytest.raises(ValueError, match="ROMANFLOW_OPTIONS is not JSON"):
        RunOptions.from_env()


def test_names_seeds_configs_and_checkpoints(tmp_path):
    stage = RunFolder("03", "smoke", 0, tmp_path / "run", tmp_path / "data", options=RunOptions())
    assert stage.names == ["metaworld", "robosuite/lift"]          # smoke: notebook 00's datasets
    assert stage.seeds("metaworld") == [0] and stage.seeds("robosuite/lift") == [0]
    lite = RunFolder("03", "lite", 0, tmp_path / "run", tmp_path / "data",
                        options=RunOptions(tasks=("can",)))
    assert lite.names == ["metaworld", "robosuite/can"] and lite.seeds("metaworld") == [0, 1, 2]
    assert RunFolder("03", "lite", 0, tmp_path / "r", tmp_path / "d", ["metaworld"],
                        RunOptions(seeds=(2,))).seeds("metaworld") == [2]
    only_mw = RunFolder("03", "lite", 0, tmp_path / "r", tmp_path / "d",
                           options=RunOptions(benchmarks=("metaworld",)))
    assert only_mw.names == ["metaworld"]                          # the run option narrows BENCHMARKS
    with pytest.raises(ValueError, match=r"no benchmark selected .*\['robosuite'\]"):
        RunFolder("03", "lite", 0, tmp_path / "r", tmp_path / "d", ["robosuite"],
                     RunOptions(benchmarks=("metaworld",)))
    flow = stage.flow_config("robosuite/lift")
    assert (flow.chunk, flow.action_dim) == (10, 7)
    assert stage.checkpoint(series.NFIQL, "robosuite/lift", seed=1, tag="_b2").name == \
        f"{series.NFIQL}_robosuite_lift_s1_b2.pt"
    with pytest.raises(FileNotFoundError, match=r"run notebook 02 first") as err:
        stage.upstream(series.IL_FLOW, "metaworld")
    assert str((tmp_path / "run").resolve()) in str(err.value)     # an absolute path in the message


def test_evaluate_on_held_out_layouts_and_merge_results(tmp_path):
    folder = RunFolder("03", "smoke", 0, tmp_path / "run", tmp_path / "data", ["metaworld"], RunOptions())
    with pytest.raises(FileNotFoundError, match=r"no dataset 'metaworld' at scale smoke; run notebook 00 first"):
        Evaluator(folder).evaluate("metaworld", "zero", zero_policy(4, 5), seed=0)  # never generated here
    path = tmp_path / "data" / "smoke" / METAWORLD.dataset_file()
    write_dataset(path, fake_episodes(), {"env": "metaworld"}, progress=False)
    stage = Evaluator(folder)
    counts = stage.evaluate("metaworld", "zero", zero_policy(4, 5), seed=0)
    assert counts == {"push": {"successes": 0, "episodes": 2}, "reach": {"successes": 0, "episodes": 2}}
    # smoke episodes end after EvalConfig.max_steps (a failure), not the 200-step horizon
    assert stage.eval_log[0]["episodes"] == 4 and stage.eval_log[0]["env_steps"] == 4 * 60
    stage.save_results()
    # a second run with another seed adds its row, and the first row stays
    again = Evaluator(RunFolder("03", "smoke", 0, tmp_path / "run", tmp_path / "data", ["metaworld"],
                                RunOptions(skip_evaluated=True)))
    again.evaluate("metaworld", "zero", None, seed=0)              # kept: the policy is never called
    again.evaluate("metaworld", "zero", zero_policy(4, 5), seed=1)
    merged = again.save_results()
    assert merged == load_results(tmp_path / "run" / "results" / "nfiql_results.json")
    assert sorted(merged["metaworld"]["zero"]) == ["0", "1"]
    assert len(json.loads((tmp_path / "run" / "results" / "nfiql_eval_log.json").read_text())) == 2
    tables = folder.write_tables(merged, lambda b: f"# {b.title}", ["zero"])
    assert "| zero |" in tables["metaworld"] and (tmp_path / "run" / "tables" / "03_nfiql_metaworld.md").exists()
    with pytest.raises(ValueError, match="is a report placeholder"):  # the report resolves those
        again.evaluate("metaworld", series.ONE_STEP, zero_policy(4, 5), seed=0)


def test_an_evaluation_of_the_same_checkpoint_is_reused_by_later_notebooks(tmp_path):
    """IL and 03's NF-IQL appear again in 04 and 05: same checkpoint bytes, policy, temperature,
    seed and layouts -> the counts of the first evaluation, without a rollout."""
    run, data = tmp_path / "run", tmp_path / "data"
    write_dataset(data / "smoke" / METAWORLD.dataset_file(), fake_episodes(), {"env": "metaworld"}, progress=False)
    ckpt = run / "checkpoints" / series.checkpoint_name(series.IL_FLOW, "metaworld")
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"weights")
    first = Evaluator(RunFolder("02", "smoke", 0, run, data, ["metaworld"], RunOptions()))
    counts = first.evaluate("metaworld", "IL", zero_policy(4, 5), 0, temperature=0.5, source=(ckpt, "policy"))
    first.save_results()
    key = json.loads((run / "results" / "il_eval_log.json").read_text())[0]["policy_key"]

    later = Evaluator(RunFolder("04", "smoke", 0, run, data, ["metaworld"], RunOptions()))
    assert later.evaluate("metaworld", "IL row of 04", None, 0, temperature=0.5, source=(ckpt, "policy")) == counts
    assert later.eval_log[-1]["reused_from"] == "il_results.json" and later.eval_log[-1]["policy_key"] == key
    assert later.eval_log[-1]["env_steps"] == 0
    # anything that changes the counts is a new key: temperature, seed, the policy in the file, its bytes
    for changed in (dict(temperature=0.3), dict(seed=1), dict(part="other")):
        called = []
        policy = zero_policy(4, 5)
        later.evaluate("metaworld", "again", lambda o, t: called.append(1) or policy(o, t),
                       changed.get("seed", 0), temperature=changed.get("temperature", 0.5),
                       source=(ckpt, changed.get("part", "policy")))
        assert called, changed
    # so is the pool size: the policy's noise draws go to other episodes
    key_now = later.policy_key("metaworld", (ckpt, "policy"), 0, 5, 0.5)
    small = RunFolder("04", "smoke", 0, run, data, ["metaworld"], RunOptions())
    small.config = lambda cls, name, **c: replace(RunFolder.config(small, cls, name, **c), max_envs=7) \
        if cls is EvalConfig else RunFolder.config(small, cls, name, **c)
    smaller = Evaluator(small)
    assert key_now == key and smaller.policy_key("metaworld", (ckpt, "policy"), 0, 5, 0.5) != key
    ckpt.write_bytes(b"retrained")
    assert later.reusable("metaworld", later.policy_key("metaworld", (ckpt, "policy"), 0, 5, 0.5)) is None
    # a row evaluated again later under its method and seed holds other counts: never reused
    ckpt.write_bytes(b"weights")
    other = run / "checkpoints" / "other.pt"
    other.write_bytes(b"other weights")
    redo = Evaluator(RunFolder("02", "smoke", 0, run, data, ["metaworld"], RunOptions()))
    redo.evaluate("metaworld", "IL", zero_policy(4, 5), 0, temperature=0.5, source=(other, "policy"))
    redo.save_results()
    assert redo.reusable("metaworld", key) is None


def test_inputs_identify_the_dataset_and_upstream_files_by_sha256(tmp_path):
    import hashlib
    stage = RunFolder("03", "smoke", 0, tmp_path / "run", tmp_path / "data", ["metaworld"], RunOptions())
    path = tmp_path / "data" / "smoke" / METAWORLD.dataset_file()
    manifest = write_dataset(path, fake_episodes(), {"env": "metaworld"}, progress=False)
    ckpt = tmp_path / "run" / "checkpoints" / series.checkpoint_name(series.IL_FLOW, "metaworld")
    ckpt.write_bytes(b"weights")
    got = stage.inputs("metaworld", il_flow=ckpt)
    assert got == {"dataset": manifest["sha256"], "il_flow": hashlib.sha256(b"weights").hexdigest()}
    assert manifest["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert stage.consumed == {"dataset metaworld": manifest["sha256"], ckpt.name: got["il_flow"]}


def test_relative_paths_mean_the_project_root_wherever_the_kernel_runs(tmp_path, monkeypatch):
    """JupyterLab runs kernels in notebooks/, the pipeline in the root: "runs/smoke" is one folder."""
    from romanflow_lite.sim import collect
    from romanflow_lite.base.files import PROJECT_ROOT, project_path
    monkeypatch.chdir(PROJECT_ROOT / "notebooks")
    assert project_path("runs/smoke") == PROJECT_ROOT / "runs" / "smoke"
    assert project_path(tmp_path) == tmp_path
    assert collect.dataset_path("data", "smoke", "metaworld") == PROJECT_ROOT / "data" / "smoke" / "metaworld_mt50.hdf5"


def test_filtered_bc_needs_successes_in_both_parts_of_the_split(tmp_path, capsys):
    from romanflow_lite.config import ILConfig
    stage = RunFolder("03", "smoke", 0, tmp_path / "run", tmp_path / "data", ["metaworld"], RunOptions())
    data = prepare.prepare(Dataset(path="fake.hdf5", attrs={}, episodes=fake_episodes()), METAWORLD, 0.25)
    ckpt = stage.checkpoint(series.FILTERED_BC, "metaworld")
    assert il.train_filtered("bc", data, stage.flow_config("metaworld"), ILConfig.at("smoke"), ckpt) is None
    assert "filtered BC skipped" in capsys.readouterr().out                         # no success at all
    assert not ckpt.exists()


def test_a_summary_keeps_what_an_earlier_run_of_other_seeds_recorded(tmp_path):
    stage = RunFolder("03", "smoke", 0, tmp_path / "run", tmp_path / "data", ["metaworld"], RunOptions())
    stage.save_summary({"train": {"a/s0": 1, "a/s1": 2}, "wall": 5.0, "seeds": {"a": [0, 1]}},
                       keep=("train",))
    out = stage.save_summary({"train": {"a/s1": 3, "a/s2": 4}, "wall": 7.0, "seeds": {"a": [2]}},
                             keep=("train",))
    assert out == {"train": {"a/s0": 1, "a/s1": 3, "a/s2": 4}, "wall": 7.0, "seeds": {"a": [2]}}
    assert json.loads((tmp_path / "run" / "results" / "nfiql_summary.json").read_text()) == out
