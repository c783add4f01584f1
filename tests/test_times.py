"""Each notebook's Time line and the README's time column are the ones generated from the
recorded runs (tools/report/times.py), so a notebook never states a time no run measured."""
import json

import pytest

from romanflow_lite.tools.report import times as tm
from romanflow_lite.tools.report.readme import README


def test_every_notebooks_time_line_is_generated_from_the_recorded_runs():
    recorded = tm.recorded_times()
    assert tm.stale_notebooks(recorded) == [], "run python -m romanflow_lite.tools.report times"
    assert tm.readme_table(README.read_text(), recorded) == README.read_text(), \
        "README's time column is stale: run python -m romanflow_lite.tools.report times"


def test_smoke_times_keep_the_series_three_minute_convention():
    smoke = tm.recorded_times()["smoke"]
    assert smoke, "no smoke run recorded in data/reference/times.json"
    assert all(0 < s <= 180 for s in smoke.values()), smoke


def test_minutes_and_lines_by_hand():
    assert [tm.minutes(s) for s in (None, 20, 60, 150, 599, 2400)] == [
        "not measured yet", "under 1 min", "about 1 min", "about 2.5 min", "about 10 min", "about 40 min"]
    t = {"smoke": {"03_nfiql": 90}, "lite": {"03_nfiql": 2400, "00_offline_data": 600}, "reference": {}}
    assert tm.time_line("03_nfiql", t) == ("# **Time:** smoke about 1.5 min, lite about 40 min, reference mode "
                                          "not measured yet on the 2-core CPU")
    assert tm.time_line("00_offline_data", t) == "# **Time:** smoke not measured yet, lite about 10 min on the 2-core CPU"
    assert tm.readme_cell("03_nfiql", t) == "1.5 min / 40 min / not measured"


def part(tmp_path, notebooks, jobs=None):
    p = tmp_path / "lite" / "metaworld-robosuite"
    (p / "notebooks" / "jobs").mkdir(parents=True)
    (p / "provenance.json").write_text("{}")
    (p / "timings.json").write_text(json.dumps({"scale": "lite", "notebooks": {
        n: {"ok": True, "wall_s": s} for n, s in notebooks.items()}}))
    for name, rec in (jobs or {}).items():
        (p / "notebooks" / "jobs" / f"{name}.json").write_text(json.dumps(rec))
    return p


def test_a_cluster_runs_notebook_time_is_the_sum_of_its_jobs(tmp_path):
    part(tmp_path, {"02_imitation_learning": 30.0, "06_latency": 50.0},
         {"02_metaworld_s0": {"status": "ok", "wall_s": 600}, "02_metaworld_s1": {"status": "ok", "wall_s": 700},
          "02": {"status": "ok", "wall_s": 30}, "02_robosuite_lift_s0": {"status": "failed", "wall_s": 5},
          "02.timings": {"status": "ok", "wall_s": 1e9}})
    lite = tm.recorded_times(tmp_path)["lite"]
    assert lite == {"02_imitation_learning": 1330.0, "06_latency": 50.0}


def test_record_refuses_the_wrong_scale_and_keeps_other_modes(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "timings.json").write_text(json.dumps({"scale": "smoke", "cpu_count": 2, "notebooks": {
        "02_imitation_learning": {"ok": True, "wall_s": 61.24, "skipped_last_run": False},
        "03_nfiql": {"ok": True, "wall_s": 5.0, "skipped_last_run": True}}}))
    with pytest.raises(ValueError, match="a reference record needs a lite run"):
        tm.record("reference", run, tmp_path)
    assert tm.record("smoke", run, tmp_path)["notebooks"] == {"02_imitation_learning": 61.2}  # skipped: not timed
    assert tm.recorded_times(tmp_path)["smoke"] == {"02_imitation_learning": 61.2}
