"""The pipeline on a real Slurm (tools/pipeline/slurm.py): the job plan, and the smoke run of
notebooks 00-02 through a single-node cluster (slurm_cluster.LocalCluster) giving the same
results files as the local runner with the same seeds; a failed job named with its log while the
others go on; a resubmission that skips what is done.

The cluster tests skip only where Slurm cannot start (not root, packages missing: `./run.sh
setup` installs them as root); in CI (ROMANFLOW_CI=1) they fail instead."""
import json
import os
from pathlib import Path

import pytest

from romanflow_lite.base.files import read_json, sha256_file
from romanflow_lite.tools.pipeline import slurm
from romanflow_lite.tools.pipeline.errors import PipelineError
from romanflow_lite.tools.pipeline.request import REPO_ROOT, Run, discover, manifest_of, select
from romanflow_lite.tools.pipeline.schedule import run_pipeline
from romanflow_lite.tools.pipeline.slurm_cluster import LocalCluster, why_unavailable


def _run(scale, only=None, options=None, tmp=Path("/tmp/never")):
    return Run(scale=scale, seed=0, run_dir=tmp / "run", data_dir=tmp / "data", cwd=REPO_ROOT,
               notebooks=tuple(select(discover(), only)), manifest=manifest_of(), options=options or {})


# -- the plan, no cluster ------------------------------------------------------------------------
def test_plan_splits_per_dataset_and_seed_and_waits_for_the_same_part_upstream(tmp_path):
    jobs = {j.name: j for j in slurm.plan(_run("lite", tmp=tmp_path))}
    parts_02 = [n for n in jobs if n.startswith("02_")]
    # MetaWorld: one dataset; robosuite: one per task; stage seeds 0-2 each
    assert len(parts_02) == 4 * 3
    assert jobs["02_robosuite_can_s1"].options == {"benchmarks": ["robosuite"], "job_seeds": [1],
                                                    "tasks": ["PickPlaceCan"]}
    assert jobs["02_robosuite_can_s1"].deps == ["00"]
    assert jobs["03_robosuite_can_s1"].deps == ["00", "02_robosuite_can_s1"]
    assert jobs["05_metaworld_s2"].deps == ["00", "02_metaworld_s2", "03_metaworld_s2"]
    assert sorted(jobs["02"].deps) == sorted(parts_02) and jobs["02"].whole
    assert jobs["06"].deps == ["02", "03", "05"] and jobs["06"].options is None
    assert jobs["01"].deps == []
    # every dependency is a job planned before it
    order = list(jobs)
    assert all(order.index(d) < order.index(n) for n, j in jobs.items() for d in j.deps)


def test_plan_follows_the_run_options(tmp_path):
    jobs = [j.name for j in slurm.plan(_run("lite", only="02", options={"benchmarks": ["metaworld"], "seeds": [1, 2]},
                                            tmp=tmp_path))]
    assert jobs == ["02_metaworld_s1", "02_metaworld_s2", "02"]


def test_settings_refuse_bad_values():
    with pytest.raises(PipelineError, match=r"--cpus must be a number >= 1, got 0"):
        slurm.SlurmSettings(cpus=0)
    with pytest.raises(PipelineError, match=r"--time-min must be a number >= 1"):
        slurm.SlurmSettings(time_min=0)


def test_no_slurm_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))  # no sbatch anywhere
    with pytest.raises(PipelineError, match=r"--executor slurm: no Slurm cluster here"):
        run_pipeline(scale="smoke", only="01", run_dir=tmp_path / "run", data_dir=tmp_path / "data",
                     slurm=slurm.SlurmSettings())


# -- a real cluster ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    reason = why_unavailable()
    if reason:
        if os.environ.get("ROMANFLOW_CI") == "1":
            pytest.fail(f"CI must run the Slurm tests: {reason}")
        pytest.skip(reason)
    with LocalCluster(tmp_path_factory.mktemp("slurm")) as c:
        saved = {k: os.environ.get(k) for k in c.env}
        os.environ.update(c.env)
        try:
            yield c
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


def _results(run_dir: Path) -> dict:
    """The results files of a run, by name: their parsed JSON, less the wall times (and the eval
    logs' reuse notes), which differ between runs by nature."""
    out = {}
    for path in sorted((run_dir / "results").glob("*.json")):
        data = read_json(path)
        if path.name.endswith("_summary.json"):
            data = {k: v for k, v in data.items() if not k.endswith("wall_s")}
        if path.name.endswith("_eval_log.json"):
            data = sorted((json.dumps({k: v for k, v in e.items() if k not in ("wall_s", "reused_from", "env_steps")},
                                      sort_keys=True) for e in data))
        out[path.name] = data
    return out


def test_smoke_00_02_on_slurm_gives_the_local_runners_results(cluster, tmp_path):
    cpus = cluster.cpus  # one job at a time with all CPUs: the local runner's threads
    local = run_pipeline(scale="smoke", only="00,01,02", run_dir=tmp_path / "local", data_dir=tmp_path / "data_l")
    assert all(e["status"] == "ok" for e in local["notebooks"].values())
    states = run_pipeline(scale="smoke", only="00,01,02", run_dir=tmp_path / "slurm", data_dir=tmp_path / "data_s",
                          slurm=slurm.SlurmSettings(partition=cluster.partition, cpus=cpus, mem_gb=4, time_min=20,
                                                    poll_s=1.0))
    assert set(states) == {"00", "01", "02_metaworld_s0", "02_robosuite_lift_s0", "02"}
    assert set(states.values()) == {"ok"}
    # the same datasets, checkpoints and results
    for name in ("metaworld_mt50.hdf5", "robosuite_lift.hdf5"):
        assert sha256_file(tmp_path / "data_l" / "smoke" / name) == sha256_file(tmp_path / "data_s" / "smoke" / name)
    for ckpt in sorted((tmp_path / "local" / "checkpoints").glob("02_*.pt")):
        assert sha256_file(ckpt) == sha256_file(tmp_path / "slurm" / "checkpoints" / ckpt.name), ckpt.name
    assert _results(tmp_path / "local") == _results(tmp_path / "slurm")
    il = read_json(tmp_path / "slurm" / "results" / "il_results.json")
    assert set(il) == {"metaworld", "robosuite"}
    # one record and one executed copy per job; the whole notebook's stamp, as the local runner's
    jobs = tmp_path / "slurm" / "notebooks" / "jobs"
    for name in states:
        record = read_json(jobs / f"{name}.json")
        assert record["status"] == "ok" and record["wall_s"] > 0 and record["slurm_job_id"]
    assert (jobs / "02_metaworld_s0.ipynb").exists()
    assert (tmp_path / "slurm" / "notebooks" / "02_imitation_learning.done.json").exists()
    timings = read_json(tmp_path / "slurm" / "timings.json")
    assert timings["notebooks"]["02_imitation_learning"]["status"] == "ok"

    # submitting again: everything is done, nothing is submitted
    again = run_pipeline(scale="smoke", only="00,01,02", run_dir=tmp_path / "slurm", data_dir=tmp_path / "data_s",
                         slurm=slurm.SlurmSettings(partition=cluster.partition, cpus=cpus, poll_s=1.0))
    assert again == {}


def test_a_failed_job_is_named_with_its_log_and_the_others_go_on(cluster, tmp_path):
    # 02 without 00's data fails in each part; 01 (the toy flow) needs nothing and still runs
    with pytest.raises(PipelineError) as err:
        run_pipeline(scale="smoke", only="01,02", run_dir=tmp_path / "run", data_dir=tmp_path / "data",
                     options={"benchmarks": ["metaworld"]},
                     slurm=slurm.SlurmSettings(partition=cluster.partition, cpus=1, mem_gb=2, time_min=10, poll_s=1.0))
    message = str(err.value)
    assert "02_metaworld_s0 failed (log " in message and "_log.err)" in message
    assert "02 cancelled" in message  # the whole-notebook job waited for the failed part: never ran
    record = read_json(tmp_path / "run" / "notebooks" / "jobs" / "01.json")
    assert record["status"] == "ok"
    failed = read_json(tmp_path / "run" / "notebooks" / "jobs" / "02_metaworld_s0.json")
    assert failed["status"] == "failed" and "notebook 00" in failed["error"]
