"""The advantage-weight explorer of NF-IQL (paper eq. 12): w = min(exp(beta A), clip).

A = Q-bar - V(c), with V an expectile-tau baseline, is computed elsewhere (the notebook runs the
trained critics over a subsample of the offline dataset) and handed in as one advantage array
per fitted tau. This module only shows what `nfiql.weight_summary` computes from them (the
weights, with `nfiql.advantage_weights`): how much is clipped, how many samples the weights are
worth (ESS), and which data operators (clean, gauss, eps, sloppy, miscal, ...) receive the mass.

    AdvantageExplorer(advantages, task, operator, outcome)  sliders and filters; `.widget` to display
    static_figure(advantages, task, operator, settings)      the same panels for fixed settings

Given each chunk's episode outcome, the explorer also filters by it (all / successful / failed
episodes) and sets the NF-IQL weights beside filtered BC's (w = 1 on the chunks of successful
episodes, 0 elsewhere: `filtered_bc_weights`, `weight_shares`), the baseline that needs only the
success labels.

The other widgets of the course, each a few sliders over arrays computed once (no training in a
callback), with pure functions for their numbers:

    HublExplorer          notebook 04: HUBL's alpha over the relabeled prefix targets along real
                          episodes, with one fixed V, and the lambda staircase over trajectory
                          ranks (paper eq. 18-21; `hubl_targets`, `lambda_staircase`)
    TemperatureExplorer   notebook 01: the toy flow's samples at a sampling temperature T
                          (z ~ N(0, T^2 I), eq. 7), which side of the obstacle they pass and how
                          far they spread (`temperature_stats`)
    CostModelExplorer     notebook 06: the cost model fitted in a latency.json (t = a + b calls +
                          c MACs) at another H, batch, number of flow blocks or student depth,
                          against the points measured there (`predicted_latency_ms`,
                          `reference_points`)

Every widget draws with plain matplotlib into a PNG shown by an `ipywidgets.Image`, so it works
in JupyterLab without ipympl and does not depend on which matplotlib backend the kernel uses.
"""
from __future__ import annotations

import dataclasses
import html
import io
import json
import math
import os
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import ipywidgets
import matplotlib.figure
import matplotlib.patches
import numpy as np
import torch
from matplotlib.collections import LineCollection

from romanflow_lite import hubl, toy
from romanflow_lite.nfiql import weight_mass, weight_summary

ALL = "all"
SUCCESSFUL, FAILED = "successful episodes", "failed episodes"
OUTCOMES = (ALL, SUCCESSFUL, FAILED)
# the explorer's two weighting schemes
NFIQL_WEIGHTS, FILTERED_BC_WEIGHTS = "NF-IQL weights", "filtered-BC weights"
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


def check_outcome(outcome, n: int) -> np.ndarray | None:
    """Each chunk's episode outcome as a bool (N,) array (True: the episode succeeded), or None."""
    if outcome is None:
        return None
    ok = np.asarray(outcome)
    if ok.shape != (n,):
        raise ValueError(f"outcome must have one entry per sample, shape ({n},), got {ok.shape}")
    if ok.dtype != bool and not np.isin(ok, (0, 1)).all():
        raise ValueError("outcome must hold booleans (True: the chunk's episode succeeded)")
    return ok.astype(bool)


def selection_mask(task, operator, task_filter: str = ALL, operator_filter=ALL, outcome=None,
                   outcome_filter: str = ALL) -> np.ndarray:
    """Boolean (N,) mask of the samples kept by the filters.

    task_filter: "all" or one task name. operator_filter: "all", one name, or several names
    (a selection that contains "all" keeps every operator). outcome_filter: "all",
    SUCCESSFUL or FAILED, on the (N,) episode outcomes `outcome`.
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
    if outcome_filter != ALL:
        if outcome_filter not in OUTCOMES:
            raise ValueError(f"outcome_filter must be one of {OUTCOMES}, got {outcome_filter!r}")
        if outcome is None:
            raise ValueError(f"outcome_filter={outcome_filter!r} needs each sample's episode outcome")
        ok = check_outcome(outcome, len(task))
        mask &= ok if outcome_filter == SUCCESSFUL else ~ok
    if not mask.any():
        episodes = "" if outcome_filter == ALL else f" among {outcome_filter}"
        raise ValueError(f"no sample matches task={task_filter!r} and operator={operator_filter!r}{episodes}")
    return mask


def filtered_bc_weights(outcome) -> np.ndarray:
    """Filtered BC as a weighting of the chunks: w = 1 on those of successful episodes, else 0."""
    ok = np.asarray(outcome)
    if ok.ndim != 1:
        raise ValueError(f"outcome must be 1-D (N,), got shape {ok.shape}")
    return np.where(ok.astype(bool), 1.0, 0.0)


def success_share(weights, outcome) -> float:
    """The share of the weight mass on chunks of successful episodes (NaN if every weight is 0)."""
    w, ok = np.asarray(weights, dtype=np.float64), np.asarray(outcome, dtype=bool)
    total = float(w.sum())
    return float(w[ok].sum()) / total if total > 0 else math.nan


def weight_shares(weights, operator, outcome=None) -> dict:
    """What the explorer states about any weights w >= 0 of N chunks: n, ess = (sum w)^2 / sum w^2
    and ess_fraction (ESS / n; both 0 when every weight is 0), success_share (given the
    outcomes), and per operator (in order of first appearance) n, sample_share, mass_share
    (NaN when every weight is 0) and mean_weight."""
    w, ops = np.asarray(weights, dtype=np.float64), np.asarray(operator)
    if w.ndim != 1 or w.size == 0 or ops.shape != w.shape:
        raise ValueError(f"weights and operator must be equal non-empty 1-D shapes, got {w.shape}, {ops.shape}")
    if not np.all(np.isfinite(w)) or (w < 0).any():
        raise ValueError("weights must be finite and >= 0")
    return {"weights": w, **weight_mass(w, ops),
            "success_share": math.nan if outcome is None else success_share(w, outcome)}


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


def _with_outcome(data: dict, ok: np.ndarray, operator: np.ndarray) -> dict:
    """The panel data plus the outcome's numbers: NF-IQL's share of the weight on successful
    episodes, and filtered BC's weights (`weight_shares`) over the same selection."""
    fbc = weight_shares(filtered_bc_weights(ok), operator, ok)
    names = data["bar_operators"]
    succeeded_counts, _ = np.histogram(np.clip(data["weights"][ok], data["bin_edges"][0], data["bin_edges"][-1]),
                                       bins=data["bin_edges"])
    return {**data, "outcome": ok, "n_successful": int(ok.sum()),
            "success_share": success_share(data["weights"], ok),
            "successful_sample_share": float(ok.mean()),
            "hist_counts_successful": succeeded_counts,
            "filtered_bc": fbc,
            "fbc_mass_share": np.array([fbc["operators"][k]["mass_share"] for k in names])}


def explorer_numbers(advantages: Mapping[float, np.ndarray], task, operator, beta: float, tau: float,
                     clip: float, task_filter: str = ALL, operator_filter=ALL, outcome=None,
                     outcome_filter: str = ALL) -> dict:
    """Everything the explorer draws and states for one setting of its controls (one call of
    nfiql.weight_summary): the weight summary, the panels' data and, given the outcomes, the
    filtered-BC side (`_with_outcome`). Raises ValueError when the filters select nothing."""
    task, operator = np.asarray(task).astype(str), np.asarray(operator).astype(str)
    ok = check_outcome(outcome, len(task))
    mask = selection_mask(task, operator, task_filter, operator_filter, ok, outcome_filter)
    summary = weight_summary(pick_tau(advantages, tau)[mask], beta, clip, operator[mask])
    data = _panel_data(summary, list(dict.fromkeys(operator.tolist())))
    return data if ok is None else _with_outcome(data, ok[mask], operator[mask])


def _format_saturation(sat: float) -> str:
    return "never (beta = 0)" if math.isinf(sat) else f"A >= {sat:.3g}"


def _format_share(x: float) -> str:
    return "undefined (no weight)" if math.isnan(x) else f"{x:.3f}"


def _draw_nfiql_histogram(ax_hist, data: dict, tau: float, adv_label: str, scope: str) -> None:
    edges = data["bin_edges"]
    if "outcome" in data:  # stacked: where the successful episodes' chunks sit among the weights
        ok_counts = data["hist_counts_successful"]
        ax_hist.bar(edges[:-1], data["hist_counts"] - ok_counts, width=np.diff(edges), align="edge",
                    color="tab:red", edgecolor="white", linewidth=0.3, label="failed episodes")
        ax_hist.bar(edges[:-1], ok_counts, bottom=data["hist_counts"] - ok_counts, width=np.diff(edges),
                    align="edge", color="tab:green", edgecolor="white", linewidth=0.3,
                    label="successful episodes")
    else:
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
    on_success = (f", on successful episodes {_format_share(data['success_share'])}"
                  if "outcome" in data else "")
    ax_hist.set_title(
        f"beta = {data['beta']:.3g}, tau = {tau:g}, clip = {data['clip']:.3g}, {scope}: n = {data['n']}\n"
        f"clipped {100 * data['fraction_clipped']:.1f}%, saturates at "
        f"{_format_saturation(data['saturation_point'])}, ESS/n = {data['ess_fraction']:.3f}{on_success}",
        fontsize="medium")


def _draw_filtered_bc(ax_hist, data: dict, scope: str) -> None:
    fbc, n_ok = data["filtered_bc"], data["n_successful"]
    ax_hist.bar([0, 1], [data["n"] - n_ok, n_ok], width=0.5, color=["tab:red", "tab:green"])
    ax_hist.set_xticks([0, 1], ["w = 0\n(failed episodes)", "w = 1\n(successful episodes)"])
    ax_hist.set_xlim(-0.6, 1.6)
    ax_hist.set_xlabel("filtered-BC weight w (1 on the chunks of successful episodes, 0 elsewhere)")
    ax_hist.set_ylabel("samples")
    ax_hist.set_title(f"filtered-BC weights, {scope}: n = {data['n']}\n"
                      f"ESS/n = {fbc['ess_fraction']:.3f}, on successful episodes "
                      f"{_format_share(fbc['success_share'])}", fontsize="medium")


def _draw(ax_hist, ax_bars, data: dict, tau: float, adv_label: str, scope: str,
          scheme: str = NFIQL_WEIGHTS) -> None:
    if scheme == FILTERED_BC_WEIGHTS:
        _draw_filtered_bc(ax_hist, data, scope)
    else:
        _draw_nfiql_histogram(ax_hist, data, tau, adv_label, scope)

    names = data["bar_operators"]
    x = np.arange(len(names))
    if "outcome" in data:  # both schemes side by side, whichever the left panel shows
        width = 0.27
        ax_bars.bar(x - width, data["sample_share"], width=width, color="0.7", label="share of samples")
        ax_bars.bar(x, data["mass_share"], width=width, color="tab:orange", label="NF-IQL weight mass")
        ax_bars.bar(x + width, np.nan_to_num(data["fbc_mass_share"]), width=width, color="tab:green",
                    label="filtered-BC weight mass")
        title = "weight mass per operator: NF-IQL and filtered BC"
    else:
        ax_bars.bar(x - 0.2, data["sample_share"], width=0.4, color="0.7", label="share of samples")
        ax_bars.bar(x + 0.2, data["mass_share"], width=0.4, color="tab:orange", label="share of weight mass")
        title = "share of samples vs share of weight mass"
    # The mean weight under each name says the same thing as a ratio: mass share / sample share.
    ax_bars.set_xticks(x, [f"{k}\nmean w {m:.3g}" for k, m in zip(names, data["mean_weight"])])
    ax_bars.set_xlabel("data operator (mean w: NF-IQL)")
    ax_bars.set_ylabel("share of the selection (fraction)")
    ax_bars.set_ylim(0, 1)
    ax_bars.legend(loc="upper right", fontsize="small")
    ax_bars.set_title(title, fontsize="medium")


def _scope(task_filter: str, operator_filter, outcome_filter: str = ALL) -> str:
    ops = [operator_filter] if isinstance(operator_filter, str) else list(operator_filter)
    episodes = "" if outcome_filter == ALL else f", {outcome_filter}"
    return f"task {task_filter}, operator {'+'.join(ops) or 'none'}{episodes}"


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


def _nfiql_line(data: dict, adv_label: str) -> str:
    return (f"n = {data['n']} samples, clipped {100 * data['fraction_clipped']:.1f}%, "
            f"saturates at {_format_saturation(data['saturation_point'])} "
            f"({html.escape(adv_label)}), ESS = {data['ess']:.1f} "
            f"(ESS/n = {data['ess_fraction']:.3f})")


def _fbc_line(data: dict) -> str:
    fbc = data["filtered_bc"]
    return (f"n = {data['n']} samples, {data['n_successful']} of successful episodes, "
            f"ESS = {fbc['ess']:.1f} (ESS/n = {fbc['ess_fraction']:.3f}), "
            f"share of weight on successful episodes {_format_share(fbc['success_share'])}")


def status_html(data: dict, adv_label: str, scheme: str = NFIQL_WEIGHTS) -> str:
    """The numbers under the controls: n, clipped share, saturation, ESS, and per operator the
    shares of samples and of weight mass (what the right-hand panel draws, as numbers). Given
    the outcomes, the shown scheme's line first, the other's below it, and the table holds both
    schemes' weight mass per operator."""
    td = '<td style="padding: 0 0.8em; text-align: right">'
    has_outcome = "outcome" in data
    heads = ["operator", "samples", "share of samples", "share of weight mass", "mean w"]
    if has_outcome:
        heads[3:] = ["NF-IQL weight mass", "NF-IQL mean w", "filtered-BC weight mass"]
    head = "".join(f'<th style="padding: 0 0.8em">{h}</th>' for h in heads)
    rows = ""
    for k, name in enumerate(data["bar_operators"]):
        s = data["operators"][name]
        fbc = f"{td}{_format_share(data['fbc_mass_share'][k])}</td>" if has_outcome else ""
        rows += (f"<tr>{td}{html.escape(name)}</td>{td}{s['n']}</td>{td}{s['sample_share']:.3f}</td>"
                 f"{td}{s['mass_share']:.3f}</td>{td}{s['mean_weight']:.3g}</td>{fbc}</tr>")
    table = f'<table class="weight-mass"><tr>{head}</tr>{rows}</table>'
    if not has_outcome:
        return _nfiql_line(data, adv_label) + table
    nfiql = (f"{_nfiql_line(data, adv_label)}, share of weight on successful episodes "
             f"{_format_share(data['success_share'])} (share of samples {data['successful_sample_share']:.3f})")
    lines = {NFIQL_WEIGHTS: f"<b>NF-IQL weights</b> (eq. 12, beta {data['beta']:.3g}, clip {data['clip']:.3g}): {nfiql}",
             FILTERED_BC_WEIGHTS: f"<b>filtered-BC weights</b> (w = 1 on successful episodes, 0 elsewhere): "
                                  f"{_fbc_line(data)}"}
    other = FILTERED_BC_WEIGHTS if scheme == NFIQL_WEIGHTS else NFIQL_WEIGHTS
    return (f'<div class="scheme-shown">shown: {lines[scheme]}</div>'
            f'<div class="scheme-other">beside it: {lines[other]}</div>' + table)


class AdvantageExplorer:
    """Sliders for beta, tau and clip, filters for task and operator, and the two panels.

    advantages: {tau: (N,) advantages}; task, operator: (N,) names; outcome: (N,) whether each
    chunk's episode succeeded, or None. With the outcome, an episode filter (all / successful /
    failed episodes) and the weights' toggle between NF-IQL's and filtered BC's (w = 1 on
    successful episodes' chunks, 0 elsewhere), whose weight mass per operator, ESS and share on
    successful episodes are stated beside NF-IQL's. After every control change `data` holds the
    numbers last drawn (`explorer_numbers`' dict plus tau, task_filter, operator_filter,
    outcome_filter and scheme; or `error` and n = 0 when the filters select nothing), and
    `figure` the matplotlib Figure. Display `explorer.widget` (or the explorer itself).
    """

    def __init__(self, advantages: Mapping[float, np.ndarray], task, operator, beta: float = 3.0,
                 tau: float | None = None, clip: float = 100.0, adv_label: str = "advantage A",
                 outcome=None):
        self._task, self._operator = check_inputs(advantages, task, operator)
        self._outcome = check_outcome(outcome, len(self._task))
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
        # Only beta * std(A) matters (eq. 12-13), so the beta slider spans BETA_SPAN of it on a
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
        # Without the outcomes these two stay None and the explorer is NF-IQL's alone.
        self.outcome = self.scheme = None
        filters = [self.task]
        if self._outcome is not None:
            self.outcome = ipywidgets.Dropdown(options=list(OUTCOMES), value=ALL, description="episodes")
            self.scheme = ipywidgets.ToggleButtons(
                options=[NFIQL_WEIGHTS, FILTERED_BC_WEIGHTS], value=NFIQL_WEIGHTS, description="weights",
                tooltips=["w = min(exp(beta A), clip)", "w = 1 on the chunks of successful episodes, 0 elsewhere"])
            filters.append(self.outcome)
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
            ipywidgets.HBox([ipywidgets.VBox(filters), self.operator]),
            *([self.scheme] if self.scheme is not None else []),
            self.hint, self.status, self.image])
        self.widget.add_class("rf-advantage-explorer")
        self.data: dict = {}
        for control in (self.beta, self.tau, self.clip, self.task, self.operator, self.outcome, self.scheme):
            if control is not None:
                control.observe(self.update, names="value")
        self.update()

    def update(self, change=None) -> None:
        """Recompute the weights for the controls' current values and redraw."""
        tau = self.tau.value
        outcome_filter = ALL if self.outcome is None else self.outcome.value
        scheme = NFIQL_WEIGHTS if self.scheme is None else self.scheme.value
        filters = {"tau": tau, "task_filter": self.task.value, "operator_filter": tuple(self.operator.value),
                   "outcome_filter": outcome_filter, "scheme": scheme}
        try:
            if not self.operator.value:
                raise ValueError("no operator is selected: click 'all' or one operator")
            data = explorer_numbers(self._advantages, self._task, self._operator, self.beta.value, tau,
                                    self.clip.value, self.task.value, self.operator.value, self._outcome,
                                    outcome_filter)
        except ValueError as err:  # e.g. a task that has no sample of the chosen operator
            self.data = {"n": 0, "error": str(err), **filters}
            self.status.value = f"<b>Nothing to show:</b> {html.escape(str(err))}"
            self.figure.clear()  # the next selection lays the panels out again
            # an Image with no bytes shows the browser's broken-image icon: hide it instead
            self.image.layout.display = "none"
            return
        self.image.layout.display = None
        self.data = {**data, **filters}
        scope = _scope(self.task.value, self.operator.value, outcome_filter)
        self.image.value = _redraw(self.figure, lambda fig: fig.subplots(1, 2, width_ratios=[3, 2]),
                                   lambda axes: _draw(*axes, self.data, tau, self.adv_label, scope, scheme),
                                   # filters and schemes change the tick labels' widths: lay out anew
                                   relayout=True)
        self.status.value = status_html(self.data, self.adv_label, scheme)

    def _repr_mimebundle_(self, **kwargs):
        return self.widget._repr_mimebundle_(**kwargs)


def _png(figure, dpi: int = 90) -> bytes:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()


def _redraw(figure, make_axes, draw, relayout: bool = False) -> bytes:
    """Draw into the figure's panels and render the PNG. The first time (or with `relayout`),
    `make_axes` creates the panels and the constrained layout places them; later redraws clear
    and reuse the panels at the places found then: running the layout again took half of a
    redraw's time, and panels whose tick labels keep their widths need it only once."""
    if relayout:
        figure.clear()
    if figure.axes:
        for ax in figure.axes:
            ax.clear()
        figure.set_layout_engine("none")
    else:
        figure.set_layout_engine("constrained")
        make_axes(figure)
    draw(figure.axes)
    return _png(figure)


def static_figure(advantages: Mapping[float, np.ndarray], task, operator, settings,
                  adv_label: str = "advantage A", outcome=None):
    """The explorer's two panels for fixed settings, one row each (for papermill/headless runs).

    settings: a sequence of (beta, tau, clip) tuples or of mappings with keys beta, tau, clip
    and optionally task and operator (filters, as in `selection_mask`) and, given the (N,)
    outcomes, episodes (all / SUCCESSFUL / FAILED) and weights (NFIQL_WEIGHTS or
    FILTERED_BC_WEIGHTS: which scheme the left panel shows). Returns a pyplot Figure (so
    `plt.show()` shows it, like the notebooks' other figures).
    """
    import matplotlib.pyplot as plt  # here, so importing this module never picks a backend

    task, operator = check_inputs(advantages, task, operator)
    outcome = check_outcome(outcome, len(task))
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
            outcome_filter, scheme = setting.get("episodes", ALL), setting.get("weights", NFIQL_WEIGHTS)
        else:
            if len(setting) != 3:
                raise ValueError(f"settings[{i}] must be (beta, tau, clip), got {setting!r}")
            (beta, tau, clip), task_filter, operator_filter = setting, ALL, ALL
            outcome_filter, scheme = ALL, NFIQL_WEIGHTS
        if scheme not in (NFIQL_WEIGHTS, FILTERED_BC_WEIGHTS) or (scheme == FILTERED_BC_WEIGHTS and outcome is None):
            raise ValueError(f"settings[{i}]: weights={scheme!r} must be {NFIQL_WEIGHTS!r} or, given the "
                             f"outcomes, {FILTERED_BC_WEIGHTS!r}")
        data = explorer_numbers(advantages, task, operator, beta, tau, clip, task_filter, operator_filter,
                                outcome, outcome_filter)
        rows.append((data, float(tau), _scope(task_filter, operator_filter, outcome_filter), scheme))

    fig, axes = plt.subplots(len(rows), 2, figsize=(12, 4.2 * len(rows)), squeeze=False,
                             width_ratios=[3, 2], layout="constrained")
    for (data, tau, scope, scheme), (ax_hist, ax_bars) in zip(rows, axes):
        _draw(ax_hist, ax_bars, data, tau, adv_label, scope, scheme)
    return fig


# ----------------------------------------------------------------------------- shared by the widgets below

def _figure(width: float, height: float):
    # A Figure outside pyplot, as the explorer's: nothing is shown twice or kept alive by pyplot.
    return matplotlib.figure.Figure(figsize=(width, height), layout="constrained")


def _table(css_class: str, heads: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    td = '<td style="padding: 0 0.8em; text-align: right">'
    head = "".join(f'<th style="padding: 0 0.8em">{html.escape(h)}</th>' for h in heads)
    body = "".join("<tr>" + "".join(f"{td}{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows)
    return f'<table class="{css_class}"><tr>{head}</tr>{body}</table>'


KERNEL_HINT = ("<small>Redrawn by the kernel from arrays computed once: while other cells are running "
               "(e.g. under Run All) a moved control takes effect only once they have finished.</small>")


class _PngWidget:
    """Controls, a status line with the numbers and the figure as a PNG. Subclasses fill in
    `_numbers` (the state for the controls' values), `_panels` (the figure's axes, made once),
    `_draw` (the panels from the numbers) and `_status` (the numbers as HTML)."""

    css_class = ""

    def _build(self, controls: Sequence, figsize: tuple[float, float]) -> None:
        self.status = ipywidgets.HTML()
        self.hint = ipywidgets.HTML(KERNEL_HINT)
        self.image = ipywidgets.Image(format="png")
        self.figure = _figure(*figsize)
        self.widget = ipywidgets.VBox([*controls, self.hint, self.status, self.image])
        self.widget.add_class(self.css_class)
        self.data: dict = {}

    def _watch(self, *controls) -> None:
        for control in controls:
            control.observe(self.update, names="value")
        self.update()

    def update(self, change=None) -> None:
        """Recompute the numbers for the controls' current values and redraw."""
        self.data = self._numbers()
        self.image.value = _redraw(self.figure, self._panels, lambda axes: self._draw(self.data, axes))
        self.status.value = self._status(self.data)

    def _repr_mimebundle_(self, **kwargs):
        return self.widget._repr_mimebundle_(**kwargs)


# ----------------------------------------------------------------------------- HUBL (notebook 04)

EPISODE_KEYS = ("label", "t", "rewards", "dones", "next_returns", "rank", "next_values", "returns")


def hubl_targets(rewards, dones, next_returns, rank, next_values, alpha: float, gamma: float) -> np.ndarray:
    """Mean over the H prefixes of HUBL's relabeled prefix targets for W windows of one episode.

    rewards, dones, next_returns (G_{t+1}), next_values (V(c_{t+k+1}), held fixed): (W, H); rank:
    lambda / alpha of the episode (a number or (W,)). lambda = alpha rank (eq. 20), r~ and gamma~
    from `hubl.relabel` (eq. 21), then eq. 8's prefix targets on them (`hubl.hubl_prefix_targets`);
    alpha 0 gives eq. 8's own targets. Returns (W,).
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
    r, d, g_next, v = (np.asarray(x, dtype=np.float64) for x in (rewards, dones, next_returns, next_values))
    if r.ndim != 2 or not (r.shape == d.shape == g_next.shape == v.shape):
        raise ValueError(f"rewards, dones, next_returns and next_values must share one (W, H) shape, got "
                         f"{r.shape}, {d.shape}, {g_next.shape}, {v.shape}")
    lam = alpha * np.asarray(rank, dtype=np.float64).reshape(-1, 1)
    r_new, g_new = hubl.relabel(r, d, g_next, lam, gamma)
    y = hubl.hubl_prefix_targets(torch.from_numpy(r_new), torch.from_numpy(g_new), torch.from_numpy(v))
    return y.mean(dim=1).numpy()


def lambda_staircase(scores, alpha: float) -> dict:
    """Eq. 20's lambda_n = alpha #{m : s_m <= s_n} / N of every trajectory, sorted by score:
    x (N,) the rank fraction (k + 1) / N, lam (N,) the sorted lambdas, order (N,) the
    trajectories in that order (a stable sort: ties keep their order)."""
    s = np.asarray(scores, dtype=np.float64)
    lam = hubl.rank_lambdas(s, alpha)
    order = np.argsort(s, kind="stable")
    return {"x": (np.arange(len(s)) + 1) / len(s), "lam": lam[order], "order": order, "lambdas": lam}


def _check_episode(episode: Mapping, i: int) -> dict:
    missing = [k for k in EPISODE_KEYS if k not in episode]
    if missing:
        raise ValueError(f"episodes[{i}] lacks {missing} (needs {list(EPISODE_KEYS)})")
    e = {k: episode[k] if k == "label" else np.asarray(episode[k], dtype=np.float64) for k in EPISODE_KEYS}
    W = len(e["t"])
    if W == 0 or e["rewards"].ndim != 2 or e["rewards"].shape[0] != W or e["returns"].shape != (W,):
        raise ValueError(f"episodes[{i}]: t ({W},), returns (W,) and rewards (W, H) must share W >= 1, got "
                         f"{e['t'].shape}, {e['returns'].shape}, {e['rewards'].shape}")
    rank = np.unique(e["rank"])
    if len(rank) != 1 or not 0 < rank[0] <= 1:
        raise ValueError(f"episodes[{i}]: rank must be one value in (0, 1] (lambda / alpha of the episode), "
                         f"got {rank[:5]}")
    e["rank"] = float(rank[0])
    return e


class HublExplorer(_PngWidget):
    """HUBL's alpha as a slider: the relabeled prefix targets along a few real episodes, against
    eq. 8's raw ones and the observed return G_t, all with one fixed V, and the lambda
    staircase over the trajectory ranks.

    episodes: mappings with EPISODE_KEYS: label, t (W,) window starts, rewards, dones,
    next_returns (G_{t+1}) and next_values (V(c_{t+k+1}), computed once) (W, H), rank (lambda /
    alpha of the episode, a number or (W,)), returns (W,) G_t. scores (N,): every training
    trajectory's score s_n (eq. 19); succeeded (N,) their outcomes. `data` holds the numbers last
    drawn: alpha, per episode lam, raw, relabeled, error_raw and error_relabeled (mean |target -
    G_t|), and the staircase (x, lam, order).
    """

    css_class = "rf-hubl-explorer"

    def __init__(self, episodes: Sequence[Mapping], scores, succeeded, gamma: float, alpha: float = 0.2,
                 value_label: str = "V"):
        self.episodes = [_check_episode(e, i) for i, e in enumerate(episodes)]
        if not self.episodes:
            raise ValueError("episodes must hold at least one episode's windows")
        self.scores = np.asarray(scores, dtype=np.float64)
        self.succeeded = np.asarray(succeeded, dtype=bool)
        if self.scores.ndim != 1 or self.succeeded.shape != self.scores.shape:
            raise ValueError(f"scores and succeeded must be equal 1-D shapes, got {self.scores.shape}, "
                             f"{self.succeeded.shape}")
        lambda_staircase(self.scores, 0.0)  # checks the scores now, not at the first slider move
        self.gamma, self.value_label = float(gamma), value_label
        # eq. 8's targets do not depend on alpha: computed once
        self._raw = [hubl_targets(e["rewards"], e["dones"], e["next_returns"], e["rank"], e["next_values"],
                                  0.0, gamma) for e in self.episodes]
        self.alpha = ipywidgets.FloatSlider(value=alpha, min=0.0, max=1.0, step=0.01, description="alpha",
                                            readout_format=".2f", continuous_update=False,
                                            layout=ipywidgets.Layout(width="520px"))
        self._build([self.alpha], (4.6 * (len(self.episodes) + 1), 4.0))
        self._watch(self.alpha)

    def _numbers(self) -> dict:
        alpha = float(self.alpha.value)
        rows = []
        for e, raw in zip(self.episodes, self._raw):
            new = hubl_targets(e["rewards"], e["dones"], e["next_returns"], e["rank"], e["next_values"],
                               alpha, self.gamma)
            rows.append({"label": e["label"], "lam": alpha * e["rank"], "raw": raw, "relabeled": new,
                         "error_raw": float(np.mean(np.abs(raw - e["returns"]))),
                         "error_relabeled": float(np.mean(np.abs(new - e["returns"])))})
        stairs = lambda_staircase(self.scores, alpha)
        failed = stairs["lambdas"][~self.succeeded]
        return {"alpha": alpha, "episodes": rows, "staircase": stairs,
                "lam_failed": (float(failed.min()), float(failed.max())) if failed.size else None,
                "failed_share": float((~self.succeeded).mean())}

    def _panels(self, figure) -> None:
        figure.subplots(1, len(self.episodes) + 1)

    def _draw(self, data: dict, axes) -> None:
        for ax, e, row in zip(axes, self.episodes, data["episodes"]):
            ax.plot(e["t"], e["returns"], color="k", lw=2, label="observed return G_t (eq. 18)")
            ax.plot(e["t"], row["raw"], color="tab:blue", label="raw target, eq. 8")
            ax.plot(e["t"], row["relabeled"], color="tab:orange", ls="--",
                    label=f"relabeled, alpha {data['alpha']:.2f} (eq. 21)")
            ax.set(title=f"{row['label']}: lambda = {row['lam']:.3f}\nmean |target - G_t|: raw "
                         f"{row['error_raw']:.3f}, relabeled {row['error_relabeled']:.3f}",
                   xlabel="step t (window start)",
                   ylabel=f"mean prefix target (reward units; {self.value_label} fixed)")
            ax.legend(fontsize="x-small")
        ax = axes[-1]
        st = data["staircase"]
        ok = self.succeeded[st["order"]]
        ax.step(st["x"], st["lam"], where="post", color="0.4", lw=1)
        ax.scatter(st["x"][ok], st["lam"][ok], s=10, color="tab:green", label="successful episodes")
        ax.scatter(st["x"][~ok], st["lam"][~ok], s=10, color="tab:red", label="failed episodes")
        for k, row in enumerate(data["episodes"]):
            ax.scatter([self.episodes[k]["rank"]], [row["lam"]], s=90, marker="*", color=f"C{k + 4}",
                       zorder=3, label=row["label"])
        ax.set(title=f"lambda staircase (eq. 20) at alpha = {data['alpha']:.2f}",
               xlabel="rank of the episode / N (by score s_n)",
               ylabel="lambda (fraction of G in the target)", ylim=(-0.02, 1.02))
        ax.legend(fontsize="x-small", loc="upper left")

    def _status(self, data: dict) -> str:
        lam = data["staircase"]["lambdas"]
        failed = data["lam_failed"]
        if failed is None:
            on_failed = "no failed episode among them"
        elif failed[0] == failed[1]:
            on_failed = f"every failed episode ({100 * data['failed_share']:.0f}% of them) on one step, lambda {failed[0]:.3f}"
        else:
            on_failed = f"failed episodes ({100 * data['failed_share']:.0f}%) at lambda {failed[0]:.3f} to {failed[1]:.3f}"
        head = (f"alpha = {data['alpha']:.2f}: lambda from {lam.min():.3f} to {lam.max():.3f} over the "
                f"{len(lam)} training episodes, {on_failed}")
        rows = [(r["label"], f"{r['lam']:.3f}", f"{r['error_raw']:.4f}", f"{r['error_relabeled']:.4f}")
                for r in data["episodes"]]
        return head + _table("hubl-episodes", ("episode", "lambda", "mean |raw target - G_t|",
                                               "mean |relabeled target - G_t|"), rows)


# ----------------------------------------------------------------------------- sampling temperature (notebook 01)

def temperature_stats(paths, offsets, task) -> dict:
    """Which side of the obstacle sampled paths pass and how they spread, per obstacle offset.

    paths (C, S, H, 2): S sampled chunks for each of C offsets (C,); task: toy.ObstacleTask.
    Returns height (C, S) (mean y of the two middle waypoints minus the offset: > 0 passes
    above), p_above (C,), hit_rate (C,) (the path enters the obstacle disc, `toy.hits_obstacle`)
    and spread (C,): the std of the height within each side, pooled (task units).
    """
    a = np.asarray(paths, dtype=np.float64)
    o = np.asarray(offsets, dtype=np.float64)
    if a.ndim != 4 or a.shape[-1] != 2 or a.shape[0] != len(o) or a.shape[2] != task.chunk:
        raise ValueError(f"paths must be (C, S, {task.chunk}, 2) for C = {len(o)} offsets, got {a.shape}")
    mid = task.chunk // 2
    height = a[:, :, mid - 1: mid + 1, 1].mean(axis=2) - o[:, None]
    above = height > 0
    hit = np.array([toy.hits_obstacle(torch.from_numpy(a[c]), torch.full((a.shape[1],), o[c], dtype=torch.float64),
                                      task).double().mean().item() for c in range(len(o))])
    side_mean = np.where(above, _masked_mean(height, above)[:, None], _masked_mean(height, ~above)[:, None])
    spread = np.sqrt(np.mean((height - side_mean) ** 2, axis=1))
    return {"height": height, "p_above": above.mean(axis=1), "hit_rate": hit, "spread": spread}


SIDE_COLOURS = ("tab:blue", "tab:orange")                  # passes above, passes below
OFFSET_COLOURS = ("tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive")


def _masked_mean(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    count = mask.sum(axis=1)
    return np.where(count > 0, (x * mask).sum(axis=1) / np.maximum(count, 1), 0.0)


class TemperatureExplorer(_PngWidget):
    """The sampling temperature as a slider: the toy flow's sampled paths at T (z ~ N(0, T^2 I),
    one fixed z scaled by T), which side of the obstacle they pass against the demonstrator, how
    often they hit it and how far they spread within a side.

    paths_by_temperature: {T: (C, S, H, 2) samples} over a grid of T, computed once; offsets
    (C,); task: toy.ObstacleTask; demo_p_above (C,): the demonstrator's P(pass above), or None;
    demos: per offset an (n, H, 2) array of demonstrations drawn in grey, or None. `data`
    holds the numbers last drawn: temperature and temperature_stats' dict at it.
    """

    css_class = "rf-temperature-explorer"

    def __init__(self, paths_by_temperature: Mapping[float, np.ndarray], offsets, task, demo_p_above=None,
                 demos=None, temperature: float = 1.0, n_drawn: int = 40):
        if not isinstance(paths_by_temperature, Mapping) or not paths_by_temperature:
            raise ValueError("paths_by_temperature must be a non-empty mapping {T: (C, S, H, 2) paths}")
        self.temperatures = sorted(float(t) for t in paths_by_temperature)
        if self.temperatures[0] < 0:
            raise ValueError(f"temperatures must be >= 0, got {self.temperatures[0]}")
        self.task, self.offsets = task, np.asarray(offsets, dtype=np.float64)
        self.paths = {float(t): np.asarray(p, dtype=np.float64) for t, p in paths_by_temperature.items()}
        self.stats = {t: temperature_stats(self.paths[t], self.offsets, task) for t in self.temperatures}
        self.demo_p_above = None if demo_p_above is None else np.asarray(demo_p_above, dtype=np.float64)
        if self.demo_p_above is not None and self.demo_p_above.shape != self.offsets.shape:
            raise ValueError(f"demo_p_above must have one entry per offset, got {self.demo_p_above.shape}")
        if demos is not None and len(demos) != len(self.offsets):
            raise ValueError(f"demos must hold one array per offset ({len(self.offsets)}), got {len(demos)}")
        self.demos, self.n_drawn = demos, n_drawn
        start = min(self.temperatures, key=lambda t: abs(t - temperature))
        self.temperature = ipywidgets.SelectionSlider(
            options=[(f"{t:.2f}", t) for t in self.temperatures], value=start, description="T",
            continuous_update=False, layout=ipywidgets.Layout(width="520px"))
        self._build([self.temperature], (4.2 * (len(self.offsets) + 1.4), 4.2))
        self._watch(self.temperature)

    def _numbers(self) -> dict:
        t = float(self.temperature.value)
        return {"temperature": t, **self.stats[t]}

    def _panels(self, figure) -> None:
        figure.subplots(1, len(self.offsets) + 1, width_ratios=[1] * len(self.offsets) + [1.4])

    def _draw(self, data: dict, axes) -> None:
        task, t = self.task, data["temperature"]
        reach = task.offset_range + task.radius + task.clearance + 0.2
        for c, (ax, o) in enumerate(zip(axes, self.offsets)):
            # one collection per kind of path: a Line2D per path made a redraw several times slower
            if self.demos is not None:
                ax.add_collection(LineCollection(np.asarray(self.demos[c])[:60], colors="0.6", linewidths=3,
                                                 alpha=0.25, label="demonstrations"))
            drawn, above = self.paths[t][c][: self.n_drawn], data["height"][c][: self.n_drawn] > 0
            for side, colour, label in ((above, SIDE_COLOURS[0], "passes above"),
                                        (~above, SIDE_COLOURS[1], "passes below")):
                if side.any():
                    ax.add_collection(LineCollection(drawn[side], colors=colour, linewidths=0.7, alpha=0.6,
                                                     label=label))
            ax.add_patch(matplotlib.patches.Circle((0, o), task.radius, color="k", alpha=0.3, label="obstacle"))
            demo = "" if self.demo_p_above is None else f" (demo {100 * self.demo_p_above[c]:.0f}%)"
            ax.set(title=f"o = {o:+.2f}: above {100 * data['p_above'][c]:.0f}%{demo}\n"
                         f"hits {100 * data['hit_rate'][c]:.0f}%, spread {data['spread'][c]:.3f}",
                   xlabel="x (task units)", ylabel="y (task units)",
                   xlim=(-task.x_span - 0.1, task.x_span + 0.1), ylim=(-reach, reach), aspect="equal")
            ax.legend(fontsize="x-small", loc="lower left")
        ax = axes[-1]
        ts = np.array(self.temperatures)
        for c, o in enumerate(self.offsets):
            colour = OFFSET_COLOURS[c % len(OFFSET_COLOURS)]
            ax.plot(ts, [self.stats[x]["p_above"][c] for x in ts], color=colour, label=f"P(above), o = {o:+.2f}")
            if self.demo_p_above is not None:
                ax.axhline(self.demo_p_above[c], color=colour, ls=":", lw=1)
        ax.plot(ts, [self.stats[x]["hit_rate"].mean() for x in ts], color="k", ls="--",
                label="hit rate (mean over offsets)")
        ax.axvline(t, color="tab:red", lw=1, label=f"T = {t:.2f}")
        ax.set(title="over the temperature grid (dotted: demonstrator)",
               xlabel="sampling temperature T (z ~ N(0, T^2 I))", ylabel="fraction of samples", ylim=(-0.03, 1.03))
        ax.legend(fontsize="x-small", loc="center right")

    def _status(self, data: dict) -> str:
        n = self.paths[data["temperature"]].shape[1]
        head = (f"T = {data['temperature']:.2f}: {n} sampled chunks per offset, z ~ N(0, T^2 I) from one fixed "
                f"draw scaled by T")
        rows = [(f"{o:+.2f}", f"{data['p_above'][c]:.3f}",
                 "-" if self.demo_p_above is None else f"{self.demo_p_above[c]:.3f}",
                 f"{data['hit_rate'][c]:.3f}", f"{data['spread'][c]:.4f}") for c, o in enumerate(self.offsets)]
        return head + _table("temperature-stats", ("offset o", "P(above), samples", "P(above), demonstrator",
                                                   "hit rate", "spread within a side (task units)"), rows)


# ----------------------------------------------------------------------------- cost model (notebook 06)

# tools.latency and sim.benchmarks import mujoco, so the functions below import them where they
# are used: importing this module for another widget loads no simulator.
COST_POLICIES = ("teacher_naive", "teacher_cached", "student")
COST_LABELS = {"teacher_naive": "teacher, naive inverse", "teacher_cached": "teacher, cached inverse",
               "student": "one-step student"}
BATCHES = (1, 2, 5, 10, 20, 50, 100, 200, 500)


def predicted_latency_ms(model: Mapping[str, float], flow_cfg, d_cfg, H: int, L: int, batch: int,
                         student_depth: int) -> dict:
    """The fitted cost model t = a + b calls + c MACs (tools/latency.py) for the teacher's two
    inverses and the student at chunk length H, L flow blocks, a batch and the student's layers
    per stage: {policy: {ms, layer_calls, macs}}."""
    from romanflow_lite.tools import latency as lt

    f = dataclasses.replace(flow_cfg, chunk=int(H), n_blocks=int(L))
    d = dataclasses.replace(d_cfg, depth=int(student_depth))
    costs = {"teacher_naive": lt.teacher_cost(f, "naive"), "teacher_cached": lt.teacher_cost(f, "cached"),
             "student": lt.student_cost(f, d)}
    return {p: {"ms": 1e3 * lt.predict_latency(model, c, batch), "layer_calls": c.layer_calls,
                "macs": c.macs(batch)} for p, c in costs.items()}


def reference_architecture(reference: Mapping) -> tuple[str, object, object]:
    """(dataset, FlowConfig, DistillConfig) a latency.json's sweeps were timed at: the dataset of
    its student profile (notebook 06's first timed one), at the file's scale; checked against the
    costs the file recorded, so a config changed since the run is caught here."""
    from romanflow_lite.config import DistillConfig, FlowConfig
    from romanflow_lite.sim.benchmarks import of_dataset
    from romanflow_lite.tools import latency as lt

    name = reference.get("student_profile", {}).get("dataset") or next(iter(reference["datasets"]))
    record, task = of_dataset(name)
    flow_cfg = FlowConfig.at(reference["scale"], chunk=record.chunk, action_dim=record.action_dim)
    d_cfg = record.config(DistillConfig, reference["scale"], task=task)
    ours = {"teacher_naive": lt.teacher_cost(flow_cfg, "naive"), "teacher_cached": lt.teacher_cost(flow_cfg, "cached"),
            "student": lt.student_cost(flow_cfg, d_cfg)}
    recorded = reference["datasets"][name].get("cost", {})
    for policy, cost in ours.items():
        if policy in recorded and dict(recorded[policy]) != vars(cost):
            raise ValueError(f"{name}: the reference recorded the {policy} cost {recorded[policy]}, this code's "
                             f"{reference['scale']} config gives {vars(cost)}: the sizes changed since the run")
    return name, flow_cfg, d_cfg


def reference_points(reference: Mapping, name: str, flow_cfg, d_cfg) -> list[dict]:
    """The latencies a latency.json measured at 1 thread for the modelled policies, each as
    {policy, H, L, batch, student_depth, ms, source}: the H and L sweeps (random weights, the
    points the model was fitted to) and the timed dataset's own rows (trained weights)."""
    H0, L0, depth = flow_cfg.chunk, flow_cfg.n_blocks, d_cfg.depth
    found = []
    for axis, values in reference.get("sweeps", {}).items():
        for x, rows in values.items():
            H, L = (int(x), L0) if axis == "H" else (H0, int(x))
            found += [(r, H, L, f"{axis} sweep, random weights") for r in rows]
    found += [(r, H0, L0, "trained weights") for r in reference["datasets"][name].get("rows", [])]
    return [{"policy": r["policy"], "H": H, "L": L, "batch": int(r["batch"]), "student_depth": depth,
             "ms": float(r["median_ms"]), "source": source}
            for r, H, L, source in found if r["policy"] in COST_POLICIES and r.get("threads", 1) == 1]


class CostModelExplorer(_PngWidget):
    """The fitted latency model as sliders: chunk length H, flow blocks L, batch and the
    student's layers per stage; predicted chunk latency of the teacher (naive and cached
    inverse) and the student, the speed-up, and the measured points where the setting matches.

    model: {fixed_s, per_layer_call_s, per_mac_s} (`tools.latency.fit_latency_model`); flow_cfg,
    d_cfg: the timed sizes; points: `reference_points`; paper: latency.json's "paper" entry (the
    paper's own speed-up, for the speed-up panel), or None. `from_reference(path)` builds it from
    a latency.json. `data` holds the numbers last drawn: the setting, `predicted`
    (`predicted_latency_ms`), speedup (cached teacher / student) and the measured points at it.
    """

    css_class = "rf-cost-model"
    H_RANGE, L_RANGE, DEPTH_RANGE = (1, 32), (1, 12), (1, 4)

    def __init__(self, model: Mapping[str, float], flow_cfg, d_cfg, points: Sequence[Mapping] = (),
                 paper: Mapping | None = None, title: str = ""):
        missing = {"fixed_s", "per_layer_call_s", "per_mac_s"} - set(model)
        if missing:
            raise ValueError(f"model lacks {sorted(missing)} (fit_latency_model's coefficients)")
        self.model = {k: float(model[k]) for k in ("fixed_s", "per_layer_call_s", "per_mac_s")}
        self.flow_cfg, self.d_cfg, self.paper, self.title = flow_cfg, d_cfg, paper, title
        self.points = [dict(p) for p in points]
        self.r2 = model.get("r2")
        style = {"description_width": "initial"}
        wide = ipywidgets.Layout(width="420px")
        self.H = ipywidgets.IntSlider(value=flow_cfg.chunk, min=self.H_RANGE[0], max=self.H_RANGE[1],
                                      description="H", continuous_update=False, layout=wide, style=style)
        self.L = ipywidgets.IntSlider(value=flow_cfg.n_blocks, min=self.L_RANGE[0], max=self.L_RANGE[1],
                                      description="blocks L", continuous_update=False, layout=wide, style=style)
        self.depth = ipywidgets.IntSlider(value=d_cfg.depth, min=self.DEPTH_RANGE[0], max=self.DEPTH_RANGE[1],
                                          description="student depth", continuous_update=False, layout=wide,
                                          style=style)
        batches = sorted(set(BATCHES) | {p["batch"] for p in self.points})
        self.batch = ipywidgets.Dropdown(options=batches, value=1, description="batch", style=style)
        self._build([ipywidgets.HBox([self.H, self.L]), ipywidgets.HBox([self.depth, self.batch])], (17, 4.4))
        self._watch(self.H, self.L, self.depth, self.batch)

    @classmethod
    def from_reference(cls, path: str | os.PathLike) -> "CostModelExplorer":
        """The explorer over the cost model a latency.json recorded (notebook 06 writes one; the
        committed reference keeps the lite run's), at the sizes its sweeps were timed at."""
        reference = json.loads(Path(path).read_text())
        name, flow_cfg, d_cfg = reference_architecture(reference)
        return cls(reference["latency_model"], flow_cfg, d_cfg, reference_points(reference, name, flow_cfg, d_cfg),
                   reference.get("paper"), title=f"{name} ({reference['scale']} run)")

    def setting(self) -> dict:
        return {"H": int(self.H.value), "L": int(self.L.value), "batch": int(self.batch.value),
                "student_depth": int(self.depth.value)}

    def measured(self, **setting) -> list[dict]:
        """The points measured at exactly this setting (H, L, batch, student_depth)."""
        return [p for p in self.points if all(p[k] == v for k, v in setting.items())]

    def _numbers(self) -> dict:
        s = self.setting()
        predicted = predicted_latency_ms(self.model, self.flow_cfg, self.d_cfg, **s)
        return {**s, "predicted": predicted,
                "speedup": predicted["teacher_cached"]["ms"] / predicted["student"]["ms"],
                "measured": self.measured(**s)}

    def _curve(self, axis: str, xs, s: dict) -> dict:
        out = {p: [] for p in COST_POLICIES}
        for x in xs:
            pred = predicted_latency_ms(self.model, self.flow_cfg, self.d_cfg, **{**s, axis: int(x)})
            for p in COST_POLICIES:
                out[p].append(pred[p]["ms"])
        return {p: np.array(v) for p, v in out.items()}

    def _panels(self, figure) -> None:
        figure.subplots(1, 3)

    def _draw(self, data: dict, axes) -> None:
        s = {k: data[k] for k in ("H", "L", "batch", "student_depth")}
        ax_h, ax_l, ax_s = axes
        colours = {"teacher_naive": "C3", "teacher_cached": "C0", "student": "C2"}
        for ax, axis, lo_hi, label in ((ax_h, "H", self.H_RANGE, "chunk length H"),
                                       (ax_l, "L", self.L_RANGE, "flow blocks L")):
            xs = np.arange(lo_hi[0], lo_hi[1] + 1)
            curve = self._curve(axis, xs, s)
            others = {k: v for k, v in s.items() if k != axis}
            for p in COST_POLICIES:
                ax.plot(xs, curve[p], color=colours[p], label=f"{COST_LABELS[p]}, predicted")
                ax.plot([s[axis]], [data["predicted"][p]["ms"]], "*", ms=11, color=colours[p])
                pts = [q for q in self.points if q["policy"] == p and all(q[k] == v for k, v in others.items())]
                if pts:
                    ax.plot([q[axis] for q in pts], [q["ms"] for q in pts], "o", mfc="none", color=colours[p],
                            label=f"{COST_LABELS[p]}, measured")
            ax.axvline(s[axis], color="0.5", lw=0.8)
            ax.set_yscale("log")
            fixed = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in others.items())
            ax.set(title=f"latency against {label}\n({fixed}; 1 thread)", xlabel=label,
                   ylabel="latency per chunk (ms, log scale)")
            ax.legend(fontsize="x-small")
        xs = np.arange(self.H_RANGE[0], self.H_RANGE[1] + 1)
        curve = self._curve("H", xs, s)
        ax_s.plot(xs, curve["teacher_cached"] / curve["student"], color="k", label="cached teacher / student, predicted")
        ax_s.plot([s["H"]], [data["speedup"]], "*", ms=11, color="k")
        others = {k: v for k, v in s.items() if k != "H"}
        by_h = {}
        for q in self.points:
            if all(q[k] == v for k, v in others.items()) and q["policy"] in ("teacher_cached", "student"):
                by_h.setdefault((q["H"], q["source"]), {})[q["policy"]] = q["ms"]
        ratios = [(h, v["teacher_cached"] / v["student"]) for (h, _), v in by_h.items() if len(v) == 2]
        if ratios:
            ax_s.plot(*zip(*ratios), "o", mfc="none", color="k", label="measured")
        if self.paper:
            ax_s.plot([self.paper["H"]], [self.paper["speedup"]], "D", color="tab:purple",
                      label=f"paper, {self.paper['benchmark']} (hardware {self.paper['hardware']})")
        ax_s.axhline(1, color="0.5", lw=0.8)
        ax_s.axvline(s["H"], color="0.5", lw=0.8)
        ax_s.set(title=f"speed-up of the student against H\n(L {s['L']}, batch {s['batch']}, "
                       f"student depth {s['student_depth']})",
                 xlabel="chunk length H", ylabel="cached-teacher latency / student latency (x)")
        ax_s.legend(fontsize="x-small")
        if self.title:
            self.figure.suptitle(f"cost model of {self.title}: t = a + b (layer calls) + c (multiply-adds)")

    def _status(self, data: dict) -> str:
        m = self.model
        fit = "" if self.r2 is None else f", R^2 {self.r2:.3f} on its sweep"
        head = (f"H = {data['H']}, L = {data['L']}, batch {data['batch']}, student depth {data['student_depth']}: "
                f"the student is predicted {data['speedup']:.2f}x faster than the cached teacher "
                f"(model: a = {1e3 * m['fixed_s']:.3f} ms, b = {1e6 * m['per_layer_call_s']:.1f} us per layer "
                f"call, c = {1e12 * m['per_mac_s']:.1f} ps per multiply-add{fit})")
        rows = []
        for p in COST_POLICIES:
            pred = data["predicted"][p]
            seen = [q for q in data["measured"] if q["policy"] == p]
            measured = "; ".join(f"{q['ms']:.2f} ({q['source']})" for q in seen) or "not measured"
            rows.append((COST_LABELS[p], pred["layer_calls"], f"{pred['macs'] / 1e6:.2f}", f"{pred['ms']:.2f}", measured))
        return head + _table("cost-model", ("policy", "sequential layer calls", "multiply-adds (M)",
                                            "predicted (ms)", "measured (ms)"), rows)
