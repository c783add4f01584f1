"""The advantage-weight explorer against brute-force weights computed here, one sample at a time."""
import math
import re

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from romanflow_lite import hubl, nfiql  # noqa: E402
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
