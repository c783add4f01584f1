"""Results statistics and schema: Wilson intervals, group aggregation, seeds, tables, files."""
import math

import numpy as np
import pytest

import romanflow_lite  # noqa: F401
from romanflow_lite.base import results as ev


# ----------------------------------------------------------------------------- statistics

def test_wilson_interval_matches_scipy_and_hand_values():
    from scipy.stats import binomtest
    for k, n in [(0, 10), (3, 10), (10, 10), (17, 20), (1, 1), (123, 500)]:
        ref = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        np.testing.assert_allclose(ev.wilson_interval(k, n), (ref.low, ref.high), atol=1e-9)
    # by hand, 0/10: lower 0, upper z^2 / (n + z^2)
    z2 = 1.959963984540054 ** 2
    assert ev.wilson_interval(0, 10)[0] == 0.0
    assert math.isclose(ev.wilson_interval(0, 10)[1], z2 / (10 + z2), rel_tol=1e-12)
    assert ev.wilson_interval(0, 0) == (0.0, 1.0)
    # the interval holds its own rate exactly at 0 and n successes (0/150 once rounded to 1.7e-18)
    for n in range(1, 400):
        assert ev.wilson_interval(0, n)[0] == 0.0 and ev.wilson_interval(n, n)[1] == 1.0
    with pytest.raises(ValueError, match="11/10"):
        ev.wilson_interval(11, 10)


COUNTS = {  # hand-built: two groups with unequal episode counts
    "reach": {"successes": 9, "episodes": 10},
    "door-open": {"successes": 5, "episodes": 10},
    "pick-place": {"successes": 1, "episodes": 20},
}
GROUPS = {"Easy": ["reach", "door-open"], "Hard": ["pick-place"]}


def test_group_summary_is_the_unweighted_mean_of_group_means():
    s = ev.group_summary(COUNTS, GROUPS)
    assert s["Easy"]["mean"] == pytest.approx((0.9 + 0.5) / 2)
    assert (s["Easy"]["successes"], s["Easy"]["episodes"]) == (14, 20)
    assert s["Easy"]["ci"] == pytest.approx(ev.wilson_interval(14, 20))
    assert s["Hard"]["mean"] == pytest.approx(0.05)
    assert s["Mean"]["mean"] == pytest.approx((0.7 + 0.05) / 2)  # not the pooled 15/40
    assert s["Mean"]["episodes"] == 40
    # normal-approximation half width from the per-task binomial variances, by hand
    ac = lambda s, n: (s + 2) / (n + 4) * (1 - (s + 2) / (n + 4)) / (n + 4)  # noqa: E731
    var = ((ac(9, 10) + ac(5, 10)) / 4 + ac(1, 20)) / 4
    lo, hi = s["Mean"]["ci"]
    assert hi - lo == pytest.approx(2 * 1.959963984540054 * math.sqrt(var))
    with pytest.raises(KeyError, match="push"):
        ev.group_summary(COUNTS, {"Hard": ["push"]})
    with pytest.raises(ValueError, match="reach"):
        ev.group_summary({"reach": {"successes": 3, "episodes": 2}}, {"Easy": ["reach"]})
    with pytest.raises(ValueError, match="reach"):
        ev.group_summary({"reach": {"successes": True, "episodes": 2}}, {"Easy": ["reach"]})
    # all-or-nothing tasks still give the mean an interval of non-zero width
    s = ev.group_summary({"reach": {"successes": 10, "episodes": 10},
                          "push": {"successes": 0, "episodes": 10}}, {"Easy": ["reach"], "Hard": ["push"]})
    assert s["Mean"]["ci"][1] - s["Mean"]["ci"][0] > 0.1


def test_seeds_pool_and_spread_and_table(tmp_path):
    results = {}
    ev.add_result(results, "metaworld", "il", 0, COUNTS)
    other = {**COUNTS, "pick-place": {"successes": 11, "episodes": 20}}
    ev.add_result(results, "metaworld", "il", 1, other)
    s = ev.method_summary(results["metaworld"]["il"], GROUPS)
    assert s["Hard"]["mean"] == pytest.approx(12 / 40)
    assert s["Hard"]["seed_std"] == pytest.approx(np.std([0.05, 0.55], ddof=1))
    path = tmp_path / "results.json"
    ev.save_results(path, results)
    assert ev.load_results(path) == results
    table = ev.markdown_table(ev.load_results(path), "metaworld", GROUPS)
    row = [line for line in table.splitlines() if line.startswith("| il ")][0]
    assert f"{s['Mean']['mean']:.3f}" in row and "| 80 | 2 |" in row
    (tmp_path / "bad.json").write_text('{"metaworld": {"il": {"0": {"reach": {"successes": 1}}}}}')
    with pytest.raises(ValueError, match="bad.json.*reach"):
        ev.load_results(tmp_path / "bad.json")


def test_seeds_run_on_some_tasks_count_only_in_their_columns():
    # robosuite: seed 0 on three tasks, seeds 1 and 2 on Square only (a task-subset resume)
    def c(k):
        return {"successes": k, "episodes": 10}
    per_seed = {"0": {"Lift": c(9), "PickPlaceCan": c(8), "NutAssemblySquare": c(6)},
                "1": {"NutAssemblySquare": c(8)}, "2": {"NutAssemblySquare": c(7)}}
    groups = {"Lift": ["Lift"], "PickPlaceCan": ["PickPlaceCan"], "NutAssemblySquare": ["NutAssemblySquare"]}
    s = ev.method_summary(per_seed, groups)
    assert s["NutAssemblySquare"]["episodes"] == 30 and s["NutAssemblySquare"]["mean"] == pytest.approx(0.7)
    assert s["NutAssemblySquare"]["seeds"] == 3
    assert s["NutAssemblySquare"]["seed_std"] == pytest.approx(np.std([0.6, 0.8, 0.7], ddof=1))
    assert s["Lift"]["seeds"] == 1 and s["Lift"]["seed_std"] == 0.0
    assert s["Mean"]["seeds"] == 1 and s["Mean"]["mean"] == pytest.approx((0.9 + 0.8 + 0.7) / 3)
    table = ev.markdown_table({"robosuite": {"il": per_seed}}, "robosuite", groups)
    assert "| 50 | 1-3 |" in table
    # pairing: only seeds with every task of the column
    other = {"0": {"Lift": c(8), "PickPlaceCan": c(8), "NutAssemblySquare": c(5)}, "1": {"NutAssemblySquare": c(8)}}
    assert ev.seed_difference(per_seed, other, groups)["seeds"] == ["0"]
    sq = ev.seed_difference(per_seed, other, groups, column="NutAssemblySquare")
    assert sq["seeds"] == ["0", "1"] and sq["diffs"] == pytest.approx([0.1, 0.0])
    with pytest.raises(ValueError, match="share no seed with every task of column 'Mean'"):
        ev.seed_difference({"1": per_seed["1"]}, other, groups)
    # what the notebooks check first: a cluster part holding Square of seed 1 beside seed 0's
    # Lift and Can has no pair yet
    assert ev.paired_seeds(per_seed, other, groups) == ["0"]
    assert ev.paired_seeds({"1": per_seed["1"]}, other, groups) == []
    assert ev.paired_seeds({"1": per_seed["1"]}, other, groups, "NutAssemblySquare") == ["1"]


def test_add_result_accumulates_tasks_of_one_row():
    results = {}
    ev.add_result(results, "robosuite", "il", 0, {"Lift": {"successes": 18, "episodes": 20}})
    ev.add_result(results, "robosuite", "il", 0, {"PickPlaceCan": {"successes": 0, "episodes": 20}})
    assert set(results["robosuite"]["il"]["0"]) == {"Lift", "PickPlaceCan"}
    ev.add_result(results, "robosuite", "il", 0, {"Lift": {"successes": 17, "episodes": 20}})
    assert results["robosuite"]["il"]["0"]["Lift"]["successes"] == 17


def test_seed_difference_is_paired_by_seed_with_a_t_interval():
    groups = {"A": ["t1"], "B": ["t2"]}

    def row(*rates):  # per seed: (t1 successes, t2 successes) out of 10
        return {str(s): {"t1": {"successes": a, "episodes": 10}, "t2": {"successes": b, "episodes": 10}}
                for s, (a, b) in enumerate(rates)}
    a = row((5, 7), (6, 6), (8, 4))   # group means per seed: 0.6, 0.6, 0.6
    b = row((4, 4), (5, 5), (3, 5))   # 0.4, 0.5, 0.4
    d = ev.seed_difference(a, b, groups)
    assert d["diffs"] == pytest.approx([0.2, 0.1, 0.2])
    assert d["mean"] == pytest.approx(0.5 / 3)
    sd = np.std([0.2, 0.1, 0.2], ddof=1)
    half = 4.302652729911275 * sd / math.sqrt(3)  # t_{0.975, 2}
    assert d["ci"] == pytest.approx((0.5 / 3 - half, 0.5 / 3 + half))
    one = ev.seed_difference({"0": a["0"]}, b, groups)
    assert one["diffs"] == pytest.approx([0.2]) and math.isnan(one["ci"][0])
    with pytest.raises(ValueError, match="share no seed"):
        ev.seed_difference({"9": a["0"]}, b, groups)
