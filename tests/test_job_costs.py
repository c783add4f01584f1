"""The cost of a run from its jobs' records: totals and the critical path, by hand."""
from romanflow_lite.tools.report.costs import job_costs, job_costs_table


def rec(job, wall, cpu, deps=(), status="ok"):
    return dict(job=job, notebook=job[:2], wall_s=wall, cpu_s=cpu, cpus=2, deps=list(deps), status=status)


def test_critical_path_is_the_longest_chain_of_walls():
    records = [rec("00", 100, 150), rec("01", 500, 400),
               rec("02_a_s0", 300, 600, ["00"]), rec("02_a_s1", 50, 90, ["00"]),
               rec("02", 20, 30, ["02_a_s0", "02_a_s1"]), rec("03_a_s0", 200, 380, ["00", "02_a_s0"]),
               rec("03_a_s1", 900, 1, ["00", "02_a_s1"], status="failed")]
    costs = job_costs(records)
    # by hand: chains 00-02_a_s0-03_a_s0 = 600, 00-02_a_s0-02 = 420, 01 = 500; the failed job counts nothing
    assert costs["critical_path"] == ["00", "02_a_s0", "03_a_s0"]
    assert costs["critical_path_s"] == 600
    assert costs["total_cpu_s"] == 150 + 400 + 600 + 90 + 30 + 380
    assert "03_a_s1" not in costs["jobs"]
    table = job_costs_table(costs, cores=2)
    assert "| 02_a_s0 | 02 | 2 | 5.0 | 10.0 | 1 |" in table
    assert "Critical path: 0.2 h (00 -> 02_a_s0 -> 03_a_s0)" in table


def test_a_skipped_dependency_adds_nothing():
    costs = job_costs([rec("03_a_s0", 60, 60, ["00", "02_a_s0"])])  # 00 and 02 were done before
    assert costs["critical_path_s"] == 60 and costs["critical_path"] == ["03_a_s0"]
    assert job_costs([])["critical_path"] == [] and job_costs_table(job_costs([]), 2) == ""


def test_a_job_run_more_than_once_counts_every_run(tmp_path):
    from romanflow_lite.base.files import write_json
    from romanflow_lite.tools.pipeline.slurm import earlier_attempts
    path = tmp_path / "03_a_s0.json"
    assert earlier_attempts(path) == []
    # killed with its node: its last heartbeat said 40 s of wall, 70 of CPU
    write_json(path, {**rec("03_a_s0", 40, 70, status="running"), "slurm_job_id": "7", "started": "t0"})
    first = earlier_attempts(path)
    assert first == [{"slurm_job_id": "7", "started": "t0", "status": "interrupted", "wall_s": 40, "cpu_s": 70}]
    write_json(path, {**rec("03_a_s0", 100, 150, status="ok"), "attempts": first, "slurm_job_id": "8"})
    assert [a["slurm_job_id"] for a in earlier_attempts(path)] == ["7", "8"]
    write_json(path, {"job": "03_a_s0", "status": "running", "attempts": first})  # killed before a heartbeat
    assert earlier_attempts(path) == first
    costs = job_costs([{**rec("03_a_s0", 100, 150, ["00"]), "attempts": first}, rec("00", 10, 5)])
    assert costs["jobs"]["03_a_s0"]["cpu_s"] == 150 + 70 and costs["jobs"]["03_a_s0"]["attempts"] == 2
    assert costs["critical_path_s"] == 10 + 100 + 40 and costs["total_cpu_s"] == 225
    assert "| 03_a_s0 | 03 | 2 | 2.3 | 3.7 | 2 |" in job_costs_table(costs, 2)


def test_a_running_jobs_record_says_what_it_has_spent(tmp_path):
    import subprocess
    import sys
    import time

    from romanflow_lite.base.files import read_json
    from romanflow_lite.tools.pipeline.slurm import heartbeat
    path = tmp_path / "j.json"
    record = {"job": "j", "status": "running"}
    with heartbeat(path, record, time.perf_counter(), 0.0, every=0.2):
        # a child that burns 0.8 s of CPU, says so, and lives on
        child = subprocess.Popen([sys.executable, "-c", "import time\nt = time.process_time()\n"
                                  "while time.process_time() - t < 0.8: pass\nprint('busy', flush=True)\ntime.sleep(3)"],
                                 stdout=subprocess.PIPE, text=True)
        assert child.stdout.readline().strip() == "busy"
        time.sleep(0.6)  # a few heartbeats later
        beat = read_json(path)
        child.wait()
    assert beat["status"] == "running" and beat["wall_s"] > 0
    assert beat["cpu_s"] >= 0.8  # the live child's CPU seconds, counted before it ends
