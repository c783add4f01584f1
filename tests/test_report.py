"""The results report (tools/report/) on hand-built results: rows and their sources, tables,
paired claims, the paper's numbers, run against reference, the reference folder and the README."""
import json
import math
import re

import numpy as np
import pytest
from scipy import stats

import romanflow_lite  # noqa: F401
from romanflow_lite import series
from romanflow_lite.tools import report
from romanflow_lite.tools.report import findings
from romanflow_lite.base import results as res

Z = 1.959963984540054
MW_TASKS = {"reach": "Easy", "door-open": "Easy", "pick-place": "Hard"}


def counts(rates, n):
    """{task: counts} with round(rate * n) successes of n episodes."""
    return {t: {"successes": int(round(r * n)), "episodes": n} for t, r in rates.items()}


def mw(per_seed_rates, n=10):
    return {str(s): counts(dict(zip(MW_TASKS, r)), n) for s, r in per_seed_rates.items()}


IL = {0: (0.5, 0.3, 0.1), 1: (0.6, 0.3, 0.0), 2: (0.4, 0.2, 0.2)}
NFIQL = {0: (0.7, 0.4, 0.2), 1: (0.6, 0.5, 0.3), 2: (0.6, 0.3, 0.2)}
STUDENT = {0: (0.6, 0.4, 0.1), 1: (0.6, 0.4, 0.2), 2: (0.5, 0.3, 0.2)}
STUDENT_T = {0: (0.7, 0.3, 0.2), 1: (0.6, 0.5, 0.2), 2: (0.6, 0.2, 0.2)}  # sampled at T = 0.5


def mw_mean(rates):
    """Unweighted mean over groups, by hand: Easy = mean(reach, door-open), Hard = pick-place."""
    return ((rates[0] + rates[1]) / 2 + rates[2]) / 2


def rs(rates_by_seed, n=10):
    return {str(s): counts(r, n) for s, r in rates_by_seed.items()}


def hand_run(tmp_path, scale="lite"):
    """A run folder with all four stage files, as the notebooks write them."""
    robo = {0: {"Lift": 0.8, "PickPlaceCan": 0.3}, 1: {"Lift": 0.6, "PickPlaceCan": 0.5}}
    results = {
        "il": {"metaworld": {"RoMAN-Flow IL": mw({0: IL[0]}), "BC (Gaussian MLP)": mw({0: (0.2, 0.1, 0.0)})},
               "robosuite": {"RoMAN-Flow IL": rs({0: robo[0]})}},
        "nfiql": {"metaworld": {"RoMAN-Flow IL": mw(IL), "RoMAN-Flow NF-IQL": mw(NFIQL),
                                "IQL (Gaussian MLP)": mw({0: (0.3, 0.1, 0.0)}),
                                "filtered BC (Gaussian MLP)": mw({0: (0.5, 0.5, 0.5)})},
                  "robosuite": {"RoMAN-Flow IL": rs(robo), "RoMAN-Flow NF-IQL": rs(robo)}},
        "hubl": {"metaworld": {"RoMAN-Flow NF-IQL + HUBL, alpha 0.2": mw(NFIQL),
                               "RoMAN-Flow NF-IQL + HUBL, alpha 0.5": mw(IL),
                               "RoMAN-Flow IL": mw(IL),
                               "filtered BC (Gaussian MLP)": mw({0: (0.4, 0.4, 0.4), 1: (0.4, 0.4, 0.4)})}},
        "distill": {"metaworld": {"RoMAN-Flow NF-IQL": mw(NFIQL), "RoMAN-Flow One-Step": mw(STUDENT),
                                  "One-Step, T=0.5": mw(STUDENT_T)}},
    }
    folder = tmp_path / "run"
    for key, r in results.items():
        res.save_results(folder / "results" / f"{key}_results.json", r)
        summary = {"scale": scale, "benchmarks": {}}
        if key == "hubl":
            summary["main_alpha"] = {"metaworld": 0.2, "robosuite/lift": 0.15}
        (folder / "results" / f"{key}_summary.json").write_text(json.dumps(summary))
    timings = {"scale": scale, "torch_threads": 2, "cpu_count": 2, "versions": {"torch": "2.13.0+cpu"},
               "notebooks": {n: {"status": "ok", "ok": True, "wall_s": 60.0 * (i + 1), "peak_rss_mb": 1024.0}
                             for i, n in enumerate(["00_offline_data", "01_arnf_likelihood"])}}
    (folder / "timings.json").write_text(json.dumps(timings))
    return folder


# ----------------------------------------------------------------------------- the paper's numbers

def test_paper_tables_are_transcribed_consistently():
    # Table 1 prints its Average; it must be the mean of the four groups (to its rounding)
    for row, cols in report.PAPER_TABLE1.items():
        groups = [cols[g] for g in ("Easy", "Medium", "Hard", "Very Hard")]
        assert abs(np.mean(groups) - cols["Mean"]) <= 0.05 + 1e-9, row
    # Table 4 has no mean: ours is over the tasks asked for, under the canonical names
    rows = report.paper_rows("robosuite")
    assert rows["NF-IQL"]["NutAssemblySquare"] == (85.0, 3.0)
    assert rows["NF-IQL"]["Mean"][0] == pytest.approx((100 + 96 + 85) / 3)
    assert report.paper_rows("robosuite", ["lift", "can"])["IL"]["Mean"][0] == pytest.approx((100 + 97) / 2)
    # the claims' paper values, from the tables: +8.3 points; 78.5 / 81.1 ("approximately 97%")
    diff, ratio = series.CLAIMS[0], series.CLAIMS[3]
    assert report.paper_claim(diff, "metaworld")["Mean"] == pytest.approx(81.1 - 72.8)
    assert report.paper_claim(ratio, "metaworld")["Mean"] == pytest.approx(78.5 / 81.1)
    assert report.paper_claim(series.CLAIMS[1], "metaworld") == {}


# ----------------------------------------------------------------------------- rows and tables

def test_rows_come_from_the_file_that_evaluated_them_on_every_seed(tmp_path):
    run = report.load_run(hand_run(tmp_path))
    rows = {r["label"]: r for r in report.table_rows(run, "metaworld")}
    assert list(rows) == ["BC", "filtered BC", "Gaussian IQL", "IL", "NF-IQL", "NF-IQL + HUBL", "One-Step",
                          "One-Step, z = 0"]
    # the student's main row samples at the teacher's temperature; its z = 0 row is found under
    # the label it had when it was the main row
    assert (rows["One-Step"]["method"], rows["One-Step, z = 0"]["method"]) == ("One-Step, T=0.5", "RoMAN-Flow One-Step")
    # 03's NF-IQL has alpha 0 on MetaWorld: 04's no-HUBL row is that same run, not repeated
    assert (rows["IL"]["file"], rows["IL"]["summary"]["Mean"]["seeds"]) == ("nfiql", 3)    # beside NF-IQL, on its seeds
    # filtered BC acts with its mean: one run, though 04's file holds it at two seeds
    assert (rows["filtered BC"]["file"], rows["filtered BC"]["summary"]["Mean"]["seeds"]) == ("nfiql", 1)
    assert rows["filtered BC"]["runs"] == "1 run (deterministic)"
    hubl_only = report.load_run(hand_run(tmp_path / "h"))
    del hubl_only["results"]["nfiql"]["metaworld"]["filtered BC (Gaussian MLP)"]
    fbc = {r["label"]: r for r in report.table_rows(hubl_only, "metaworld")}["filtered BC"]
    assert (fbc["file"], fbc["summary"]["Mean"]["episodes"]) == ("hubl", 30)  # one of its two identical seeds
    assert rows["IL"]["runs"] == "1 training x 3 sampling" and rows["NF-IQL"]["runs"] == "3 training"
    assert rows["NF-IQL + HUBL"]["method"] == "RoMAN-Flow NF-IQL + HUBL, alpha 0.2"      # the main alpha
    assert rows["BC"]["file"] == "il"
    # the IL row's Mean, by hand: the mean over groups of the seed-pooled task rates
    pooled = [np.mean([IL[s][k] for s in IL]) for k in range(3)]
    assert rows["IL"]["summary"]["Mean"]["mean"] == pytest.approx(mw_mean(pooled))
    assert [a.split(" (")[0] for a in report.absent_rows(run, "metaworld")] == ["filtered AR-NF", "NF-IQL, no HUBL"]
    assert [a.split(" (")[0] for a in report.absent_rows(run, "robosuite")] == [
        "BC", "filtered BC", "filtered AR-NF", "Gaussian IQL", "NF-IQL, no HUBL", "NF-IQL + HUBL", "One-Step",
        "One-Step, z = 0"]


def test_success_tables_have_the_papers_shapes_and_rows(tmp_path):
    run = report.load_run(hand_run(tmp_path))
    t1 = report.success_table(run, "metaworld")
    header = t1.splitlines()[0]
    assert header == "| method | Easy | Hard | Mean | episodes | runs |"
    il = next(line for line in t1.splitlines() if line.startswith("| IL (ours)"))
    pooled = [np.mean([IL[s][k] for s in IL]) for k in range(3)]
    s_easy, n_easy = sum(round(10 * IL[s][k]) for s in IL for k in (0, 1)), 60
    lo, hi = res.wilson_interval(int(s_easy), n_easy)
    assert f"| {100 * (pooled[0] + pooled[1]) / 2:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] |" in il
    assert il.endswith("| 90 (10/task/seed) | 1 training x 3 sampling |")
    assert "| paper Table 1: RoMAN-Flow (NF-IQL) | 80.0 | 90.0 | 81.1 | 500 (10/task) | not stated |" in t1
    notes = report.table_notes(run, "metaworld")
    assert any("3 of 50 tasks (2 of 4 groups)" in n for n in notes)
    assert any(n.startswith("IL: 'RoMAN-Flow IL' from results/nfiql_results.json") for n in notes)
    # Table 4 shape: mean ± sd over seeds (two seeds here), then the pooled Wilson interval
    t4 = report.success_table(run, "robosuite")
    assert t4.splitlines()[0] == "| method | Lift | Can | Mean | episodes | runs |"
    nf = next(line for line in t4.splitlines() if line.startswith("| NF-IQL (ours)"))
    sd = np.std([0.8, 0.6], ddof=1)
    assert f"| 70.0 ± {100 * sd:.1f} [" in nf
    paper = next(line for line in t4.splitlines() if line.startswith("| paper Table 4: RoMAN-Flow (NF-IQL)"))
    assert "| 100 ± 0 | 96 ± 3 | 98.0 |" in paper      # the paper's Mean over the run's two tasks
    assert report.success_table(report.load_run(tmp_path / "empty"), "metaworld") == ""


def test_column_se_is_the_larger_of_binomial_and_seed_noise():
    groups = {"Easy": ["reach", "door-open"], "Hard": ["pick-place"]}
    per_seed = mw({0: (0.5, 0.5, 0.5), 1: (0.5, 0.5, 0.5)}, n=20)
    s = res.method_summary(per_seed, groups)
    ac = lambda k, n: (k + 2) / (n + 4) * (1 - (k + 2) / (n + 4)) / (n + 4)  # noqa: E731
    by_hand = math.sqrt(((ac(20, 40) + ac(20, 40)) / 4 + ac(20, 40)) / 4)
    assert report.column_se(per_seed, groups, "Mean", s["Mean"]["seed_std"]) == pytest.approx(by_hand)
    assert report.column_se(per_seed, groups, "Hard", 0.0) == pytest.approx(math.sqrt(ac(20, 40)))
    # a large spread over seeds dominates: std / sqrt(seeds)
    assert report.column_se(per_seed, groups, "Mean", 0.4) == pytest.approx(0.4 / math.sqrt(2))


# ----------------------------------------------------------------------------- claims

def t_interval(values):
    m, sd, k = np.mean(values), np.std(values, ddof=1), len(values)
    half = stats.t.ppf(0.975, k - 1) * sd / math.sqrt(k)
    return m, (m - half, m + half)


def test_claims_pair_rows_of_one_file_by_seed(tmp_path):
    run = report.load_run(hand_run(tmp_path))
    found = {c["label"]: c for c in report.claims(run, "metaworld")}
    assert set(found) == {"NF-IQL - IL", "NF-IQL + HUBL - IL", "One-Step - NF-IQL", "One-Step / NF-IQL",
                          "NF-IQL + HUBL - filtered BC", "One-Step (z = 0) / NF-IQL"}
    d = found["NF-IQL - IL"]["columns"]["Mean"]
    m, ci = t_interval([mw_mean(NFIQL[s]) - mw_mean(IL[s]) for s in range(3)])
    assert d["mean"] == pytest.approx(m) and d["ci"] == pytest.approx(ci)
    # the student's main row is the one sampled at the teacher's temperature (found by its
    # name's prefix, whatever T was)
    r = found["One-Step / NF-IQL"]["columns"]["Mean"]
    m, ci = t_interval([mw_mean(STUDENT_T[s]) / mw_mean(NFIQL[s]) for s in range(3)])
    assert r["mean"] == pytest.approx(m) and r["ci"] == pytest.approx(ci)
    assert found["One-Step / NF-IQL"]["a"] == "One-Step, T=0.5"
    # beyond the paper: HUBL's main alpha (0.2, here NFIQL's rates) against filtered BC, whose one
    # deterministic run meets every seed of HUBL's row, and the student at z = 0 (here under the
    # label results had when z = 0 was the main row)
    d = found["NF-IQL + HUBL - filtered BC"]["columns"]["Mean"]
    assert d["seeds"] == ["0", "1", "2"] and d["diffs"] == pytest.approx([mw_mean(NFIQL[s]) - 0.4 for s in range(3)])
    r = found["One-Step (z = 0) / NF-IQL"]["columns"]["Mean"]
    assert r["values"] == pytest.approx([mw_mean(STUDENT[s]) / mw_mean(NFIQL[s]) for s in range(3)])
    assert found["One-Step (z = 0) / NF-IQL"]["a"] == "RoMAN-Flow One-Step"
    (folder := tmp_path / "new").mkdir()
    renamed = report.load_run(hand_run(folder))
    rows = renamed["results"]["distill"]["metaworld"]
    rows["One-Step, z = 0"] = rows.pop("RoMAN-Flow One-Step")
    assert {c["label"]: c for c in report.claims(renamed, "metaworld")}["One-Step (z = 0) / NF-IQL"]["a"] == "One-Step, z = 0"
    assert found["NF-IQL - IL"]["paper"]["Mean"] == pytest.approx(8.3)
    table = report.claims_table(run, "metaworld")
    assert f"| {100 * found['NF-IQL - IL']['columns']['Hard']['mean']:+.1f} [" in table
    assert "| NF-IQL - IL (paper, Table 1) | -0.4 | +15.0 | +8.3 |" in table
    # robosuite has only IL and NF-IQL, identical: a difference of 0 over 2 seeds, no ratio claim
    (rc,) = report.claims(run, "robosuite")
    assert rc["label"] == "NF-IQL - IL" and rc["columns"]["Mean"]["mean"] == 0.0


def test_seed_ratio_skips_seeds_without_denominator_success():
    groups = {"Easy": ["reach", "door-open"], "Hard": ["pick-place"]}
    a = mw({0: (0.5, 0.5, 0.5), 1: (0.2, 0.2, 0.2)})
    b = mw({0: (1.0, 1.0, 1.0), 1: (0.0, 0.0, 0.0)})
    r = res.seed_ratio(a, b, groups)
    assert r["values"] == [pytest.approx(0.5)] and r["undefined_seeds"] == ["1"]
    assert math.isnan(r["ci"][0])                           # one defined seed: no interval
    with pytest.raises(ValueError, match="share no seed"):
        res.seed_ratio(a, mw({7: (0.1, 0.1, 0.1)}), groups)


# ----------------------------------------------------------------------------- run against reference

def test_compare_flags_only_differences_beyond_noise(tmp_path):
    ref = report.load_run(hand_run(tmp_path / "ref"))
    same = report.compare_runs(report.load_run(hand_run(tmp_path / "same")), ref)
    assert same["rows"] and not any(r["outside"] for r in same["rows"])
    assert all(r["difference"] == 0 for r in same["rows"])
    moved = hand_run(tmp_path / "moved")
    path = moved / "results" / "nfiql_results.json"
    r = json.loads(path.read_text())
    for per_task in r["metaworld"]["RoMAN-Flow NF-IQL"].values():
        per_task["pick-place"] = {"successes": 10, "episodes": 10}             # Hard: 0.23 -> 1.0
    path.write_text(json.dumps(r))
    cmp = report.compare_runs(report.load_run(moved), ref)
    flagged = {(x["row"], x["column"]) for x in cmp["rows"] if x["outside"]}
    assert flagged == {("NF-IQL", "Hard"), ("NF-IQL", "Mean")}
    hard = next(x for x in cmp["rows"] if (x["row"], x["column"]) == ("NF-IQL", "Hard"))
    assert hard["difference"] == pytest.approx(1.0 - np.mean([NFIQL[s][2] for s in range(3)]))
    table = report.comparison_table(cmp, only_flagged=True)
    assert table.count("**outside**") == 2
    other = report.compare_runs(report.load_run(hand_run(tmp_path / "full", scale="full")), ref)
    assert other["rows"] == [] and "scale full" in other["notes"][0]


def test_missing_stage_files_say_which_notebook_to_run(tmp_path):
    run = report.load_run(tmp_path)
    lines = report.missing_stages(run)
    assert any("results/nfiql_results.json" in line and "run notebook 03_nfiql first" in line for line in lines)
    assert any("results/latency.json" in line and "notebook 06" in line for line in lines)
    assert report.benchmarks_of(run) == [] and report.claims(run, "metaworld") == []
    assert "Missing:" in report.run_report(run)


# ----------------------------------------------------------------------------- the reference folder

def test_save_reference_copies_a_complete_run_with_provenance(tmp_path, monkeypatch):
    folder = hand_run(tmp_path)
    root = tmp_path / "reference"
    with pytest.raises(ValueError, match="not ok: 02_imitation_learning \\(never ran\\)"):
        report.save_reference(folder, root, notebooks=["00_offline_data", "02_imitation_learning"])
    (root / "lite" / "metaworld-robosuite").mkdir(parents=True)
    (root / "lite" / "metaworld-robosuite" / "stale.json").write_text("{}")   # an older reference's leftover
    target = report.save_reference(folder, root, notebooks=["00_offline_data", "01_arnf_likelihood"])
    assert target == root / "lite" / "metaworld-robosuite" and not (target / "stale.json").exists()
    prov = json.loads((target / "provenance.json").read_text())
    assert prov["scale"] == "lite" and prov["versions"] == {"torch": "2.13.0+cpu"}
    assert prov["benchmarks"] == ["metaworld", "robosuite"]
    assert set(prov["files"]) == {f"results/{k}_{kind}.json" for k in report.STAGE_FILES
                                  for kind in ("results", "summary")} | {"timings.json"}
    from romanflow_lite.base.files import sha256_file
    assert all(sha256_file(target / f) == h for f, h in prov["files"].items())
    assert report.reference_scales(root) == ["lite"]
    section = report.readme_section(root)
    assert section.startswith("### The `lite` reference run: MetaWorld")
    assert report.success_table(report.load_run(folder), "metaworld") in section
    assert "narrowed run" not in section and prov["run_options"] == {}
    # a run narrowed with pipeline --option says so in its provenance and in the README section
    (folder / "notebooks").mkdir(exist_ok=True)
    (folder / "notebooks" / "03_nfiql.done.json").write_text(json.dumps(
        {"scale": "lite", "options": {"benchmarks": ["metaworld"], "seeds": [0]}}))
    prov = json.loads((report.save_reference(folder, root, notebooks=[]) / "provenance.json").read_text())
    assert prov["run_options"] == {"03_nfiql": {"benchmarks": ["metaworld"], "seeds": [0]}}
    assert 'A narrowed run** (pipeline `--option` benchmarks=["metaworld"], seeds=[0])' in report.readme_section(root)
    # a run resumed with more seeds for some notebooks names which notebooks ran with what
    (folder / "notebooks" / "04_hubl.done.json").write_text(json.dumps(
        {"scale": "lite", "options": {"benchmarks": ["metaworld"], "seeds": [0, 1, 2]}}))
    (folder / "notebooks" / "05_distillation.done.json").write_text(json.dumps(
        {"scale": "lite", "options": {"benchmarks": ["metaworld"], "seeds": [0, 1, 2]}}))
    report.save_reference(folder, root, notebooks=[])
    assert ('`--option` notebooks 03: benchmarks=["metaworld"], seeds=[0]; '
            'notebooks 04, 05: benchmarks=["metaworld"], seeds=[0, 1, 2])') in report.readme_section(root)
    # smoke numbers are never a reference in the project's own folder
    smoke = hand_run(tmp_path / "s", scale="smoke")
    with pytest.raises(ValueError, match="smoke run only tests code paths"):
        report.save_reference(smoke, report.REFERENCE_ROOT, notebooks=[])


def only(folder, benchmark):
    """`folder`'s stage results with `benchmark`'s rows only (a run narrowed to one benchmark)."""
    for path in (folder / "results").glob("*_results.json"):
        r = {b: v for b, v in json.loads(path.read_text()).items() if b == benchmark}
        if r:
            path.write_text(json.dumps(r))
        else:
            path.unlink()
    return folder


def test_a_reference_of_two_runs_one_per_benchmark(tmp_path):
    root, nbs = tmp_path / "reference", ["00_offline_data"]
    mw_run = only(hand_run(tmp_path / "mw"), "metaworld")
    rs_run = only(hand_run(tmp_path / "rs"), "robosuite")
    report.save_reference(mw_run, root, notebooks=nbs)
    report.save_reference(rs_run, root, notebooks=nbs)
    parts = report.reference_parts("lite", root)
    assert [p.name for p in parts] == ["metaworld", "robosuite"]
    reference = report.load_reference("lite", root)
    assert [report.benchmarks_of(r) for r in reference] == [["metaworld"], ["robosuite"]]
    # the README section: one block per part, each with its own tables, files and costs
    section = report.readme_section(root)
    assert section.startswith("The `lite` reference is 2 runs, one per benchmark (`metaworld`, `robosuite`)")
    assert "### The `lite` reference run: MetaWorld" in section and "Files: `data/reference/lite/robosuite/`" in section
    assert report.success_table(report.load_run(rs_run), "robosuite") in section
    assert section.count("Cost per notebook") == 2
    # a run of both benchmarks is compared against both parts, cell by cell, as one comparison
    both = report.load_run(hand_run(tmp_path / "both"))
    cmp = report.compare_reference(both, reference)
    assert {r["benchmark"] for r in cmp["rows"]} == {"metaworld", "robosuite"} and cmp["notes"] == []
    assert not any(r["outside"] for r in cmp["rows"])
    separately = [report.compare_runs(both, r)["rows"] for r in reference]
    assert cmp["rows"] == separately[0] + separately[1]
    # against the MetaWorld part alone robosuite has no reference: a note, no "only in this run" rows
    alone = report.compare_reference(both, reference[:1])
    assert alone["notes"] == ["robosuite: not in the reference"]
    # a run of one benchmark against both parts: that benchmark's cells, one note for the other
    one = report.compare_reference(report.load_run(rs_run), reference)
    assert {r["benchmark"] for r in one["rows"]} == {"robosuite"} and one["rows"]
    assert one["notes"] == ["metaworld: in the reference, not in this run"]
    # a new run with both benchmarks replaces both parts; one with MetaWorld again replaces that part only
    report.save_reference(hand_run(tmp_path / "both2"), root, notebooks=nbs)
    assert [p.name for p in report.reference_parts("lite", root)] == ["metaworld-robosuite"]
    report.save_reference(mw_run, root, notebooks=nbs)
    assert [p.name for p in report.reference_parts("lite", root)] == ["metaworld"]
    empty = hand_run(tmp_path / "empty")
    for path in (empty / "results").glob("*_results.json"):
        path.unlink()
    with pytest.raises(ValueError, match="no stage results for any benchmark"):
        report.save_reference(empty, root, notebooks=nbs)


def test_empty_reference_gives_the_honest_section(tmp_path):
    text = report.readme_section(tmp_path)
    assert text == report.empty_section()
    assert text.startswith("No reference run committed yet: run the lite pipeline")
    assert "python -m romanflow_lite.tools.report reference --run-dir runs/lite" in text


def test_readme_results_section_is_what_the_committed_reference_gives():
    text = report.README.read_text()
    between = re.search(re.escape(report.BEGIN) + r"\n(.*?)" + re.escape(report.END), text, re.S)
    assert between, "README.md has no Results markers"
    assert between.group(1).rstrip() == report.readme_section().rstrip(), (
        "README's Results section is stale: run python -m romanflow_lite.tools.report readme")
    if not report.reference_scales():
        assert between.group(1).startswith("No reference run committed yet")
    assert report.main(["readme", "--check"]) == 0


def test_update_readme_rewrites_only_between_the_markers(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\nbefore\n{report.BEGIN}\nold numbers\n{report.END}\nafter\n")
    assert report.update_readme(readme, tmp_path, check=True)          # stale, but not written
    assert "old numbers" in readme.read_text()
    assert report.main(["readme", "--check", "--readme", str(readme), "--root", str(tmp_path)]) == 1
    assert report.update_readme(readme, tmp_path)
    assert readme.read_text() == (f"# x\n\nbefore\n{report.BEGIN}\n{report.empty_section().rstrip()}\n"
                                  f"{report.END}\nafter\n")
    assert not report.update_readme(readme, tmp_path)
    readme.write_text("no markers\n")
    with pytest.raises(ValueError, match="expected one"):
        report.update_readme(readme, tmp_path)


def test_latency_table_reads_notebook_06s_rows():
    row = lambda p, ms, B=1: {"policy": p, "threads": 1, "batch": B, "median_ms": ms,  # noqa: E731
                              "q1_ms": ms - 1, "q3_ms": ms + 1}
    latency = {"datasets": {"metaworld": {"rows": [row("teacher_naive", 40.0), row("teacher_cached", 20.0),
                                                   row("student", 4.0), row("bc", 1.0), row("student", 9.0, 64)]}},
               "paper": {"teacher_ms": 697, "student_ms": 81.5, "speedup": 8.55, "H": 16,
                         "benchmark": "LIBERO-Long", "hardware": "not stated"}}
    table = report.latency_table(latency)
    assert "| metaworld | 1 | 1 | 40.0 [39.0, 41.0] | 20.0 [19.0, 21.0] | 4.0 [3.0, 5.0] | 1.0 [0.0, 2.0] | 5.00x |" in table
    assert "| metaworld | 1 | 64 | – | – | 9.0 [8.0, 10.0] | – | – |" in table
    assert "697 ms -> 81.5 ms per chunk (8.55x)" in table
    assert report.latency_table(None) == "" and report.latency_table({"rows": []}) == ""


def test_notes_say_which_hubl_alpha_notebook_03_trained_with(tmp_path):
    folder = hand_run(tmp_path)
    path = folder / "results" / "nfiql_summary.json"
    summary = json.loads(path.read_text())
    summary["nfiql_config"] = {"metaworld": {"hubl_alpha": 0.0}, "robosuite/lift": {"hubl_alpha": 0.15}}
    path.write_text(json.dumps(summary))
    run = report.load_run(folder)
    assert any("HUBL alpha 0.15" in n for n in report.table_notes(run, "robosuite"))
    assert any("HUBL alpha 0 " in n for n in report.table_notes(run, "metaworld"))
    # alpha 0 in 03: 04's no-HUBL row is 03's run; a row at 03's own alpha likewise: shown once
    assert any(n.startswith("NF-IQL, no HUBL: the NF-IQL row's own training run") for n in report.table_notes(run, "metaworld"))
    assert "NF-IQL, no HUBL" not in " ".join(report.absent_rows(run, "metaworld"))
    run["results"]["hubl"]["robosuite"] = {"RoMAN-Flow NF-IQL + HUBL, alpha 0.15": {"0": {"Lift": {"successes": 1, "episodes": 2}}},
                                           "RoMAN-Flow NF-IQL (no HUBL)": {"0": {"Lift": {"successes": 2, "episodes": 2}}}}
    labels = [r["label"] for r in report.table_rows(run, "robosuite")]
    assert "NF-IQL, no HUBL" in labels and "NF-IQL + HUBL" not in labels


# ----------------------------------------------------------------------------- what the reference found

ROOT = report.README.parent


def flat(text: str) -> str:
    """Markdown or a notebook's comment lines as one line of words (no '#' or bold markers)."""
    return " ".join(" ".join(line.lstrip("# ") for line in text.replace("**", "").splitlines()).split())


def findings_md_section(title: str) -> str:
    text = (ROOT / "data" / "findings.md").read_text()
    start = text.index(f"### {title}\n")
    end = min(i for i in (text.find("\n### ", start + 4), text.find("\n## ", start), len(text)) if i > 0)
    return flat(text[start:end])


def test_paper_caveat_names_each_benchmarks_own_setting(tmp_path):
    mw, rs = report.paper_caveat("metaworld"), report.paper_caveat("robosuite")
    assert "1.45B" in mw and "0.56B" in mw and "0.95B" not in mw and "78.2M" not in mw
    assert "0.95B" in rs and "78.2M" in rs and "1.45B" not in rs and "84x84" in rs
    assert "GPU" not in mw + rs  # the paper does not say what it trained on
    run = report.load_run(hand_run(tmp_path))
    assert report.table_notes(run, "robosuite")[-1].endswith(rs)
    assert report.table_notes(run, "metaworld")[-1].endswith(mw)


def test_probes_are_what_data_findings_md_measured():
    probes = report.load_probes("lite")
    assert set(probes) == {"metaworld_weights", "robosuite_z_response"}
    parts = {report.part_name(report.benchmarks_of(r)): r for r in report.load_reference("lite")}
    for name, probe in probes.items():
        section = findings_md_section(probe["section"])
        assert f"Command. {probe['command']}" in section, name      # copied, not paraphrased
        assert f"Measured. {probe['measured']}" in section, name
        for part in probe["reference"]:                             # measured on the committed runs
            assert report.probe_of(parts[part], probes, name) is not None, (name, part)
    mw = findings_md_section(probes["metaworld_weights"]["section"])
    for r in probes["metaworld_weights"]["held_out"].values():
        assert f"{r['mean']:.3f} [{r['ci'][0]:.2f}, {r['ci'][1]:.2f}]" in mw, r
    assert "final ESS/n 0.37" in mw
    z = probes["robosuite_z_response"]
    zs = findings_md_section(z["section"])
    for dataset, slopes in z["slopes"].items():
        assert " ".join(f"{s:.2f}" for s in slopes) in zs, dataset
        spread = z["gripper_spread"][dataset]
        assert f"{' '.join(f'{s:.2f}' for s in slopes)} | {spread['teacher']:.2f} / {spread['student']:.2f} |" in zs
    can = z["can_training_placements"]
    n, student, teacher = can["episodes"], can["student_by_temperature"], can["teacher_by_temperature"]
    assert f"571,715 parameters) | {student['0.5']}/{n} |" in zs
    assert all(f"T {t}: {k}/{n}" in zs for t, k in student.items() if t != "0.5")
    assert f"the teacher (NF-IQL, notebook 03) | {teacher['0.5']}/{n} | z = 0: {teacher['0']}/{n} |" in zs


def set_summary(folder, key, **entries):
    path = folder / "results" / f"{key}_summary.json"
    summary = json.loads(path.read_text())
    summary.update(entries)
    path.write_text(json.dumps(summary))


def test_findings_follow_the_numbers(tmp_path):
    folder = hand_run(tmp_path)
    operators = {"clean": {"share": 0.1, "mass": 0.12, "mean_w": 1.2},
                 "sloppy": {"share": 0.9, "mass": 0.88, "mean_w": 0.98}}
    set_summary(folder, "nfiql", operators={"metaworld": operators},
                nfiql_config={"metaworld": {"beta": 0.5, "adv_norm": True, "hubl_alpha": 0.0}},
                train={"metaworld/s0": {"flow/ess": 0.81}, "metaworld/s1": {"flow/ess": 0.77}})
    run = report.load_run(folder)
    text = " ".join(report.stage_findings(run, "metaworld", "nfiql", {}))
    # filtered BC (0.5 on every task) is above every flow row of the hand-built run
    assert "reaches 50.0% [" in text and "above every flow policy" in text
    assert "clean operator's chunks are 10.0% of" in text and "receive 12.0% of the weight mass" in text
    assert "0.77-0.81 of the batch (2 training run(s))" in text and "hardly tell the operators apart" in text
    operators["clean"]["mass"] = 0.5
    set_summary(folder, "nfiql", operators={"metaworld": operators})
    results = json.loads((folder / "results" / "nfiql_results.json").read_text())
    results["metaworld"][series.FILTERED] = mw({0: (0.0, 0.1, 0.0)})
    (folder / "results" / "nfiql_results.json").write_text(json.dumps(results))
    run = report.load_run(folder)
    text = " ".join(report.stage_findings(run, "metaworld", "nfiql", {}))
    assert "below every flow policy" in text and "favour the clean operator (5.0 times its share)" in text
    assert "hardly" not in text
    # the distillation claims, with the paper's ratio beside ours
    distill = " ".join(report.stage_findings(run, "metaworld", "distill", {}))
    ratio = report.claims(run, "metaworld")
    at_t = next(c for c in ratio if c["label"] == "One-Step / NF-IQL")["columns"]["Mean"]
    z0 = next(c for c in ratio if c["label"] == "One-Step (z = 0) / NF-IQL")["columns"]["Mean"]
    assert f"keeps {at_t['mean']:.2f} [{at_t['ci'][0]:.2f}, {at_t['ci'][1]:.2f}] of NF-IQL's success sampled " \
           f"at the teacher's temperature (the paper: {78.5 / 81.1:.2f}), and {z0['mean']:.2f} [" in distill
    with pytest.raises(ValueError, match="choose one of"):
        report.stage_findings(run, "metaworld", "latency", {})


def test_a_probe_is_quoted_only_beside_the_run_it_was_measured_on(tmp_path):
    root = tmp_path / "reference"
    target = report.save_reference(hand_run(tmp_path), root, notebooks=["00_offline_data"])
    prov = json.loads((target / "provenance.json").read_text())
    probe = json.loads((ROOT / "data" / "reference" / "lite" / "findings.json").read_text())
    probe["probes"]["metaworld_weights"]["reference"] = {
        target.name: {"run_dir": prov["run_dir"], "copied": prov["copied"]}}
    (root / "lite" / "findings.json").write_text(json.dumps(probe))
    probes = report.load_probes("lite", root)
    run = report.load_run(target)
    text = " ".join(report.stage_findings(run, "metaworld", "nfiql", probes))
    assert "A probe on this reference's seed 0" in text and "76.0% [73, 79] (1000 held-out episodes)" in text
    section = report.readme_section(root)
    assert section.count("#### What the reference found, and why") == 1
    assert "**MetaWorld MT50.** *Offline RL (notebook 03).*" in section and "findings.json" in section
    # a refreshed reference (another copy date) drops the probe until it is measured again
    probe["probes"]["metaworld_weights"]["reference"][target.name]["copied"] = "1999-01-01"
    (root / "lite" / "findings.json").write_text(json.dumps(probe))
    text = " ".join(report.stage_findings(run, "metaworld", "nfiql", report.load_probes("lite", root)))
    assert "probe" not in text and "findings.json" not in report.readme_section(root)


def test_notebook_00_says_what_the_committed_reference_found():
    text = flat((ROOT / "notebooks" / "00_offline_data.py").read_text())
    probes = report.load_probes("lite")
    parts = {b: r for r in report.load_reference("lite") for b in report.benchmarks_of(r)}
    said = {b: " ".join(report.stage_findings(r, b, "nfiql", probes)) for b, r in parts.items()}
    fb = findings.claim(parts["metaworld"], "metaworld", "NF-IQL + HUBL - filtered BC")
    assert "On MetaWorld the success filter beat the critic" in text
    assert fb["ci"][1] < 0 and "above every flow policy" in said["metaworld"]
    assert "the critic's weights hardly tell the clean operator's chunks from the rest" in text
    assert "The weights hardly tell the operators apart" in said["metaworld"]
    assert "does as well as filtered BC, so the policy class is not what limits it" in text
    labels = probes["metaworld_weights"]["held_out"]["success_labels_from_scratch"]
    assert labels["mean"] >= findings.success(parts["metaworld"], "metaworld")["filtered BC"]["ci"][0]
    assert "the policy class is not what limits NF-IQL here" in said["metaworld"]
    assert "On robosuite the Gaussian MLPs fail, filtered BC included" in text
    assert "The Gaussian MLPs fail on these tasks" in said["robosuite"]


def test_readme_latency_prose_states_the_records_evaluation_batches():
    from romanflow_lite.config import EvalConfig
    from romanflow_lite.sim.benchmarks import METAWORLD, ROBOSUITE
    from romanflow_lite.tools import latency as lt

    text = report.README.read_text()
    section = flat(text[text.index("### Latency of the policies"):text.index("### Training speed")])

    def batch(record):
        cfg = record.config(EvalConfig, "lite")
        return lt.evaluation_batch(1 if record.per_task else len(record.tasks), cfg.episodes_per_task, cfg.max_envs)

    assert f"MetaWorld's is {batch(METAWORLD)} (one env per task)" in section
    assert f"robosuite's is {batch(ROBOSUITE)} (`EvalConfig.max_envs`, one task per network)" in section
    robosuite = next(r for r in report.load_reference("lite") if "robosuite" in report.benchmarks_of(r))
    timed = {d["eval_batch"] for d in robosuite["latency"]["datasets"].values()}
    assert timed == {50} and "so its notebook 06 timed batch 50" in section
    assert "(evaluation) |" in section and f"| | {batch(METAWORLD)} (evaluation) |" in section
    assert section.count("(evaluation) |") == 1  # the robosuite row's 20 is not its evaluation batch
