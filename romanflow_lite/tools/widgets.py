"""The advantage-weight explorer of NF-IQL (paper eq. 11): w = min(exp(beta A), clip).

A = Q-bar - V(c), with V an expectile-tau baseline, is computed elsewhere (the notebook runs the
trained critics over a subsample of the offline dataset) and handed in as one advantage array
per fitted tau. This module only shows what `nfiql.weight_summary` computes from them (the
weights, with `nfiql.advantage_weights`): how much is clipped, how many samples the weights are
worth (ESS), and which data operators (clean, gauss, eps, sloppy, miscal, ...) receive the mass.

    AdvantageExplorer(advantages, task, operator)       sliders and filters; `.widget` to display
    static_figure(advantages, task, operator, settings) the same panels for fixed settings

The explorer draws with plain matplotlib into a PNG shown by an `ipywidgets.Image`, so it works
in JupyterLab without ipympl and does not depend on which matplotlib backend the kernel uses.
"""
from __future__ import annotations

import html
import io
import math
from typing import Iterable, Mapping, Sequence

import ipywidgets
import matplotlib.figure
import numpy as np

from romanflow_lite.nfiql import weight_summary

ALL = "all"
HIST_BINS = 40
# The histogram's x-axis is logarithmic; weights far below the clip (exp of a very negative
# beta A, possibly 0.0) would stretch it over hundreds of decades, so they are counted in the
# first bin, FLOOR_DECADES below the clip.
FLOOR_DECADES = 8
# The beta slider spans these values of beta * std(A): from nearly uniform weights to a filter.
BETA_SPAN = (0.05, 20.0)


def check_inputs(advantages: Mapping[float, np.ndarray], task, operator) -> tuple[np.ndarray, np.ndarray]:
    """Validate the explorer's inputs; returns task and operator as arrays of str."""
    if not isinstance(advantages, Mapping) or not advantages:
        raise ValueError("advantages must be a non-empty mapping {tau: (N,) array}")
    task = np.asarray(task).astype(str)
    operator = np.asarray(operator).astype(str)
    if task.ndim != 1 or operator.ndim != 1 or task.shape != operator.shape:
        raise ValueError(f"task and operator must be 1-D with one length, got shapes "
                         f"{task.shape} and {operator.shape}")
    for tau, adv in advantages.items():
        adv = np.asarray(adv)
        if adv.shape != task.shape:
            raise ValueError(f"advantages[tau={tau}] must have shape {task.shape} like task and "
                             f"operator, got {adv.shape}")
        if not np.all(np.isfinite(adv)):
            raise ValueError(f"advantages[tau={tau}] contains non-finite values")
    return task, operator


def pick_tau(advantages: Mapping[float, np.ndarray], tau: float) -> np.ndarray:
    """The advantages of the V fitted with expectile `tau`."""
    return np.asarray(advantages[_tau_key(advantages, tau)], dtype=np.float64)


def _tau_key(taus: Iterable[float], tau: float) -> float:
    # Keys are compared up to float rounding: 0.7 from a config may come back as 0.7000000001.
    taus = list(taus)
    for key in taus:
        if math.isclose(float(key), float(tau), rel_tol=1e-9, abs_tol=1e-12):
            return key
    raise ValueError(f"tau={tau} is not one of the fitted taus {sorted(taus)}")


def selection_mask(task, operator, task_filter: str = ALL, operator_filter=ALL) -> np.ndarray:
    """Boolean (N,) mask of the samples kept by the filters.

    task_filter: "all" or one task name. operator_filter: "all", one name, or several names
    (a selection that contains "all" keeps every operator).
    """
    task, operator = np.asarray(task).astype(str), np.asarray(operator).astype(str)
    mask = np.ones(task.shape, dtype=bool)
    if task_filter != ALL:
        if task_filter not in set(task.tolist()):
            raise ValueError(f"task={task_filter!r} is not in the data (tasks: {sorted(set(task.tolist()))})")
        mask &= task == task_filter
    chosen = [operator_filter] if isinstance(operator_filter, str) else list(operator_filter)
    if ALL not in chosen:
        unknown = set(chosen) - set(operator.tolist())
        if unknown:
            raise ValueError(f"operator {sorted(unknown)} not in the data "
                             f"(operators: {sorted(set(operator.tolist()))})")
        mask &= np.isin(operator, chosen)
    if not mask.any():
        raise ValueError(f"no sample matches task={task_filter!r} and operator={operator_filter!r}")
    return mask


def _log_histogram(weights: np.ndarray, clip: float) -> tuple[np.ndarray, np.ndarray]:
    """Counts and log-spaced edges from FLOOR_DECADES below the clip (or the smallest weight)."""
    hi = max(clip, float(weights.max()))  # the top edge must hold a weight a rounding above clip
    lo = max(float(weights.min()), hi * 10.0 ** -FLOOR_DECADES)
    if lo >= hi:  # every weight equal (beta = 0, or all at the clip): give the bar some width
        lo = hi / 10
    edges = np.logspace(math.log10(lo), math.log10(hi), HIST_BINS + 1)
    edges[0], edges[-1] = lo, hi  # exact ends, so clipping below keeps every sample in range
    counts, _ = np.histogram(np.clip(weights, lo, hi), bins=edges)
    return counts, edges


def _panel_data(summary: dict, operator_order: Sequence[str]) -> dict:
    """The summary plus what the two panels draw: histogram counts/edges and bar heights."""
    counts, edges = _log_histogram(summary["weights"], summary["clip"])
    names = [name for name in operator_order if name in summary["operators"]]
    ops = summary["operators"]
    return {**summary,
            "hist_counts": counts, "bin_edges": edges,
            "bar_operators": names,
            "sample_share": np.array([ops[k]["sample_share"] for k in names]),
            "mass_share": np.array([ops[k]["mass_share"] for k in names]),
            "mean_weight": np.array([ops[k]["mean_weight"] for k in names])}


def _format_saturation(sat: float) -> str:
    return "never (beta = 0)" if math.isinf(sat) else f"A >= {sat:.3g}"


def _draw(ax_hist, ax_bars, data: dict, tau: float, adv_label: str, scope: str) -> None:
    edges = data["bin_edges"]
    ax_hist.bar(edges[:-1], data["hist_counts"], width=np.diff(edges), align="edge",
                color="tab:blue", edgecolor="white", linewidth=0.3)
    ax_hist.axvline(data["clip"], color="tab:red", linestyle="--", label=f"clip = {data['clip']:.3g}")
    ax_hist.set_xscale("log")
    ax_hist.set_xlabel(f"weight w = min(exp(beta A), clip)   [A: {adv_label}]")
    ax_hist.set_ylabel("samples per bin")
    if data["weights"].min() < edges[0]:
        ax_hist.text(0.02, 0.8, f"w < {edges[0]:.0e} counted in the first bin", fontsize="small",
                     transform=ax_hist.transAxes)
    ax_hist.legend(loc="upper left", fontsize="small")
    ax_hist.set_title(
        f"beta = {data['beta']:.3g}, tau = {tau:g}, clip = {data['clip']:.3g}, {scope}: n = {data['n']}\n"
        f"clipped {100 * data['fraction_clipped']:.1f}%, saturates at "
        f"{_format_saturation(data['saturation_point'])}, ESS/n = {data['ess_fraction']:.3f}",
        fontsize="medium")

    names = data["bar_operators"]
    x = np.arange(len(names))
    ax_bars.bar(x - 0.2, data["sample_share"], width=0.4, color="0.7", label="share of samples")
    ax_bars.bar(x + 0.2, data["mass_share"], width=0.4, color="tab:orange", label="share of weight mass")
    # The mean weight under each name says the same thing as a ratio: mass share / sample share.
    ax_bars.set_xticks(x, [f"{k}\nmean w {m:.3g}" for k, m in zip(names, data["mean_weight"])])
    ax_bars.set_xlabel("data operator")
    ax_bars.set_ylabel("share of the selection (fraction)")
    ax_bars.set_ylim(0, 1)
    ax_bars.legend(loc="upper right", fontsize="small")
    ax_bars.set_title("share of samples vs share of weight mass", fontsize="medium")


def _scope(task_filter: str, operator_filter) -> str:
    ops = [operator_filter] if isinstance(operator_filter, str) else list(operator_filter)
    return f"task {task_filter}, operator {'+'.join(ops) or 'none'}"


def beta_range(advantages, beta: float) -> tuple[float, float]:
    """The beta slider's ends: beta * std(A) from BETA_SPAN[0] to BETA_SPAN[1], and `beta`."""
    std = float(np.std(advantages))
    scale = 1.0 / std if std > 0 else 1.0
    return min(BETA_SPAN[0] * scale, beta), max(BETA_SPAN[1] * scale, beta)


def log_slider(value: float, lo: float, hi: float, step: float = 0.005, **kwargs):
    """A base-10 log slider over about [lo, hi] whose grid of steps (in log10 units) passes
    through `value`: the handle sits exactly on it, and an arrow key pressed and then undone
    comes back to it, instead of to the nearest step counted from `lo`."""
    at = math.log10(value)
    below = math.floor((at - math.log10(lo)) / step + 1e-9)
    above = math.floor((math.log10(hi) - at) / step + 1e-9)
    return ipywidgets.FloatLogSlider(value=value, base=10, min=at - below * step,
                                     max=at + above * step, step=step, readout_format=".3g",
                                     **kwargs)


def status_html(data: dict, adv_label: str) -> str:
    """The numbers under the controls: n, clipped share, saturation, ESS, and per operator the
    shares of samples and of weight mass (what the right-hand panel draws, as numbers)."""
    td = '<td style="padding: 0 0.8em; text-align: right">'
    head = "".join(f'<th style="padding: 0 0.8em">{h}</th>' for h in
                   ("operator", "samples", "share of samples", "share of weight mass", "mean w"))
    rows = "".join(
        f"<tr>{td}{html.escape(name)}</td>{td}{s['n']}</td>{td}{s['sample_share']:.3f}</td>"
        f"{td}{s['mass_share']:.3f}</td>{td}{s['mean_weight']:.3g}</td></tr>"
        for name, s in ((k, data["operators"][k]) for k in data["bar_operators"]))
    return (f"n = {data['n']} samples, clipped {100 * data['fraction_clipped']:.1f}%, "
            f"saturates at {_format_saturation(data['saturation_point'])} "
            f"({html.escape(adv_label)}), ESS = {data['ess']:.1f} "
            f"(ESS/n = {data['ess_fraction']:.3f})"
            f'<table class="weight-mass"><tr>{head}</tr>{rows}</table>')


class AdvantageExplorer:
    """Sliders for beta, tau and clip, filters for task and operator, and the two panels.

    advantages: {tau: (N,) advantages}; task, operator: (N,) names. After every control change
    `data` holds the numbers last drawn (weight_summary's dict plus hist_counts, bin_edges,
    bar_operators, sample_share, mass_share, mean_weight, tau, task_filter and operator_filter; or `error` and
    n = 0 when the filters select nothing), and `figure` the matplotlib Figure.
    Display `explorer.widget` (or the explorer itself).
    """

    def __init__(self, advantages: Mapping[float, np.ndarray], task, operator, beta: float = 3.0,
                 tau: float | None = None, clip: float = 100.0, adv_label: str = "advantage A"):
        self._task, self._operator = check_inputs(advantages, task, operator)
        self._advantages = {float(k): np.asarray(v, dtype=np.float64) for k, v in advantages.items()}
        taus = sorted(self._advantages)
        tau = taus[len(taus) // 2] if tau is None else _tau_key(taus, tau)
        if not beta > 0:
            raise ValueError(f"beta must be > 0 for the explorer's log slider, got {beta}")
        if not clip > 0:
            raise ValueError(f"clip must be > 0, got {clip}")
        self.adv_label = adv_label
        self._operator_names = list(dict.fromkeys(self._operator.tolist()))

        # continuous_update=False: each redraw renders a PNG (tenths of a second), so the events of
        # a drag would queue up behind each other.
        # Only beta * std(A) matters (eq. 11-12), so the beta slider spans BETA_SPAN of it on a
        # log scale, on a long track: a pixel moves beta by about 1.3% (measured in Chromium by
        # tests/test_browser_widget.py), not 6% as on the default 124-px track over 3.3 decades.
        lo, hi = beta_range(self._advantages[tau], beta)
        self.beta = log_slider(beta, lo, hi, description="beta", continuous_update=False,
                               layout=ipywidgets.Layout(width="640px"))
        self.tau = ipywidgets.SelectionSlider(
            options=[(f"{t:g}", t) for t in taus], value=tau, description="tau",
            continuous_update=False, layout=ipywidgets.Layout(width="320px"))
        self.clip = log_slider(clip, min(1.5, clip), max(200.0, clip), description="clip",
                               continuous_update=False, layout=ipywidgets.Layout(width="420px"))
        self.task = ipywidgets.Dropdown(options=[ALL] + sorted(set(self._task.tolist())),
                                        value=ALL, description="task")
        self.operator = ipywidgets.SelectMultiple(
            options=[ALL] + self._operator_names, value=(ALL,), description="operator",
            rows=min(6, len(self._operator_names) + 1))
        self.status = ipywidgets.HTML()
        # The kernel redraws: while other cells run (Run All) a moved control waits for them,
        # and nothing in the browser would say so.
        self.hint = ipywidgets.HTML(
            "<small>Redrawn by the kernel: while other cells are running (e.g. under Run All) a "
            "moved control takes effect only once they have finished. Ctrl+click (Cmd+click) "
            "toggles an operator.</small>")
        self.image = ipywidgets.Image(format="png")
        # A Figure outside pyplot: the inline backend would otherwise show it again under the
        # cell, and pyplot would keep every explorer's figure alive.
        self.figure = matplotlib.figure.Figure(figsize=(12, 4.2), layout="constrained")
        self.widget = ipywidgets.VBox([
            self.beta,
            ipywidgets.HBox([self.tau, self.clip]),
            ipywidgets.HBox([self.task, self.operator]),
            self.hint, self.status, self.image])
        self.data: dict = {}
        for control in (self.beta, self.tau, self.clip, self.task, self.operator):
            control.observe(self.update, names="value")
        self.update()

    def update(self, change=None) -> None:
        """Recompute the weights for the controls' current values and redraw."""
        tau = self.tau.value
        filters = {"tau": tau, "task_filter": self.task.value,
                   "operator_filter": tuple(self.operator.value)}
        try:
            if not self.operator.value:
                raise ValueError("no operator is selected: click 'all' or one operator")
            mask = selection_mask(self._task, self._operator, self.task.value, self.operator.value)
        except ValueError as err:  # e.g. a task that has no sample of the chosen operator
            self.data = {"n": 0, "error": str(err), **filters}
            self.status.value = f"<b>Nothing to show:</b> {html.escape(str(err))}"
            self.figure.clear()
            # an Image with no bytes shows the browser's broken-image icon: hide it instead
            self.image.layout.display = "none"
            return
        self.image.layout.display = None
        summary = weight_summary(self._advantages[tau][mask], self.beta.value, self.clip.value,
                                 self._operator[mask])
        self.data = {**_panel_data(summary, self._operator_names), **filters}

        self.figure.clear()
        ax_hist, ax_bars = self.figure.subplots(1, 2, width_ratios=[3, 2])
        _draw(ax_hist, ax_bars, self.data, tau, self.adv_label,
              _scope(self.task.value, self.operator.value))
        buffer = io.BytesIO()
        self.figure.savefig(buffer, format="png", dpi=90)
        self.image.value = buffer.getvalue()
        self.status.value = status_html(self.data, self.adv_label)

    def _repr_mimebundle_(self, **kwargs):
        return self.widget._repr_mimebundle_(**kwargs)


def static_figure(advantages: Mapping[float, np.ndarray], task, operator, settings,
                  adv_label: str = "advantage A"):
    """The explorer's two panels for fixed settings, one row each (for papermill/headless runs).

    settings: a sequence of (beta, tau, clip) tuples or of mappings with keys beta, tau, clip
    and optionally task and operator (filters, as in `selection_mask`). Returns a pyplot
    Figure (so `plt.show()` shows it, like the notebooks' other figures).
    """
    import matplotlib.pyplot as plt  # here, so importing this module never picks a backend

    task, operator = check_inputs(advantages, task, operator)
    settings = list(settings)
    if not settings:
        raise ValueError("settings must hold at least one (beta, tau, clip)")
    rows = []
    for i, setting in enumerate(settings):
        if isinstance(setting, Mapping):
            missing = {"beta", "tau", "clip"} - set(setting)
            if missing:
                raise ValueError(f"settings[{i}] lacks {sorted(missing)}")
            beta, tau, clip = setting["beta"], setting["tau"], setting["clip"]
            task_filter, operator_filter = setting.get("task", ALL), setting.get("operator", ALL)
        else:
            if len(setting) != 3:
                raise ValueError(f"settings[{i}] must be (beta, tau, clip), got {setting!r}")
            (beta, tau, clip), task_filter, operator_filter = setting, ALL, ALL
        mask = selection_mask(task, operator, task_filter, operator_filter)
        summary = weight_summary(pick_tau(advantages, tau)[mask], beta, clip, operator[mask])
        rows.append((_panel_data(summary, list(dict.fromkeys(operator.tolist()))), float(tau),
                     _scope(task_filter, operator_filter)))

    fig, axes = plt.subplots(len(rows), 2, figsize=(12, 4.2 * len(rows)), squeeze=False,
                             width_ratios=[3, 2], layout="constrained")
    for (data, tau, scope), (ax_hist, ax_bars) in zip(rows, axes):
        _draw(ax_hist, ax_bars, data, tau, adv_label, scope)
    return fig
