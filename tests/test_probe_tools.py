"""The probe tools' argument parsing and table (tools/jacobi_table.py, tools/student_probe.py);
their measurements run on trained teachers (data/findings.md), not here."""
import pytest

from romanflow_lite.tools import jacobi_table, student_probe


def test_sweeps_are_checked_against_the_chunk():
    assert jacobi_table.parse_sweeps("1,2,4,H", 10) == [1, 2, 4, 10]
    assert jacobi_table.parse_sweeps("H,1,1", 5) == [1, 5]
    with pytest.raises(ValueError, match=r"'11': each k must be in 1..H=10"):
        jacobi_table.parse_sweeps("1,11", 10)


def test_distill_changes_are_json_values_of_known_fields():
    assert student_probe.parse_changes(["student=affine", "prior_latents=4", "lambda_dev=0.5"]) == {
        "student": "affine", "prior_latents": 4, "lambda_dev": 0.5}
    with pytest.raises(ValueError, match="'widht=8': expected NAME=VALUE with NAME a DistillConfig field"):
        student_probe.parse_changes(["widht=8"])
    with pytest.raises(ValueError, match="expected NAME=VALUE"):
        student_probe.parse_changes(["lambda_dev"])


def test_jacobi_table_markdown():
    table = {"dataset": "robosuite/can", "seed": 0, "temperature": 0.5, "H": 10,
             "rows": {"1": {"z_response": {"slope": [0.5, 0.25]}, "successes": 3, "episodes": 40},
                      "10": {"z_response": {"slope": [1.0, 1.0]}, "successes": 30, "episodes": 40}},
             "latency": [dict(policy="jacobi_1", batch=1, clock="cpu", median_ms=6.0),
                         dict(policy="jacobi_10", batch=1, clock="cpu", median_ms=58.0),
                         dict(policy="teacher_cached", batch=1, clock="cpu", median_ms=28.7)]}
    text = jacobi_table.markdown(table)
    assert "| 1 | 3/40 | 0.50 0.25 (0.25) | 6.0 |" in text
    assert "| 10 (exact) | 30/40 | 1.00 1.00 (1.00) | 58.0 |" in text
    assert "| cached teacher | | | 28.7 |" in text
    assert text.startswith("Jacobi decoder of the NF-IQL teacher, robosuite/can seed 0")
    assert jacobi_table.markdown({**table, "teacher": "02_il_flow"}).startswith("Jacobi decoder of the IL flow,")
