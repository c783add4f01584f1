"""Cluster jobs of one notebook merge their rows into one results file: none is lost when they
finish together (base.files.locked around Evaluator.save_results and RunFolder.save_summary)."""
import multiprocessing as mp

import pytest

from romanflow_lite.base import results as res
from romanflow_lite.evaluator import Evaluator
from romanflow_lite.run_folder import RunFolder
from romanflow_lite.run_options import RunOptions

JOBS, ROUNDS = 6, 4


def _job(run_dir, data_dir, seed, barrier):
    folder = RunFolder("03", "smoke", 0, run_dir, data_dir, ["metaworld"], options=RunOptions.make(job_seeds=[seed]))
    for r in range(ROUNDS):
        evaluator = Evaluator(folder)
        res.add_result(evaluator.results, "metaworld", f"method {r}", seed,
                       {"reach": {"successes": seed % 3, "episodes": 3}})
        evaluator.eval_log.append({"dataset": "metaworld", "method": f"method {r}", "seed": seed})
        barrier.wait()  # every job saves at the same moment
        evaluator.save_results()
        folder.save_summary({"seeds": {str(seed): r}}, keep=("seeds",))


@pytest.mark.parametrize("trial", range(2))
def test_jobs_saving_at_once_lose_no_row(tmp_path, trial):
    ctx = mp.get_context("fork")
    barrier = ctx.Barrier(JOBS)
    procs = [ctx.Process(target=_job, args=(tmp_path / "run", tmp_path / "data", s, barrier)) for s in range(JOBS)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    folder = RunFolder("03", "smoke", 0, tmp_path / "run", tmp_path / "data", ["metaworld"])
    merged = res.load_results(folder.paths.results / "nfiql_results.json")
    assert sorted(merged["metaworld"]) == [f"method {r}" for r in range(ROUNDS)]
    for r in range(ROUNDS):
        assert sorted(map(int, merged["metaworld"][f"method {r}"])) == list(range(JOBS))
    from romanflow_lite.base.files import read_json
    log = read_json(folder.paths.results / "nfiql_eval_log.json")
    assert len(log) == JOBS * ROUNDS
    summary = read_json(folder.paths.results / "nfiql_summary.json")
    assert summary["seeds"] == {str(s): ROUNDS - 1 for s in range(JOBS)}


def test_job_seeds_narrow_the_seeds_a_notebook_runs_not_the_runs(tmp_path):
    folder = RunFolder("05", "lite", 0, tmp_path / "run", tmp_path / "data", ["metaworld"],
                       options=RunOptions.make(job_seeds=[1]))
    assert folder.run_seeds("metaworld") == [0, 1, 2]
    assert folder.seeds("metaworld") == [1]
    whole = RunFolder("05", "lite", 0, tmp_path / "run", tmp_path / "data", ["metaworld"], options=RunOptions())
    assert whole.seeds("metaworld") == whole.run_seeds("metaworld") == [0, 1, 2]


def test_job_seeds_outside_the_runs_seeds_are_refused(tmp_path):
    folder = RunFolder("02", "lite", 0, tmp_path / "run", tmp_path / "data", ["metaworld"],
                       options=RunOptions.make(job_seeds=[3]))
    with pytest.raises(ValueError, match=r"job_seeds=\[3\]: metaworld's stage seeds are \[0, 1, 2\]"):
        folder.seeds("metaworld")
