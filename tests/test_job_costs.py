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
    assert "| 02_a_s0 | 02 | 2 | 5.0 | 10.0 |" in table
    assert "Critical path: 0.2 h (00 -> 02_a_s0 -> 03_a_s0)" in table


def test_a_skipped_dependency_adds_nothing():
    costs = job_costs([rec("03_a_s0", 60, 60, ["00", "02_a_s0"])])  # 00 and 02 were done before
    assert costs["critical_path_s"] == 60 and costs["critical_path"] == ["03_a_s0"]
    assert job_costs([])["critical_path"] == [] and job_costs_table(job_costs([]), 2) == ""
