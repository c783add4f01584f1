"""LocalCluster, a real single-node Slurm (munged, slurmctld, slurmd as root): sbatch, a submitit
job array, a failing job, the stand-in sacct, and no daemon left behind.

Needs Debian's Slurm and root; `./run.sh setup` installs it. Without them the cluster tests
skip, except in CI (ROMANFLOW_CI=1), where they fail: set-up must have installed Slurm there.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cloudpickle
import pytest
import submitit
from submitit.core.utils import FailedJobError

from romanflow_lite.tools.pipeline import slurm_cluster
from romanflow_lite.tools.pipeline.slurm_cluster import (PACKAGES, LocalCluster,
                                                         SlurmClusterError, usable_memory_mb,
                                                         why_unavailable)

# The jobs cannot import this module (pytest put tests/ on its own sys.path, not theirs), so
# cloudpickle ships its functions by value.
cloudpickle.register_pickle_by_value(sys.modules[__name__])


def square(x):
    return x * x


def divide(a, b):
    return a / b


def need_slurm() -> None:
    reason = why_unavailable()
    if reason is None:
        return
    if os.environ.get("ROMANFLOW_CI") == "1":
        pytest.fail(f"CI needs Slurm: {reason}")
    pytest.skip(reason)


def live_processes_naming(text: str) -> list[str]:
    """Command lines of the live (not zombie) processes whose command line or environment
    contains text: a daemon started with a path in the cluster's folder, or a slurmstepd
    whose SLURM_CONF is the cluster's."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            if (d / "stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
                continue
            cmdline = (d / "cmdline").read_bytes()
            if text.encode() in cmdline or text.encode() in (d / "environ").read_bytes():
                found.append(cmdline.replace(b"\0", b" ").decode(errors="replace"))
        except OSError:
            continue
    return found


def wait_done(jobs, timeout_s: float = 60.0) -> None:
    """job.result() waits forever; fail instead when the cluster does not finish the jobs."""
    deadline = time.monotonic() + timeout_s
    while not all(job.done() for job in jobs):
        assert time.monotonic() < deadline, f"jobs not done in {timeout_s} s: {jobs}"
        time.sleep(0.3)


def squeue_states(job_id: str) -> dict[str, str]:
    out = subprocess.run(["squeue", "--noheader", "--states=all", f"--jobs={job_id}",
                          "--format=%i %T"], capture_output=True, text=True, check=True)
    return dict(line.split() for line in out.stdout.splitlines())


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    need_slurm()
    folder = tmp_path_factory.mktemp("slurm")
    with pytest.MonkeyPatch.context() as mp:
        with LocalCluster(folder) as c:
            for key, value in c.env.items():
                mp.setenv(key, value)  # submitit runs sbatch/squeue/sacct with os.environ
            yield c
    assert live_processes_naming(str(folder)) == []


# ---- without a cluster


def test_usable_memory_is_memtotal_less_a_margin(tmp_path):
    meminfo = tmp_path / "meminfo"
    meminfo.write_text("MemFree:  1000 kB\nMemTotal:       2097152 kB\n")
    assert usable_memory_mb(str(meminfo)) == int(2048 * 0.95)


def test_missing_slurm_names_the_packages_and_the_setup(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))  # sbatch lives in /usr/bin: not found now
    reason = why_unavailable()
    assert reason and "sbatch" in reason and PACKAGES in reason and "./run.sh setup" in reason
    with pytest.raises(SlurmClusterError, match="./run.sh setup"):
        LocalCluster(tmp_path / "slurm").start()
    assert not (tmp_path / "slurm").exists()


def test_not_root_is_refused(monkeypatch):
    monkeypatch.setattr(slurm_cluster.shutil, "which", lambda *a, **k: "/usr/bin/true")
    monkeypatch.setattr(slurm_cluster.os, "geteuid", lambda: 1000)
    assert "root" in why_unavailable()


# ---- the cluster


def test_sbatch_wait_runs_a_script(cluster, tmp_path):
    script = tmp_path / "job.sh"
    script.write_text("#!/bin/sh\necho \"$((6 * 7)) $SLURM_JOB_ID $SLURM_JOB_PARTITION\"\n")
    out = subprocess.run(["sbatch", "--parsable", "--wait", "-c", "1",
                          f"--output={tmp_path}/out-%j.txt", str(script)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    job_id = out.stdout.strip()
    assert (tmp_path / f"out-{job_id}.txt").read_text() == f"42 {job_id} {cluster.partition}\n"


def test_submitit_job_array_completes(cluster, tmp_path):
    executor = submitit.AutoExecutor(folder=tmp_path)
    assert executor.cluster == "slurm"
    executor.update_parameters(slurm_partition=cluster.partition, cpus_per_task=1, timeout_min=2)
    xs = [3, 4, 5]
    jobs = executor.map_array(square, xs)
    wait_done(jobs)
    assert [job.result() for job in jobs] == [x * x for x in xs]
    array = jobs[0].job_id.split("_")[0]
    assert [job.job_id for job in jobs] == [f"{array}_{i}" for i in range(len(xs))]
    jobs[0].get_info(mode="force")  # the states come from one (stand-in) sacct call
    assert [job.state for job in jobs] == ["COMPLETED"] * len(xs)
    assert squeue_states(array) == {job.job_id: "COMPLETED" for job in jobs}


def test_a_failing_job_reports_its_exception(cluster, tmp_path):
    executor = submitit.AutoExecutor(folder=tmp_path)
    executor.update_parameters(slurm_partition=cluster.partition, cpus_per_task=1, timeout_min=2)
    job = executor.submit(divide, 1, 0)
    wait_done([job])
    with pytest.raises(FailedJobError, match="ZeroDivisionError"):
        job.result()
    assert "ZeroDivisionError: division by zero" in job.stderr()
    assert job.get_info(mode="force")["State"] == "FAILED"
    assert squeue_states(job.job_id) == {job.job_id: "FAILED"}


def test_real_sacct_has_no_accounting_and_the_stand_in_answers(cluster, tmp_path):
    real = shutil.which("sacct", path=os.defpath + ":/usr/bin")
    out = subprocess.run([real, "-j", "1"], capture_output=True, text=True)
    assert out.returncode != 0 and "accounting storage is disabled" in out.stdout + out.stderr
    assert shutil.which("sacct") == str(cluster.folder / "bin" / "sacct")
    job_id = subprocess.run(["sbatch", "--parsable", "--wait", "--output=/dev/null",
                             "--wrap", "exit 3"], capture_output=True, text=True,
                            timeout=60).stdout.strip()
    out = subprocess.run(["sacct", "-o", "JobID,State,NodeList", "--parsable2", "-j", job_id,
                          "-j", "999999999"], capture_output=True, text=True, check=True)
    assert out.stdout == f"JobID|State|NodeList\n{job_id}|FAILED|{cluster.node}\n"


def test_stop_leaves_nothing_even_when_the_body_raises(tmp_path):
    need_slurm()
    folder = tmp_path / "slurm"
    with pytest.raises(RuntimeError, match="the body failed"):
        with LocalCluster(folder) as c:
            env = {**os.environ, **c.env}
            subprocess.run(["sbatch", "--output=/dev/null", "--wrap", "sleep 300"], env=env,
                           check=True, capture_output=True)
            deadline = time.monotonic() + 30
            while not any("sleep 300" in p for p in live_processes_naming(str(c.conf))):
                assert time.monotonic() < deadline, "the job never started"
                time.sleep(0.2)
            raise RuntimeError("the body failed")
    assert live_processes_naming(str(folder)) == []
    assert c.status() == {"munged": False, "slurmctld": False, "slurmd": False, "node": ""}


def test_a_node_that_never_gets_idle_times_out_with_the_logs(tmp_path):
    need_slurm()
    folder = tmp_path / "slurm"
    # more memory than the machine has: slurmctld drains the node when slurmd registers
    cluster = LocalCluster(folder, memory_mb=10**8, timeout_s=4)
    with pytest.raises(SlurmClusterError, match="(?s)timed out after 4 s.*Low RealMemory"):
        cluster.start()
    assert live_processes_naming(str(folder)) == []


def test_the_command_line_starts_and_stops_a_cluster_across_processes(tmp_path):
    need_slurm()
    folder = tmp_path / "slurm"
    cli = [sys.executable, "-m", "romanflow_lite.tools.pipeline.slurm_cluster"]

    def run(command):
        return subprocess.run(cli + [command, "--dir", str(folder)], capture_output=True,
                              text=True, timeout=120)
    try:
        start = run("start")
        assert start.returncode == 0, start.stderr
        assert f"export SLURM_CONF='{folder}/slurm.conf'" in start.stdout.splitlines()
        status = run("status")
        assert (status.returncode, status.stdout) == (
            0, "munged=up slurmctld=up slurmd=up node=idle\n")
        again = run("start")
        assert again.returncode == 1 and "already runs" in again.stderr
    finally:
        stop = run("stop")
    assert stop.returncode == 0, stop.stderr
    assert live_processes_naming(str(folder)) == []
    status = run("status")
    assert (status.returncode, status.stdout) == (
        1, "munged=down slurmctld=down slurmd=down node=-\n")
