"""The course's widgets against numbers computed here by brute force: the advantage-weight explorer
(weights one sample at a time, filtered BC's beside them), HUBL's alpha (targets walked step by step),
the sampling temperature (path geometry by hand) and the cost model (notebook 06's cost table)."""
import json
import math
import re

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from romanflow_lite import hubl, nfiql, toy  # noqa: E402
from romanflow_lite.base.files import project_path  # noqa: E402
from romanflow_lite.nfiql import weight_summary  # noqa: E402
from romanflow_lite.tools import widgets  # noqa: E402

TAUS = (0.5, 0.7, 0.9)
# clean data has the highest advantages, eps the lowest; the pick task holds clean data only,
# so (task=pick, operator=eps) selects nothing.
OFFSET = {"clean": 1.0, "gauss": 0.0, "eps": -1.0}


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    operator = np.array(["clean", "gauss", "eps"] * 100 + ["clean"] * 60)
    task = np.array(["reach", "push"] * 150 + ["pick"] * 60)
    noise = rng.normal(size=operator.size)
    base = np.array([OFFSET[o] for o in operator]) + noise
    # A larger tau puts the expectile V higher, so every advantage drops.
    advantages = {tau: (base - 2 * (tau - 0.5)).astype(np.float32) for tau in TAUS}
    return advantages, task, operator


def brute_weights(adv, beta, clip):
    return np.array([min(math.exp(beta * float(a)), clip) for a in adv])


def brute_histogram(weights, edges):
    # the module counts weights below its log floor in the first bin
    return np.histogram(np.clip(weights, edges[0], edges[-1]), bins=edges)[0]


@pytest.mark.parametrize("beta, clip", [(3.0, 100.0), (10.0, 5.0), (0.5, 2.0)])
def test_summary_against_brute_force(data, beta, clip):
    advantages, _, operator = data
    adv = advantages[0.7]
    s = weight_summary(adv, beta, clip, operator)
    w = brute_weights(adv, beta, clip)
    n = len(adv)

    np.testing.assert_allclose(s["weights"], w, rtol=1e-12)
    assert s["n"] == n
    at_clip = sum(1 for a in adv if math.exp(beta * float(a)) >= clip)
    assert 0 < at_clip < n
    assert s["fraction_clipped"] == pytest.approx(at_clip / n)
    assert s["saturation_point"] == pytest.approx(math.log(clip) / beta)
    ess = sum(w) ** 2 / sum(x * x for x in w)
    assert s["ess"] == pytest.approx(ess, rel=1e-9)
    assert s["ess_fraction"] == pytest.approx(ess / n, rel=1e-9)

    ops = s["operators"]
    assert list(ops) == ["clean", "gauss", "eps"]
    assert sum(o["mass_share"] for o in ops.values()) == pytest.approx(1.0)
    assert sum(o["sample_share"] for o in ops.values()) == pytest.approx(1.0)
    for name, o in ops.items():
        mine = [x for x, op in zip(w, operator) if op == name]
        assert o["n"] == len(mine)
        assert o["sample_share"] == pytest.approx(len(mine) / n)
        assert o["mass_share"] == pytest.approx(sum(mine) / sum(w))
        assert o["mean_weight"] == pytest.approx(sum(mine) / len(mine))
    assert ops["clean"]["mass_share"] > ops["clean"]["sample_share"]
    assert ops["eps"]["mass_share"] < ops["eps"]["sample_share"]


def test_beta_zero_weighs_every_sample_alike(data):
    advantages, _, operator = data
    s = weight_summary(advantages[0.5], 0.0, 10.0, operator)
    assert np.all(s["weights"] == 1.0) and s["fraction_clipped"] == 0.0
    assert math.isinf(s["saturation_point"]) and s["ess_fraction"] == pytest.approx(1.0)


def test_the_widget_and_critic_quality_use_one_weight_summary(data, monkeypatch):
    """nfiql.weight_summary is the one per-operator weight summary: the explorer and HUBL's
    critic_quality both call it, and critic_quality's weight numbers are its numbers."""
    assert widgets.weight_summary is hubl.weight_summary is nfiql.weight_summary
    advantages, task, operator = data
    calls = []

    def spy(*args, **kwargs):
        calls.append(len(args[0]))
        return nfiql.weight_summary(*args, **kwargs)

    monkeypatch.setattr(widgets, "weight_summary", spy)
    monkeypatch.setattr(hubl, "weight_summary", spy)
    widgets.AdvantageExplorer(advantages, task, operator, beta=2.0, clip=5.0)
    assert calls == [len(operator)]
    adv = advantages[0.7].astype(np.float64)
    ok = operator == "clean"
    q = hubl.critic_quality(adv, np.zeros_like(adv), adv, operator, ok, beta=2.0, clip=5.0,
                            adv_scale=1.0)
    assert calls == [len(operator)] * 2
    s = nfiql.weight_summary(adv / (1.0 + 1e-12), 2.0, 5.0, operator)
    assert q["ess_fraction"] == s["ess_fraction"] and q["fraction_clipped"] == s["fraction_clipped"]
    assert list(q["operators"]) == sorted(s["operators"])
    for name, o in q["operators"].items():
        assert {k: o[k] for k in s["operators"][name]} == s["operators"][name]


def left_bars(explorer):
    return np.array([p.get_height() for p in explorer.figure.axes[0].patches])


def check_drawn(explorer, adv, beta, clip):
    """The drawn histogram and title against weights computed here for the selected samples."""
    w = brute_weights(adv, beta, clip)
    d = explorer.data
    assert d["n"] == len(adv)
    np.testing.assert_allclose(d["weights"], w, rtol=1e-12)
    edges = d["bin_edges"]
    assert np.all(np.diff(np.log(edges)) == pytest.approx(np.log(edges[1] / edges[0])))  # log bins
    expected = brute_histogram(w, edges)
    np.testing.assert_array_equal(left_bars(explorer), expected)
    np.testing.assert_array_equal(d["hist_counts"], expected)
    frac = np.mean([math.exp(beta * float(a)) >= clip for a in adv])
    sat = math.log(clip) / beta
    assert d["fraction_clipped"] == pytest.approx(frac)
    assert d["saturation_point"] == pytest.approx(sat)
    title = explorer.figure.axes[0].get_title()
    assert f"clipped {100 * frac:.1f}%" in title and f"A >= {sat:.3g}" in title
    assert f"n = {len(adv)}" in title
    assert f"clipped {100 * frac:.1f}%" in explorer.status.value
    clip_lines = [ln.get_xdata()[0] for ln in explorer.figure.axes[0].lines]
    assert clip_lines == [pytest.approx(clip)]
    check_status_table(explorer.status.value, w, explorer.data, adv)
    return w


def check_status_table(status, w, data, adv):
    """The numbers under the controls: ESS and, per operator (in the bars' order), the shares."""
    ess = sum(w) ** 2 / sum(x * x for x in w)
    assert f"ESS = {ess:.1f}" in status and f"n = {len(adv)} samples" in status
    rows = re.findall(r"<tr>(.*?)</tr>", status)[1:]
    cells = [re.findall(r">([^<>]*)</td>", r) for r in rows]
    assert [c[0] for c in cells] == data["bar_operators"]
    for c, name in zip(cells, data["bar_operators"]):
        o = data["operators"][name]
        assert int(c[1]) == o["n"]
        assert float(c[2]) == pytest.approx(o["n"] / len(adv), abs=5e-4)
        assert float(c[3]) == pytest.approx(o["mass_share"], abs=5e-4)
    assert sum(float(c[3]) for c in cells) == pytest.approx(1.0, abs=2e-3)


def test_explorer_follows_its_controls(data):
    advantages, task, operator = data
    ex = widgets.AdvantageExplorer(advantages, task, operator, beta=3.0, tau=0.7, clip=100.0)
    assert isinstance(ex.widget, widgets.ipywidgets.Box)
    assert ex.image.value[:8] == b"\x89PNG\r\n\x1a\n"
    check_drawn(ex, advantages[0.7], 3.0, 100.0)

    ex.beta.value = 10.0
    check_drawn(ex, advantages[0.7], 10.0, 100.0)
    ex.tau.value = 0.9
    check_drawn(ex, advantages[0.9], 10.0, 100.0)
    ex.clip.value = 5.0
    check_drawn(ex, advantages[0.9], 10.0, 5.0)

    ex.task.value = "push"
    keep = task == "push"
    w = check_drawn(ex, advantages[0.9][keep], 10.0, 5.0)
    ex.operator.value = ("clean", "eps")
    keep = (task == "push") & np.isin(operator, ["clean", "eps"])
    assert ex.data["n"] == keep.sum() == 100
    w = check_drawn(ex, advantages[0.9][keep], 10.0, 5.0)

    # right panel: sample shares, then weight-mass shares, one bar each per selected operator
    ops = operator[keep]
    assert ex.data["bar_operators"] == ["clean", "eps"]
    share = [np.mean(ops == k) for k in ("clean", "eps")]
    mass = [w[ops == k].sum() / w.sum() for k in ("clean", "eps")]
    heights = [p.get_height() for p in ex.figure.axes[1].patches]
    np.testing.assert_allclose(heights, share + mass)
    assert mass[0] > share[0]


def test_explorer_reports_an_empty_selection(data):
    advantages, task, operator = data
    ex = widgets.AdvantageExplorer(advantages, task, operator)
    ex.task.value = "pick"
    assert ex.data["n"] == 60 and ex.data["bar_operators"] == ["clean"]
    ex.operator.value = ("eps",)
    assert ex.data["n"] == 0 and "no sample matches" in ex.data["error"]
    assert "Nothing to show" in ex.status.value and not ex.figure.axes
    assert ex.image.layout.display == "none"             # no broken-image icon in the browser
    ex.operator.value = ()                               # every operator deselected
    assert ex.data["n"] == 0 and ex.image.layout.display == "none"
    assert "no operator is selected" in ex.status.value and "<table" not in ex.status.value
    ex.operator.value = ("all",)
    assert ex.data["n"] == 60 and ex.figure.axes and ex.image.layout.display is None


def test_floor_keeps_every_sample_in_the_histogram(data):
    advantages, task, operator = data
    ex = widgets.AdvantageExplorer(advantages, task, operator, beta=100.0, tau=0.9, clip=200.0)
    w = check_drawn(ex, advantages[0.9], 100.0, 200.0)
    assert w.min() < ex.data["bin_edges"][0]  # the floor is in use here
    assert left_bars(ex).sum() == len(w)


def test_bad_inputs_name_the_parameter(data):
    advantages, task, operator = data
    adv = advantages[0.5]
    with pytest.raises(ValueError, match="beta"):
        weight_summary(adv, -1.0, 10.0, operator)
    with pytest.raises(ValueError, match="clip"):
        weight_summary(adv, 1.0, 0.0, operator)
    with pytest.raises(ValueError, match="operator"):
        weight_summary(adv, 1.0, 10.0, operator[:-1])
    with pytest.raises(ValueError, match="advantages"):
        weight_summary(adv[:0], 1.0, 10.0, operator[:0])
    with pytest.raises(ValueError, match="advantages"):
        weight_summary(np.array([0.0, np.nan]), 1.0, 10.0, ["a", "b"])
    with pytest.raises(ValueError, match="tau=0.6"):
        widgets.pick_tau(advantages, 0.6)
    with pytest.raises(ValueError, match="advantages"):
        widgets.AdvantageExplorer({0.7: adv[:-1]}, task, operator)
    with pytest.raises(ValueError, match="task and operator"):
        widgets.AdvantageExplorer(advantages, task[:-1], operator)
    with pytest.raises(ValueError, match="tau=0.6"):
        widgets.AdvantageExplorer(advantages, task, operator, tau=0.6)
    with pytest.raises(ValueError, match="beta"):
        widgets.AdvantageExplorer(advantages, task, operator, beta=0.0)
    with pytest.raises(ValueError, match="clip"):
        widgets.AdvantageExplorer(advantages, task, operator, clip=-1.0)
    with pytest.raises(ValueError, match="no sample matches"):
        widgets.selection_mask(task, operator, "pick", "eps")
    with pytest.raises(ValueError, match="task='lift'"):
        widgets.selection_mask(task, operator, "lift")
    with pytest.raises(ValueError, match="operator"):
        widgets.selection_mask(task, operator, "all", ["miscal"])
    with pytest.raises(ValueError, match=r"settings\[1\]"):
        widgets.static_figure(advantages, task, operator, [(1.0, 0.5, 10.0), {"beta": 1.0}])


def test_static_figure_has_one_row_per_setting(data):
    advantages, task, operator = data
    settings = [(1.0, 0.5, 10.0), (3.0, 0.7, 100.0),
                {"beta": 10.0, "tau": 0.9, "clip": 5.0, "task": "push", "operator": ["clean", "eps"]}]
    fig = widgets.static_figure(advantages, task, operator, settings, adv_label="A / std(A)")
    try:
        assert len(fig.axes) == 2 * len(settings)
        for i, ax in enumerate(fig.axes):
            assert ax.get_subplotspec().get_geometry()[:2] == (len(settings), 2)
            assert ax.get_subplotspec().rowspan.start == i // 2
            assert ax.get_title() and ax.get_xlabel() and ax.get_ylabel()
        assert "A / std(A)" in fig.axes[0].get_xlabel()
        assert "beta = 10, tau = 0.9, clip = 5" in fig.axes[4].get_title()
        keep = (task == "push") & np.isin(operator, ["clean", "eps"])
        frac = np.mean([math.exp(10.0 * float(a)) >= 5.0 for a in advantages[0.9][keep]])
        heights = [p.get_height() for p in fig.axes[4].patches]
        assert sum(heights) == keep.sum()
        assert f"clipped {100 * frac:.1f}%" in fig.axes[4].get_title()
    finally:
        plt.close(fig)


def test_beta_slider_spans_beta_times_std_and_sits_on_its_start(data):
    advantages, task, operator = data
    std = float(np.std(advantages[0.7]))
    ex = widgets.AdvantageExplorer(advantages, task, operator, beta=0.3, tau=0.7, clip=20.0)
    lo, hi = 10 ** ex.beta.min, 10 ** ex.beta.max
    step = 10 ** ex.beta.step
    # the ends are the BETA_SPAN of beta * std(A), within one step of the log grid
    assert widgets.BETA_SPAN[0] / std <= lo < widgets.BETA_SPAN[0] / std * step
    assert widgets.BETA_SPAN[1] / std / step < hi <= widgets.BETA_SPAN[1] / std
    # the grid passes through the starting value: it is a whole number of steps from min
    k = (math.log10(0.3) - ex.beta.min) / ex.beta.step
    assert k == pytest.approx(round(k), abs=1e-6)
    k = (math.log10(20.0) - ex.clip.min) / ex.clip.step
    assert k == pytest.approx(round(k), abs=1e-6) and 10 ** ex.clip.min >= 1.5 / 10 ** ex.clip.step
    # a beta outside the span widens it instead of being clamped
    wide = widgets.AdvantageExplorer(advantages, task, operator, beta=100.0, tau=0.7)
    assert wide.beta.value == 100.0 and 10 ** wide.beta.max == pytest.approx(100.0)


# ----------------------------------------------------------------------------- episode outcomes and filtered BC

@pytest.fixture(scope="module")
def outcome(data):
    """Successes where the advantage is high, with noise: clean chunks succeed most often."""
    advantages, _, _ = data
    rng = np.random.default_rng(1)
    return (advantages[0.5] + rng.normal(size=len(advantages[0.5]))) > 0.5


def test_outcome_filter_keeps_one_outcome(data, outcome):
    _, task, operator = data
    ok = widgets.selection_mask(task, operator, outcome=outcome, outcome_filter=widgets.SUCCESSFUL)
    bad = widgets.selection_mask(task, operator, outcome=outcome, outcome_filter=widgets.FAILED)
    assert [i for i in range(len(task)) if ok[i]] == [i for i in range(len(task)) if outcome[i]]
    assert [i for i in range(len(task)) if bad[i]] == [i for i in range(len(task)) if not outcome[i]]
    both = widgets.selection_mask(task, operator, "push", "clean", outcome, widgets.FAILED)
    assert both.sum() == sum(1 for t, o, s in zip(task, operator, outcome) if t == "push" and o == "clean" and not s)
    with pytest.raises(ValueError, match="needs each sample's episode outcome"):
        widgets.selection_mask(task, operator, outcome_filter=widgets.SUCCESSFUL)
    with pytest.raises(ValueError, match="outcome_filter"):
        widgets.selection_mask(task, operator, outcome=outcome, outcome_filter="won")
    with pytest.raises(ValueError, match="among failed episodes"):
        widgets.selection_mask(task, operator, outcome=np.ones(len(task), bool), outcome_filter=widgets.FAILED)
    with pytest.raises(ValueError, match="outcome must have one entry per sample"):
        widgets.AdvantageExplorer(data[0], task, operator, outcome=outcome[:-1])


def brute_shares(w, operator, outcome):
    """ESS, the share on successful episodes and the mass per operator, one sample at a time."""
    total = sum(w)
    ess = total ** 2 / sum(x * x for x in w) if total > 0 else 0.0
    mass = {op: (sum(x for x, o in zip(w, operator) if o == op) / total if total > 0 else math.nan)
            for op in dict.fromkeys(operator)}
    on_success = sum(x for x, s in zip(w, outcome) if s) / total if total > 0 else math.nan
    return ess, mass, on_success


def test_filtered_bc_weights_and_their_shares(data, outcome):
    _, _, operator = data
    w = widgets.filtered_bc_weights(outcome)
    assert [float(x) for x in w] == [1.0 if s else 0.0 for s in outcome]
    s = widgets.weight_shares(w, operator, outcome)
    ess, mass, on_success = brute_shares(list(w), list(operator), list(outcome))
    assert s["ess"] == pytest.approx(ess) == outcome.sum()   # 0/1 weights: ESS = number of successes
    assert s["ess_fraction"] == pytest.approx(outcome.mean())
    assert s["success_share"] == on_success == 1.0
    for op, m in mass.items():
        assert s["operators"][op]["mass_share"] == pytest.approx(m)
        assert s["operators"][op]["sample_share"] == pytest.approx(np.mean(operator == op))
    graded = np.random.default_rng(4).uniform(0, 3, size=len(operator))   # any weights, not only 0/1
    g = widgets.weight_shares(graded, operator, outcome)
    ess, mass, on_success = brute_shares(list(graded), list(operator), list(outcome))
    assert g["ess"] == pytest.approx(ess) and g["success_share"] == pytest.approx(on_success)
    assert all(g["operators"][op]["mass_share"] == pytest.approx(m) for op, m in mass.items())
    none = widgets.weight_shares(np.zeros(4), ["a", "a", "b", "b"], [False] * 4)
    assert none["ess"] == 0.0 and math.isnan(none["success_share"])
    assert all(math.isnan(o["mass_share"]) for o in none["operators"].values())
    with pytest.raises(ValueError, match=">= 0"):
        widgets.weight_shares(np.array([1.0, -1.0]), ["a", "b"])


def status_lines(status):
    shown = re.search(r'class="scheme-shown">(.*?)</div>', status)[1]
    other = re.search(r'class="scheme-other">(.*?)</div>', status)[1]
    return shown, other


def test_explorer_sets_nfiql_beside_filtered_bc(data, outcome):
    advantages, task, operator = data
    ex = widgets.AdvantageExplorer(advantages, task, operator, beta=2.0, tau=0.7, clip=10.0, outcome=outcome)
    w = brute_weights(advantages[0.7], 2.0, 10.0)
    ess, mass, on_success = brute_shares(w, list(operator), list(outcome))
    d = ex.data
    assert d["success_share"] == pytest.approx(on_success) and d["n_successful"] == outcome.sum()
    assert on_success > outcome.mean()     # the advantages favour the successful episodes here
    shown, other = status_lines(ex.status.value)
    assert "NF-IQL weights" in shown and f"share of weight on successful episodes {on_success:.3f}" in shown
    assert f"ESS/n = {outcome.mean():.3f}" in other and "filtered-BC weights" in other
    rows = [re.findall(r">([^<>]*)</td>", r) for r in re.findall(r"<tr>(.*?)</tr>", ex.status.value)[1:]]
    fbc_ess, fbc_mass, _ = brute_shares([float(s) for s in outcome], list(operator), list(outcome))
    for cells in rows:
        assert float(cells[3]) == pytest.approx(mass[cells[0]], abs=5e-4)
        assert float(cells[5]) == pytest.approx(fbc_mass[cells[0]], abs=5e-4)
    # the right panel: samples, NF-IQL mass, filtered-BC mass per operator
    heights = [p.get_height() for p in ex.figure.axes[1].patches]
    names = d["bar_operators"]
    np.testing.assert_allclose(heights, [np.mean(operator == k) for k in names] + [mass[k] for k in names]
                               + [fbc_mass[k] for k in names])
    # the left panel stacks the histogram by outcome: failed, then successful on top
    bars = [p.get_height() for p in ex.figure.axes[0].patches]
    ok_counts = brute_histogram(w[outcome], d["bin_edges"])
    np.testing.assert_array_equal(bars[len(bars) // 2:], ok_counts)
    np.testing.assert_array_equal(np.add(bars[:len(bars) // 2], ok_counts), brute_histogram(w, d["bin_edges"]))

    ex.scheme.value = widgets.FILTERED_BC_WEIGHTS          # the preset: w = 1 on successful episodes
    shown, other = status_lines(ex.status.value)
    assert "filtered-BC weights" in shown and f"ESS = {fbc_ess:.1f}" in shown
    assert f"share of weight on successful episodes {on_success:.3f}" in other
    left = ex.figure.axes[0]
    assert [p.get_height() for p in left.patches] == [(~outcome).sum(), outcome.sum()]
    assert "filtered-BC weights" in left.get_title() and left.get_xlabel() and left.get_ylabel()

    ex.outcome.value = widgets.FAILED                      # filtered BC gives these chunks nothing
    assert ex.data["n"] == (~outcome).sum() and ex.data["filtered_bc"]["ess"] == 0.0
    assert "share of weight on successful episodes undefined (no weight)" in ex.status.value
    ex.scheme.value = widgets.NFIQL_WEIGHTS
    keep = ~outcome
    check_drawn_outcome = brute_weights(advantages[0.7][keep], 2.0, 10.0)
    np.testing.assert_allclose(ex.data["weights"], check_drawn_outcome, rtol=1e-12)
    assert ex.data["success_share"] == 0.0


def test_static_figure_draws_the_filtered_bc_scheme(data, outcome):
    advantages, task, operator = data
    fig = widgets.static_figure(advantages, task, operator, [
        {"beta": 2.0, "tau": 0.7, "clip": 10.0},
        {"beta": 2.0, "tau": 0.7, "clip": 10.0, "weights": widgets.FILTERED_BC_WEIGHTS, "episodes": widgets.ALL}],
        outcome=outcome)
    try:
        assert [p.get_height() for p in fig.axes[2].patches] == [(~outcome).sum(), outcome.sum()]
        assert "filtered-BC weights" in fig.axes[2].get_title()
        with pytest.raises(ValueError, match="weights="):
            widgets.static_figure(advantages, task, operator,
                                  [{"beta": 1, "tau": 0.7, "clip": 5, "weights": widgets.FILTERED_BC_WEIGHTS}])
    finally:
        plt.close(fig)


# ----------------------------------------------------------------------------- HUBL's alpha

def hubl_episode(rng, T=12, H=4, gamma=0.9, success=True, rank=0.75):
    """One episode's windows as ChunkDataset gives them: after the terminal, padding with done 1."""
    r = np.zeros(T)
    d = np.zeros(T)
    if success:
        r[-1] = d[-1] = 1.0
    G = np.zeros(T + 1)
    for t in reversed(range(T)):
        G[t] = r[t] + gamma * (1 - d[t]) * G[t + 1]
    pad = lambda x, fill: np.concatenate([x, np.full(H, fill)])  # noqa: E731
    rp, dp, gp = pad(r, 0.0), pad(d, 1.0), pad(G[1:], 0.0)
    idx = np.arange(T)[:, None] + np.arange(H)
    return dict(label="successful" if success else "failed", t=np.arange(T), rewards=rp[idx], dones=dp[idx],
                next_returns=gp[idx], rank=np.full(T, rank), next_values=rng.uniform(0, 1, size=(T, H)),
                returns=G[:T])


def brute_hubl_target(e, w, alpha, gamma):
    """Eq. 20-21 and eq. 8 walked step by step for window w: mean over the prefixes."""
    lam = alpha * e["rank"][w]
    ys = []
    for k in range(e["rewards"].shape[1]):
        total, carry = 0.0, 1.0
        for j in range(k + 1):
            g_j = gamma * (1 - e["dones"][w, j])
            total += carry * (e["rewards"][w, j] + g_j * lam * e["next_returns"][w, j])
            carry *= g_j * (1 - lam)
        ys.append(total + carry * e["next_values"][w, k])
    return sum(ys) / len(ys)


@pytest.mark.parametrize("alpha", [0.0, 0.3, 1.0])
def test_hubl_targets_against_a_walk(alpha):
    rng = np.random.default_rng(2)
    gamma = 0.9
    e = hubl_episode(rng, gamma=gamma)
    y = widgets.hubl_targets(e["rewards"], e["dones"], e["next_returns"], e["rank"], e["next_values"], alpha, gamma)
    np.testing.assert_allclose(y, [brute_hubl_target(e, w, alpha, gamma) for w in range(len(e["t"]))], atol=1e-12)
    if alpha == 0.0:  # eq. 8's own targets
        raw = nfiql.prefix_targets(*(torch.tensor(e[k]) for k in ("rewards", "dones", "next_values")), gamma)
        np.testing.assert_allclose(y, raw.mean(1).numpy(), atol=1e-12)
    with pytest.raises(ValueError, match="alpha"):
        widgets.hubl_targets(e["rewards"], e["dones"], e["next_returns"], e["rank"], e["next_values"], 1.5, gamma)


def test_lambda_staircase_counts_ranks():
    scores = np.array([0.0, 0.3, 0.0, 0.9, 0.3, 0.0])
    st = widgets.lambda_staircase(scores, 0.4)
    brute = [0.4 * sum(1 for m in scores if m <= s) / len(scores) for s in scores]
    np.testing.assert_allclose(st["lambdas"], brute)
    np.testing.assert_allclose(st["lam"], sorted(brute))
    assert list(st["order"]) == [0, 2, 5, 1, 4, 3] and list(st["x"]) == pytest.approx([1 / 6 * k for k in range(1, 7)])


def test_hubl_explorer_follows_alpha():
    rng = np.random.default_rng(3)
    gamma = 0.9
    eps = [hubl_episode(rng, gamma=gamma, success=True, rank=1.0),
           hubl_episode(rng, gamma=gamma, success=False, rank=0.5)]
    scores = np.array([0.0, 0.0, 0.2, 0.5])
    ex = widgets.HublExplorer(eps, scores, scores > 0, gamma, alpha=0.0)
    raw = [row["relabeled"] for row in ex.data["episodes"]]
    for e, row in zip(eps, ex.data["episodes"]):
        np.testing.assert_allclose(row["raw"], row["relabeled"])   # alpha 0: eq. 8
    ex.alpha.value = 0.6
    for e, row in zip(eps, ex.data["episodes"]):
        assert row["lam"] == pytest.approx(0.6 * e["rank"][0])
        np.testing.assert_allclose(row["relabeled"], [brute_hubl_target(e, w, 0.6, gamma) for w in range(len(e["t"]))],
                                   atol=1e-12)
        assert row["error_relabeled"] < row["error_raw"]         # closer to G_t
        assert f"{row['lam']:.3f}" in ex.status.value
    assert not np.allclose(ex.data["episodes"][0]["relabeled"], raw[0])
    ex.alpha.value = 1.0                                          # rank 1: the target is G_t itself
    assert ex.data["episodes"][0]["error_relabeled"] == pytest.approx(0.0, abs=1e-12)
    assert ex.data["lam_failed"] == (0.5, 0.5) and "every failed episode (50% of them) on one step, lambda 0.500" \
        in ex.status.value
    stairs = ex.figure.axes[-1]
    assert stairs.get_title() == "lambda staircase (eq. 20) at alpha = 1.00"
    for ax in ex.figure.axes:
        assert ax.get_xlabel() and ax.get_ylabel() and ax.get_title()
    with pytest.raises(ValueError, match="rank must be one value"):
        widgets.HublExplorer([{**eps[0], "rank": np.linspace(0.1, 1, len(eps[0]["t"]))}], scores, scores > 0, gamma)
    with pytest.raises(ValueError, match="lacks"):
        widgets.HublExplorer([{"label": "x"}], scores, scores > 0, gamma)


# ----------------------------------------------------------------------------- sampling temperature

def brute_hits(path, offset, radius):
    """Does the polyline through the waypoints come closer than the radius to (0, offset)?"""
    best = math.inf
    for (ax, ay), (bx, by) in zip(path[:-1], path[1:]):
        dx, dy = bx - ax, by - ay
        t = max(0.0, min(1.0, ((0 - ax) * dx + (offset - ay) * dy) / max(dx * dx + dy * dy, 1e-12)))
        best = min(best, math.hypot(ax + t * dx, ay + t * dy - offset))
    return best < radius


def toy_paths(T, offsets, n=60, seed=0):
    """A stand-in for the flow: one fixed z; the side is the sign of b(o) + T z_0, plus T-scaled jitter."""
    task = toy.ObstacleTask()
    z = np.random.default_rng(seed).normal(size=(len(offsets), n, task.chunk * 2 + 1))
    out = []
    for c, o in enumerate(offsets):
        above = (-o / 0.05 + T * 3 * z[c, :, 0]) > 0
        clean = toy.mode_paths(torch.full((n,), float(o)), torch.as_tensor(above), task).numpy()
        out.append(clean + 0.08 * T * z[c, :, 1:].reshape(n, task.chunk, 2))
    return task, np.array(out)


def test_temperature_stats_against_geometry():
    offsets = np.array([-0.1, 0.0, 0.1])
    task, paths = toy_paths(1.2, offsets)
    st = widgets.temperature_stats(paths, offsets, task)
    mid = task.chunk // 2
    for c, o in enumerate(offsets):
        h = [(p[mid - 1, 1] + p[mid, 1]) / 2 - o for p in paths[c]]
        above = [x > 0 for x in h]
        assert st["p_above"][c] == pytest.approx(np.mean(above))
        assert st["hit_rate"][c] == pytest.approx(np.mean([brute_hits(p, o, task.radius) for p in paths[c]]))
        sides = [[x for x, a in zip(h, above) if a == side] for side in (True, False)]
        dev = [x - np.mean(s) for s in sides if s for x in s]
        assert st["spread"][c] == pytest.approx(math.sqrt(np.mean(np.square(dev))))
    assert st["hit_rate"].max() > 0 and 0 < st["p_above"][1] < 1   # the stand-in reaches both
    with pytest.raises(ValueError, match="paths must be"):
        widgets.temperature_stats(paths[:2], offsets, task)


def test_temperature_explorer_picks_the_precomputed_samples():
    offsets = np.array([-0.1, 0.0, 0.1])
    grid = [0.0, 0.5, 1.0, 1.5]
    by_t = {}
    for T in grid:
        task, by_t[T] = toy_paths(T, offsets)
    demo = toy.p_above(torch.tensor(offsets), task).numpy()
    ex = widgets.TemperatureExplorer(by_t, offsets, task, demo, temperature=1.0)
    assert ex.data["temperature"] == 1.0
    ex.temperature.value = 0.0           # one path per offset: a single side, no spread
    assert set(ex.data["p_above"]) <= {0.0, 1.0} and np.all(ex.data["spread"] == 0)
    ex.temperature.value = 1.5
    st = widgets.temperature_stats(by_t[1.5], offsets, task)
    np.testing.assert_allclose(ex.data["p_above"], st["p_above"])
    rows = [re.findall(r">([^<>]*)</td>", r) for r in re.findall(r"<tr>(.*?)</tr>", ex.status.value)[1:]]
    assert [float(r[1]) for r in rows] == pytest.approx(list(st["p_above"]), abs=5e-4)
    assert [float(r[2]) for r in rows] == pytest.approx(list(demo), abs=5e-4)
    assert [float(r[3]) for r in rows] == pytest.approx(list(st["hit_rate"]), abs=5e-4)
    assert "T = 1.50" in ex.status.value and len(ex.figure.axes) == len(offsets) + 1
    curve = ex.figure.axes[-1]
    assert curve.lines[0].get_ydata().tolist() == pytest.approx([widgets.temperature_stats(
        by_t[T], offsets, task)["p_above"][0] for T in grid])
    for ax in ex.figure.axes:
        assert ax.get_xlabel() and ax.get_ylabel() and ax.get_title()


# ----------------------------------------------------------------------------- the cost model

REFERENCE = sorted(project_path("data/reference/lite").glob("*/results/latency.json"))


def brute_latency_ms(model, L, H, nc, depth, width, depth_s, width_s, batch):
    """The cost table of notebook 06, written out: layer calls and multiply-adds per path."""
    def macs(token_layers, pairs, w):
        return batch * (12 * w * w * token_layers + 2 * w * pairs)
    naive = (L * H * depth, macs(L * depth * sum(nc + j + 1 for j in range(H)),
                                 L * depth * sum((nc + j + 1) ** 2 for j in range(H)), width))
    cached = (L * H * depth, macs(L * depth * (nc + H),
                                  L * depth * ((nc + 1) ** 2 + sum(nc + 1 + j for j in range(1, H))), width))
    stages = (L + 1) * depth_s
    student = (stages, macs(stages * (nc + H), stages * (nc + H) ** 2, width_s))
    return {p: 1e3 * (model["fixed_s"] + model["per_layer_call_s"] * calls + model["per_mac_s"] * m)
            for p, (calls, m) in zip(("teacher_naive", "teacher_cached", "student"), (naive, cached, student))}


def test_predicted_latency_is_the_cost_table():
    from romanflow_lite.config import DistillConfig, FlowConfig
    model = {"fixed_s": 1e-3, "per_layer_call_s": 2e-4, "per_mac_s": 3e-11}
    f, d = FlowConfig.at("lite", chunk=5, action_dim=4), DistillConfig.at("lite")
    for H, L, batch, depth_s in [(5, 4, 1, 1), (16, 2, 50, 3), (1, 1, 7, 2)]:
        pred = widgets.predicted_latency_ms(model, f, d, H, L, batch, depth_s)
        want = brute_latency_ms(model, L, H, f.n_context, f.depth, f.width, depth_s, d.width, batch)
        for p in widgets.COST_POLICIES:
            assert pred[p]["ms"] == pytest.approx(want[p], rel=1e-12)
        assert pred["teacher_cached"]["layer_calls"] == L * H * f.depth
        assert pred["student"]["macs"] == batch * 12 * d.width ** 2 * (L + 1) * depth_s * (f.n_context + H) \
            + batch * 2 * d.width * (L + 1) * depth_s * (f.n_context + H) ** 2
        assert pred["student"]["layer_calls"] == (L + 1) * depth_s


@pytest.mark.skipif(not REFERENCE, reason="no committed lite reference latency.json")
def test_cost_model_explorer_reads_the_reference():
    path = REFERENCE[0]
    ref = json.loads(path.read_text())
    ex = widgets.CostModelExplorer.from_reference(path)
    name = ref["student_profile"]["dataset"]
    assert ex.model == {k: ref["latency_model"][k] for k in ("fixed_s", "per_layer_call_s", "per_mac_s")}
    assert ex.flow_cfg.chunk == ref["datasets"][name]["chunk"]
    # every 1-thread sweep row and timed row of the modelled policies is a measured point
    n_sweep = sum(1 for axis in ref["sweeps"].values() for rows in axis.values() for r in rows
                  if r["policy"] in widgets.COST_POLICIES and r["threads"] == 1)
    n_rows = sum(1 for r in ref["datasets"][name]["rows"] if r["policy"] in widgets.COST_POLICIES and r["threads"] == 1)
    assert len(ex.points) == n_sweep + n_rows
    at_start = {(q["policy"], q["source"]): q["ms"] for q in ex.data["measured"]}
    trained = {r["policy"]: r["median_ms"] for r in ref["datasets"][name]["rows"] if r["threads"] == 1 and r["batch"] == 1}
    for p in widgets.COST_POLICIES:
        assert at_start[(p, "trained weights")] == trained[p]

    ex.H.value, ex.batch.value, ex.depth.value = 16, ref["sweep_batch"], 2
    d = ex.data
    want = brute_latency_ms(ex.model, ex.flow_cfg.n_blocks, 16, ex.flow_cfg.n_context, ex.flow_cfg.depth,
                            ex.flow_cfg.width, 2, ex.d_cfg.width, ref["sweep_batch"])
    assert d["speedup"] == pytest.approx(want["teacher_cached"] / want["student"])
    assert f"{want['student']:.2f}" in ex.status.value and f"{d['speedup']:.2f}x faster" in ex.status.value
    assert d["measured"] == []                        # nobody timed a depth-2 student
    ex.depth.value = ex.d_cfg.depth
    swept = {q["policy"] for q in ex.data["measured"] if q["source"] == "H sweep, random weights"}
    assert swept == set(widgets.COST_POLICIES)
    for ax in ex.figure.axes:
        assert ax.get_xlabel() and ax.get_ylabel() and ax.get_title()

    stale = json.loads(path.read_text())
    stale["datasets"][name]["cost"]["student"]["layer_calls"] += 1
    with pytest.raises(ValueError, match="the sizes changed since the run"):
        widgets.reference_architecture(stale)
