"""The per-episode check of a replayed sample against the reference's evaluation log
(tools/report/replay.py), on hand-made logs."""
from romanflow_lite.tools.report import replay


def entry(method, seed, outcomes, dataset="metaworld", **kw):
    return dict(dataset=dataset, method=method, seed=seed, outcomes=outcomes, **kw)


REFERENCE = [
    entry("IL", 0, {"reach": "1101", "push": "0011"}),
    entry("NF-IQL", 0, {"reach": "0000", "push": "0000"}),   # evaluated again below: the later counts
    entry("NF-IQL", 0, {"reach": "1111", "push": "1000"}),
    dict(dataset="metaworld", method="BC", seed=0, reused_from="il_results.json"),  # no outcomes
]


def test_a_sample_is_compared_with_the_first_episodes_of_the_latest_evaluation():
    run = [entry("IL", 0, {"reach": "11", "push": "01"}),      # push episode 1: 1 against 0
           entry("NF-IQL", 0, {"reach": "11", "push": "10"}),
           entry("BC", 0, {"reach": "1"}),                     # the reference has no outcomes
           entry("IL", 1, {"reach": "1"})]                     # nor this seed
    check = replay.episode_identity(run, REFERENCE)
    assert check["compared"] == 8 and check["equal"] == 7
    assert check["differ"] == [dict(dataset="metaworld", method="IL", seed=0, task="push", episode=1,
                                    run="1", reference="0")]
    assert check["unmatched"] == [("metaworld", "BC", 0), ("metaworld", "IL", 1)]
    line = replay.identity_line(check, ["torch threads 1 here, 2 in the reference"])
    assert line.startswith("7 of 8 replayed episodes") and "IL seed 0 push episode 1" in line
    assert "torch threads 1 here" in line


def test_a_longer_replay_than_the_reference_counts_the_extra_episodes_as_differing():
    check = replay.episode_identity([entry("IL", 0, {"reach": "11011"})], REFERENCE)
    assert check["compared"] == 5 and check["equal"] == 4 and check["differ"][0]["reference"] is None


def test_settings_that_can_change_a_float():
    ref = {"torch_threads": 2, "versions": {"torch": "2.13.0", "mujoco": "3.3.0", "metaworld": "3.1.1"}}
    run = {"torch_threads": 1, "versions": {"torch": "2.13.0", "mujoco": "3.3.1"}}
    assert replay.setting_differences(ref, run) == ["torch threads 1 here, 2 in the reference",
                                                   "mujoco 3.3.1 here, 3.3.0 in the reference"]
    assert replay.setting_differences(ref, {**ref}) == []
    all_equal = replay.episode_identity([entry("IL", 0, {"reach": "11"})], REFERENCE)
    assert replay.identity_line(all_equal) == "2 of 2 replayed episodes have the committed evaluation log's outcome"
