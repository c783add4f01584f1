"""What the committed reference found, and why: the README's "What the reference found, and
why" paragraphs and the sections of that name in notebooks 03, 04 and 05, written from the
reference's own stage files and from its probes.

The probes, `data/reference/<scale>/findings.json`, are measurements no stage file records
(ad-hoc runs on the reference's checkpoints and data), each with its `data/findings.md` section,
the command that section states and the reference parts it was measured on. A probe is quoted
only beside the part whose provenance (run folder, copy date) it names, so a refreshed reference
drops it until it is measured again. Every sentence is computed from those numbers: where they
change, the words change with them.

    probes = load_probes("lite")
    for run in load_reference("lite"):
        for b in benchmarks_of(run):
            print(findings_paragraph(run, b, probes))           # the README's paragraph
            print(findings_table(run, b, "nfiql"))              # notebook 03's rows
"""
from __future__ import annotations

import math
import os
from typing import Mapping

from ...base.files import read_json
from ...sim.benchmarks import benchmark as _benchmark
from .load import benchmarks_of
from .markdown import interval, md_table, pct
from .paired import claims
from .reference import REFERENCE_ROOT, load_reference, part_name, reference_dir
from .rows import nfiql_alpha, table_rows

PROBES_FILE = "findings.json"
STAGES = ("nfiql", "hubl", "distill")  # the stage files whose findings a notebook shows
# the report rows (series.ROWS labels) each stage's findings compare
STAGE_ROWS = {
    "nfiql": ("BC", "filtered BC", "filtered AR-NF", "Gaussian IQL", "IL", "NF-IQL"),
    "hubl": ("filtered BC", "IL", "NF-IQL", "NF-IQL, no HUBL", "NF-IQL + HUBL"),
    "distill": ("IL", "NF-IQL", "One-Step"),
}
# below this many times its share of the chunks, the clean operator's weight mass is called
# hardly separated from the rest (at 1 the weights ignore the operator altogether)
SEPARATION = 2.0
FAILING = 0.05  # a policy class whose success stays under this fails the benchmark


# ----------------------------------------------------------------------------- the numbers

def load_probes(scale: str = "lite", root: str | os.PathLike = REFERENCE_ROOT) -> dict:
    """{probe name: probe} of a scale's reference ({} when it has no findings.json)."""
    path = reference_dir(scale, root) / PROBES_FILE
    return read_json(path)["probes"] if path.exists() else {}


def probe_of(run: Mapping, probes: Mapping, name: str) -> dict | None:
    """Probe `name` if it was measured on this reference part (its provenance matches)."""
    probe = probes.get(name)
    if probe is None:
        return None
    want = probe["reference"].get(part_name(benchmarks_of(run)))
    have = run.get("provenance") or {}
    if want is None or any(have.get(k) != v for k, v in want.items()):
        return None
    return probe


def success(run: Mapping, benchmark: str) -> dict[str, dict]:
    """{row label: its Mean column (mean, ci, episodes, seeds) and what its seeds count}."""
    return {r["label"]: dict(r["summary"]["Mean"], runs=r.get("runs"), file=r["file"], method=r["method"])
            for r in table_rows(run, benchmark)}


def claim(run: Mapping, benchmark: str, label: str) -> dict | None:
    """The Mean column of claim `label` (series.CLAIMS), with the paper's value, or None."""
    for c in claims(run, benchmark):
        if c["label"] == label:
            return dict(c["columns"]["Mean"], paper=c["paper"].get("Mean"), file=c["file"])
    return None


def _of(mapping: Mapping, benchmark: str) -> dict:
    """The entries of a {"<dataset>[/...]": value} mapping that belong to `benchmark`."""
    return {k: v for k, v in mapping.items() if k.split("/")[0] == benchmark}


def weights(run: Mapping, benchmark: str) -> dict | None:
    """Notebook 03's weights on its sampled training windows: the clean operator's share of the
    chunks and of the weight mass, mean weights, beta, and the batch ESS/n at the end of each
    seed's training (None: the summary has no operators for this benchmark)."""
    summary = run["summaries"].get("nfiql", {})
    ops = _of(summary.get("operators", {}), benchmark)
    if not ops:
        return None
    dataset, per_op = next(iter(ops.items()))
    if "clean" not in per_op:
        return None
    cfg = summary.get("nfiql_config", {}).get(dataset, {})
    ess = [t["flow/ess"] for t in _of(summary.get("train", {}), benchmark).values() if "flow/ess" in t]
    others = [o["mean_w"] for op, o in per_op.items() if op != "clean"]
    return dict(dataset=dataset, beta=cfg.get("beta"), adv_norm=cfg.get("adv_norm"),
                operators=per_op, clean_share=per_op["clean"]["share"], clean_mass=per_op["clean"]["mass"],
                clean_w=per_op["clean"]["mean_w"], other_w=(min(others), max(others)) if others else None,
                ess=(min(ess), max(ess)) if ess else None, seeds=len(ess),
                checks=summary.get("weight_checks", {}))


def _mean_quality(per_seed: list[Mapping]) -> dict:
    keys = ("rank_corr_q_return", "adv_std", "ess_fraction")
    return {k: float(sum(q[k] for q in per_seed) / len(per_seed)) for k in keys} | {"seeds": len(per_seed)}


def critic(run: Mapping, benchmark: str) -> dict[str, dict[float, dict]]:
    """Notebook 04's critic quality on validation windows, mean over seeds, per dataset and
    alpha: rank correlation of Q-bar with the return (rho), std(A) and ESS/n."""
    out: dict[str, dict[float, list]] = {}
    for key, q in _of(run["summaries"].get("hubl", {}).get("critic_quality", {}), benchmark).items():
        dataset, alpha, _seed = key.rsplit("/", 2)  # "robosuite/lift/a0.15/s0"
        out.setdefault(dataset, {}).setdefault(float(alpha[1:]), []).append(q["val"])
    return {d: {a: _mean_quality(qs) for a, qs in sorted(per.items())} for d, per in sorted(out.items())}


def z_response(run: Mapping, benchmark: str, probes: Mapping) -> dict | None:
    """How much of the teacher's response to z the student keeps, per dataset and action
    dimension: notebook 05's record where its summary has one, else the probe's.
    {"slopes": {dataset: [...]}, "source": where it comes from, "probe": the probe or None}."""
    recorded = _of(run["summaries"].get("distill", {}).get("z_response") or {}, benchmark)
    if recorded:
        return dict(slopes={k.rsplit("/", 1)[0]: v["slope"] for k, v in recorded.items()},
                    source="results/distill_summary.json", probe=None)
    probe = probe_of(run, probes, "robosuite_z_response")
    if probe is None:
        return None
    slopes = _of(probe["slopes"], benchmark)
    if not slopes:
        return None
    return dict(slopes=slopes, source=f'a probe (data/findings.md, "{probe["section"]}")', probe=probe)


# ----------------------------------------------------------------------------- the words

def _rate(s: Mapping) -> str:
    runs = f", {s['runs']}" if s.get("runs") else ""
    return f"{pct(s['mean'])}% {interval(s['ci'])} ({s['episodes']} episodes{runs})"


def _diff(d: Mapping) -> str:
    """A paired difference with its interval over seeds and what that interval says."""
    if len(d["seeds"]) < 2:
        return f"{100 * d['mean']:+.1f} points on one seed (no interval)"
    lo, hi = d["ci"]
    verdict = "the interval excludes 0" if lo > 0 or hi < 0 else "not distinguishable from 0"
    return f"{100 * d['mean']:+.1f} points {interval(d['ci'], signed=True)} over {len(d['seeds'])} seeds ({verdict})"


def _ratio(d: Mapping) -> str:
    if not d.get("values"):
        return "undefined (the teacher has no success)"
    lo, hi = d["ci"]
    ci = f" [{lo:.2f}, {hi:.2f}]" if math.isfinite(lo) and math.isfinite(hi) else " (one seed: no interval)"
    return f"{d['mean']:.2f}{ci}"


def _span(lo: float, hi: float, digits: int = 2) -> str:
    a, b = f"{lo:.{digits}f}", f"{hi:.{digits}f}"
    return a if a == b else f"{a}-{b}"


def _probe_rate(r: Mapping) -> str:
    lo, hi = r["ci"]  # transcribed to two digits: print no more
    return f"{pct(r['mean'])}% [{100 * lo:.0f}, {100 * hi:.0f}] ({r['episodes']} held-out episodes)"


def _filter_sentence(s: Mapping) -> str | None:
    if "filtered BC" not in s:
        return None
    flows = {k: s[k]["mean"] for k in ("IL", "NF-IQL", "NF-IQL, no HUBL", "NF-IQL + HUBL") if k in s}
    if not flows:
        return None
    fb = s["filtered BC"]["mean"]
    where = ("above every flow policy" if fb > max(flows.values()) else
             "below every flow policy" if fb < min(flows.values()) else "between the flow policies")
    return (f"Filtered BC, a Gaussian MLP that clones only the successful episodes, reaches "
            f"{_rate(s['filtered BC'])}: {where}.")


def _gaussians_fail(s: Mapping) -> str | None:
    """Where every Gaussian MLP fails, filtered BC measures the policy class, not the critic."""
    gauss = {k: s[k] for k in ("BC", "Gaussian IQL", "filtered BC") if k in s}
    flows = [s[k]["mean"] for k in ("IL", "NF-IQL") if k in s]
    if "BC" not in gauss or "filtered BC" not in gauss or not flows:
        return None
    if gauss["BC"]["mean"] >= FAILING or gauss["filtered BC"]["mean"] >= min(flows):
        return None
    named = ", ".join(f"{k} {pct(v['mean'])}%" for k, v in gauss.items())
    return (f"The Gaussian MLPs fail on these tasks ({named}), so here filtered BC measures the Gaussian "
            "policy class, not what a success label is worth against the critic.")


def _weights_sentence(w: Mapping) -> str:
    ratio = w["clean_mass"] / w["clean_share"] if w["clean_share"] > 0 else math.nan
    scale = "on A/std(A)" if w["adv_norm"] else "on the raw advantage"
    where = "" if w["dataset"] == w["dataset"].split("/")[0] else f" ({w['dataset']})"
    ess = (f", and the effective sample size at the end of training is {_span(*w['ess'])} of the batch "
           f"({w['seeds']} training run(s))" if w["ess"] else "")
    others = f" against {_span(*w['other_w'])} for the other operators" if w["other_w"] else ""
    text = (f"At beta {w['beta']:g} {scale}, the clean operator's chunks are {pct(w['clean_share'])}% of "
            f"notebook 03's sampled training windows{where} and receive {pct(w['clean_mass'])}% of the weight "
            f"mass (mean weight {w['clean_w']:.2f}{others}){ess}.")
    if ratio < SEPARATION:
        text += (" The weights hardly tell the operators apart, so NF-IQL's loss stays close to IL's plain "
                 "likelihood of all the data.")
    else:
        text += f" The weights favour the clean operator ({ratio:.1f} times its share)."
    if w["checks"].get("successful above failed episodes") is False:
        text += " Chunks of successful episodes do not get more weight than those of failed ones."
    return text


def _label_probe_sentence(probe: Mapping) -> str | None:
    runs = probe["held_out"]
    good, bad = runs.get("success_labels_from_scratch"), runs.get("critic_weights_from_scratch")
    if good is None or bad is None:
        return None
    verdict = ("the policy class is not what limits NF-IQL here; the critic's weights are"
               if good["mean"] > bad["mean"] else "the success label does not beat the critic's weights")
    return (f"A probe on this reference's seed 0 (data/findings.md, \"{probe['section']}\") trained the AR-NF "
            f"from scratch for IL's budget on the success labels filtered BC uses: {_probe_rate(good)}; "
            f"the same schedule on the critic's weights: {_probe_rate(bad)}. So {verdict}.")


def _nfiql_sentences(run: Mapping, benchmark: str, probes: Mapping) -> list[str]:
    s, out = success(run, benchmark), []
    d = claim(run, benchmark, "NF-IQL - IL")
    if "NF-IQL" in s and "IL" in s:
        out.append(f"NF-IQL reaches {_rate(s['NF-IQL'])} against IL's {_rate(s['IL'])}"
                   + (f"; NF-IQL - IL {_diff(d)}." if d else "."))
    out += [t for t in (_filter_sentence(s), _gaussians_fail(s)) if t]
    w = weights(run, benchmark)
    if w is not None:
        out.append(_weights_sentence(w))
    probe = probe_of(run, probes, "metaworld_weights") if _benchmark(benchmark).groups is not None else None
    if probe is not None:
        text = _label_probe_sentence(probe)
        if text:
            out.append(text)
    return out


def _critic_sentence(run: Mapping, benchmark: str, alpha: float) -> str | None:
    q = critic(run, benchmark)
    if not q or any(0.0 not in per or alpha not in per for per in q.values()):
        return None
    rho = "; ".join(f"{d} {per[0.0]['rank_corr_q_return']:.2f} -> {per[alpha]['rank_corr_q_return']:.2f}"
                    for d, per in q.items())
    std = "; ".join(f"{d} {per[0.0]['adv_std']:.3f} -> {per[alpha]['adv_std']:.3f}" for d, per in q.items())
    ess = "; ".join(f"{d} {per[0.0]['ess_fraction']:.2f} -> {per[alpha]['ess_fraction']:.2f}"
                    for d, per in q.items())
    text = (f"On validation windows (mean over seeds; no HUBL -> alpha {alpha:g}) the critic's ranking, the "
            f"Spearman correlation of Q-bar with the Monte Carlo return, goes {rho}; std(A) {std}; "
            f"ESS/n {ess}.")
    configs = _of(run["summaries"].get("hubl", {}).get("nfiql_config", {}), benchmark)
    if configs and all(c.get("adv_norm") for c in configs.values()):
        text += (" The weights are computed on A/std(A), so wider advantages do not by themselves make them "
                 "sharper: what HUBL can change is which chunks rank high.")
    return text


def _hubl_rows(run: Mapping, benchmark: str, s: Mapping, alpha: float) -> tuple[str | None, str | None]:
    """The rows with HUBL at `alpha` and without it: notebook 04's, or notebook 03's NF-IQL where
    that run is the same policy (the report shows it once)."""
    own = nfiql_alpha(run, benchmark)
    with_ = "NF-IQL + HUBL" if "NF-IQL + HUBL" in s else "NF-IQL" if own == alpha and "NF-IQL" in s else None
    without = "NF-IQL, no HUBL" if "NF-IQL, no HUBL" in s else "NF-IQL" if own == 0 and "NF-IQL" in s else None
    return with_, without


def _hubl_sentences(run: Mapping, benchmark: str, probes: Mapping) -> list[str]:
    answer = run["summaries"].get("hubl", {}).get("answer", {}).get("success", {}).get(benchmark, {})
    if "alpha" not in answer:
        return []
    s, alpha, out = success(run, benchmark), float(answer["alpha"]), []
    with_, without = _hubl_rows(run, benchmark, s, alpha)
    if with_ and without:
        out.append(f"With HUBL at alpha {alpha:g} (notebook 04's main strength) NF-IQL reaches {_rate(s[with_])}, "
                   f"without it {_rate(s[without])}.")
    d = answer.get("success_vs_no_hubl")
    if d:
        out.append(f"HUBL - no HUBL, paired by seed: {_diff(d)}.")
    fb = claim(run, benchmark, "NF-IQL + HUBL - filtered BC")
    if fb:
        out.append(f"NF-IQL + HUBL - filtered BC: {_diff(fb)}.")
    critic_text = _critic_sentence(run, benchmark, alpha)
    if critic_text:
        out.append(critic_text)
    return out


def _z_sentence(z: Mapping, benchmark: str) -> str:
    dims = (z["probe"] or {}).get("action_dims", {}).get(benchmark)
    parts = []
    for dataset, slopes in z["slopes"].items():
        low = min(range(len(slopes)), key=lambda i: slopes[i])
        weakest = f", least on {dims[low]}" if dims and len(dims) == len(slopes) else ""
        parts.append(f"{dataset} {_span(min(slopes), max(slopes))}{weakest}")
    return ("How much of the teacher's response to z the student keeps, per action dimension (slope 1: it moves "
            f"with z as the teacher does; 0: it ignores z), from {z['source']}: " + "; ".join(parts) + ".")


def _temperature_sentence(probe: Mapping) -> str | None:
    can = probe.get("can_training_placements")
    if not can:
        return None
    t, n = probe["temperature"], can["episodes"]
    student, teacher = can["student_by_temperature"], can["teacher_by_temperature"]
    best = max(student, key=student.get)
    out = (f"On Can (training-range placements, {n} episodes) the teacher itself fails at z = 0 "
           f"({teacher.get('0')}/{n}, against {teacher.get(f'{t:g}')}/{n} at T {t:g}), so a student that keeps "
           f"little of the response acts like its teacher at a lower temperature")
    if float(best) > t and student[best] > student[f"{t:g}"]:
        out += (f": sampled at T {best} instead of {t:g}, notebook 05's Can student goes from "
                f"{student[f'{t:g}']}/{n} to {student[best]}/{n}")
    return out + "."


def _distill_sentences(run: Mapping, benchmark: str, probes: Mapping) -> list[str]:
    out = []
    at_t = claim(run, benchmark, "One-Step / NF-IQL")
    z0 = claim(run, benchmark, "One-Step (z = 0) / NF-IQL")
    if at_t:
        paper = f" (the paper: {at_t['paper']:.2f})" if at_t.get("paper") is not None else ""
        text = (f"The one-step student keeps {_ratio(at_t)} of NF-IQL's success sampled at the teacher's "
                f"temperature{paper}")
        out.append(text + (f", and {_ratio(z0)} at z = 0." if z0 else "."))
    z = z_response(run, benchmark, probes)
    if z is not None:
        out.append(_z_sentence(z, benchmark))
        if z["probe"] is not None and _benchmark(benchmark).groups is None:
            text = _temperature_sentence(z["probe"])
            if text:
                out.append(text)
    return out


SENTENCES = {"nfiql": _nfiql_sentences, "hubl": _hubl_sentences, "distill": _distill_sentences}


def stage_findings(run: Mapping, benchmark: str, stage: str, probes: Mapping) -> list[str]:
    """The sentences of one stage's findings on `benchmark` ([]: the run has nothing for it)."""
    if stage not in SENTENCES:
        raise ValueError(f"stage_findings: stage {stage!r}; choose one of {', '.join(SENTENCES)}")
    return SENTENCES[stage](run, benchmark, probes)


def findings_paragraph(run: Mapping, benchmark: str, probes: Mapping) -> str:
    """One paragraph: what the run found on `benchmark` and why, stage by stage ('' if nothing)."""
    named = {"nfiql": "Offline RL (notebook 03)", "hubl": "HUBL (notebook 04)",
             "distill": "One-step distillation (notebook 05)"}
    parts = [f"*{named[stage]}.* " + " ".join(found) for stage in STAGES
             for found in [stage_findings(run, benchmark, stage, probes)] if found]
    return f"**{_benchmark(benchmark).title}.** " + " ".join(parts) if parts else ""


def findings_section(run: Mapping, probes: Mapping, heading: str = "####") -> str:
    """The README's part of one reference run: a findings paragraph per benchmark."""
    paragraphs = [p for b in benchmarks_of(run) for p in [findings_paragraph(run, b, probes)] if p]
    if not paragraphs:
        return ""
    used = sorted({p["section"] for name in probes for p in [probe_of(run, probes, name)] if p})
    scale = (run.get("provenance") or {}).get("scale", "<scale>")
    source = ("Written by the report code from this run's files" + (
        f" and from the probes measured on it (`data/reference/{scale}/{PROBES_FILE}`; data/findings.md, "
        + ", ".join(f'"{u}"' for u in used) + ")" if used else "") + ".")
    return f"{heading} What the reference found, and why\n\n{source}\n\n" + "\n\n".join(paragraphs) + "\n\n"


def findings_table(run: Mapping, benchmark: str, stage: str) -> str:
    """Markdown: the rows a stage's findings compare, on the Mean column ('' if none)."""
    s = success(run, benchmark)
    lines = [[label, f"{pct(s[label]['mean'])} {interval(s[label]['ci'])}", str(s[label]["episodes"]),
              s[label].get("runs") or str(s[label]["seeds"]), f"results/{s[label]['file']}_results.json"]
             for label in STAGE_ROWS[stage] if label in s]
    return md_table(["row", "success % [95%]", "episodes", "runs", "from"], lines) if lines else ""


def findings_bars(ax, run: Mapping, benchmark: str, stage: str) -> None:
    """The rows of `findings_table` as bars of their Mean success with the 95% intervals."""
    s = success(run, benchmark)
    labels = [label for label in STAGE_ROWS[stage] if label in s]
    mean = [100 * s[label]["mean"] for label in labels]
    err = [[100 * (s[label]["mean"] - s[label]["ci"][0]) for label in labels],
           [100 * (s[label]["ci"][1] - s[label]["mean"]) for label in labels]]
    ax.bar(range(len(labels)), mean, yerr=err, capsize=3, color="tab:blue")
    ax.set_xticks(range(len(labels)), [f"{label}\n({s[label]['episodes']} ep.)" for label in labels], fontsize=8)
    ax.set(title=f"{_benchmark(benchmark).title}: the reference's success (mean over columns, 95%)",
           xlabel="row of the report", ylabel="success (%)", ylim=(0, 100))


# ----------------------------------------------------------------------------- in a notebook

def show_stage_findings(stage: str, scale: str = "lite", probe: str | None = None) -> tuple[list, dict]:
    """Notebook `stage`'s "What the reference found" part: for each benchmark of the committed
    reference at `scale`, its table and the sentences `stage_findings` writes, displayed, and the
    command behind the probe `probe` (or behind any probe whose numbers were quoted). Returns
    ([(reference run, benchmark)] shown, the probes)."""
    from IPython.display import Markdown, display  # a notebook's call: the CLI needs no IPython

    probes = load_probes(scale)
    shown = [(ref, b) for ref in load_reference(scale) for b in benchmarks_of(ref) if success(ref, b)]
    if not shown:
        print(f"no {scale} reference committed ({REFERENCE_ROOT.name}/{scale}/): nothing to show")
    told = set()
    for ref, b in shown:
        display(Markdown(f"**{b}**\n\n" + findings_table(ref, b, stage) + "\n"
                         + " ".join(stage_findings(ref, b, stage, probes))))
        quoted = probe_of(ref, probes, probe) if probe else (z_response(ref, b, probes) or {}).get("probe")
        if quoted is not None and quoted["section"] not in told:
            told.add(quoted["section"])
            print(f"probe \"{quoted['section']}\" (data/findings.md): {quoted['command']} "
                  f"Measured {quoted['measured']}")
    return shown, probes


def stage_findings_figure(shown: list, stage: str, panel):
    """One row per (reference, benchmark) shown: the stage's success bars on the left and
    `panel(ax, reference, benchmark)` on the right (which may turn its axes off)."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(shown), 2, figsize=(14, 3.9 * len(shown)), squeeze=False)
    for (ref, b), (ax_s, ax_right) in zip(shown, axes):
        findings_bars(ax_s, ref, b, stage)
        panel(ax_right, ref, b)
    fig.tight_layout()
    return fig
