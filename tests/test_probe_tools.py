"""The probe tools' argument parsing and table (tools/jacobi_table.py, tools/student_probe.py);
their measurements run on trained teachers (data/findings.md), not here."""
import numpy as np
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


def test_jump_ratio_of_a_straight_line_and_of_a_step():
    import torch
    from romanflow_lite.tools.z_map_probe import jump_ratio
    t = torch.linspace(-1, 1, 101)
    line = t[:, None, None] * torch.ones(101, 2, 3)
    assert jump_ratio(line) == pytest.approx(1.0, rel=1e-5)
    step = line.clone()
    step[51:] += 1.0  # a jump of the whole chunk between two neighbouring points
    assert jump_ratio(step) > 20


def test_taylor_actions_is_the_first_order_expansion_and_keeps_the_flow_dtype():
    import torch
    from romanflow_lite.config import FlowConfig
    from romanflow_lite.flow import ARFlow
    from romanflow_lite.tools.z_map_probe import BUCKETS, by_bucket, taylor_actions
    from test_jacobi import perturb
    cfg = FlowConfig.at("smoke", chunk=4, action_dim=2, context_dim=5, n_blocks=3)
    torch.manual_seed(0)
    flow = perturb(ARFlow(cfg), 0, scale=2.0)  # float32 module
    g = torch.Generator().manual_seed(1)
    z, c = torch.randn(3, 4, 2, generator=g), torch.randn(3, cfg.n_context, 5, generator=g)
    with torch.no_grad():
        approx = taylor_actions(flow, z, c).double()
    assert next(flow.parameters()).dtype == torch.float32
    f64 = flow.double()
    a0 = f64.inverse(torch.zeros_like(z).double(), c.double()).actions
    J = torch.autograd.functional.jacobian(lambda x: f64.inverse(x, c.double(), decode="naive").actions,
                                           torch.zeros_like(z).double())  # (3, 4, 2, 3, 4, 2), by autograd
    jz = torch.einsum("bhdcke,cke->bhd", J, z.double())
    first_order = a0 + jz
    assert (approx - first_order).abs().max() < 1e-5 * first_order.abs().max()  # the forward difference's O(eps)
    with torch.no_grad():
        exact = f64.inverse(z.double(), c.double()).actions
    assert (approx - exact).abs().max() > 1e-3  # the flow is not linear in z
    # the exact inverse scored against itself: slope and explained 1 in every band that has contexts
    flow.float()
    ratios = np.array([1.0, 10.0, 30.0])
    from types import SimpleNamespace  # a teacher whose encoder passes the contexts through
    teacher = SimpleNamespace(flow=flow, flow_cfg=cfg, encoder=lambda obs, task: obs)
    scores = by_bucket(teacher, lambda zz, cc: flow.inverse(zz, cc).actions, c, None, ratios, 0.5, 0)
    assert set(scores) == set(BUCKETS) and all(s["contexts"] == 1 for s in scores.values())
    assert all(s["slope"] == pytest.approx(1.0) and s["explained"] == pytest.approx(1.0) for s in scores.values())
