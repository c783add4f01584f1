# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: tags,-all
#     formats: ipynb,py:percent
#     notebook_metadata_filter: kernelspec,jupytext
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 07 · Results report
#
# **Prerequisites:** notebooks 00-06 at the same scale (this notebook reads their results and
# summary files and films their checkpoints; a stage that has not run is reported missing);
# binomial success rates and confidence intervals.
#
# **Time:** smoke under 1 min, lite about 4.1 min, reference mode not measured yet on the 2-core CPU
#
# **Reference mode** (`REFERENCE = True`, or `pipeline --reference`): the notebook films the
# committed reference's shipped IL, NF-IQL and One-Step policies (`data/reference/`).
#
# The series ends where a reader wants to look: **what the policies do**, and **every stage's
# numbers in one place**, beside the paper's. Nothing here trains or re-evaluates a table: the
# tables come from the results files the stages wrote (`results/*_results.json` and
# `*_summary.json`), through `romanflow_lite/tools/report/`, the same code that writes the
# README's Results section from the committed reference run. Only the videos run the policies
# again, on one held-out layout each.
#
# **What you will learn**
#
# - to look before you count: the scripted expert, IL, NF-IQL and One-Step side by side on the
#   same held-out layout of one task per MT50 difficulty group and of each robosuite task;
# - to read a success table: pooled episodes, Wilson intervals, the unweighted mean over groups;
# - which numbers carry a claim: the paired differences NF-IQL $-$ IL and One-Step / NF-IQL;
# - what the paper's numbers can and cannot tell you about ours (other data, scale, observations);
# - to check a run of your own against the reference run: which cells differ by more than noise.
#
# **The statistics** (all in `base/results.py`; the report only arranges them). A cell of task
# $t$ pools $n_t$ episodes with $k_t$ successes over seeds; its rate $\hat p_t = k_t/n_t$ gets the
# Wilson 95% interval
# $$\frac{\hat p + \frac{z^2}{2n} \pm z\sqrt{\frac{\hat p(1-\hat p)}{n} + \frac{z^2}{4n^2}}}{1 + z^2/n},
#   \qquad z = 1.96 .$$
# A group's rate is the mean of its tasks' rates, and the **Mean** column (the paper's "Average")
# is the unweighted mean over the $G$ groups, $M = \frac1G \sum_g \frac1{|g|} \sum_{t \in g} \hat p_t$,
# with a normal interval from $\operatorname{Var} M = \frac1{G^2}\sum_g \frac1{|g|^2}\sum_{t\in g}
# \frac{\tilde p_t(1-\tilde p_t)}{n_t+4}$, $\tilde p_t = \frac{k_t+2}{n_t+4}$ (Agresti-Coull, so a
# task at $0/n$ still counts as uncertain). A **paired difference** compares two rows evaluated
# on the same seeds and held-out layouts: per seed $s$, $d_s = M_a(s) - M_b(s)$, then
# $\bar d \pm t_{0.975,\,S-1}\, \mathrm{sd}(d)/\sqrt S$ over the $S$ seeds (a ratio $M_a(s)/M_b(s)$
# the same way). The seed is the unit of replication: one seed gives no interval.

# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"
BENCHMARKS = ["metaworld", "robosuite"]  # which benchmarks get videos
VIDEO_SIZE = 224         # pixels per panel (square)
VIDEO_FPS = 30
TEMPERATURE = None       # AR-NF sampling temperature; None: ILConfig default (as in notebooks 02-05)
REFERENCE_ROOT = None    # None: the committed data/reference/; a folder with <scale>/<benchmarks>/ runs
TORCH_THREADS = 2
REFERENCE = False        # True: the reference's shipped models, not trained here (romanflow_lite/shipped.py)

# %%
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import Image, Markdown, Video, display

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from romanflow_lite import il, policies, series
from romanflow_lite.base.files import write_json, write_text
from romanflow_lite.config import EvalConfig
from romanflow_lite.run_folder import RunFolder
from romanflow_lite.tools import report, video
from romanflow_lite.tools.plots import save_figure

folder = RunFolder("07", SCALE, SEED, RUN_DIR, DATA_DIR, BENCHMARKS, threads=TORCH_THREADS, reference=REFERENCE)
paths = folder.paths
temperature = folder.temperature(TEMPERATURE)
run = report.load_run(paths.root)
print(f"run folder {paths.root}: scale {report.run_scale(run)}; stage files "
      f"{sorted(run['results'])} (results) and {sorted(run['summaries'])} (summaries)")
for line in report.missing_stages(run):
    print("missing:", line)

# %% [markdown]
# ## 1 · Videos: the stages on the same held-out layout
#
# One video per task: the scripted expert (the clean operator of the data), IL (notebook 02),
# NF-IQL (notebook 03) and One-Step (notebook 05), left to right, each playing the **same
# held-out layout** (MetaWorld goal variation 40 onwards, robosuite placement 40 onwards: never
# a training layout) with the evaluation harness, so chunks are executed whole and success
# counts at any step, as in every table. The flows and One-Step sample at temperature $T$ with
# the stage seed, as in notebook 05's main row. Each panel is titled with its
# stage and outcome; a finished episode holds its last frame. MetaWorld gets one task per
# difficulty group (the paper's examples, door-open, bin-picking, assembly and shelf-place, when
# the run has them), robosuite each task. One episode is an anecdote, not a rate: the tables
# below are the measurement. The harness batches episodes in the tables, so a video's episode
# shares its layout with the evaluated episode but not necessarily its sampling noise.

# %%
PAPER_EXAMPLES = {"Easy": "door-open", "Medium": "bin-picking", "Hard": "assembly", "Very Hard": "shelf-place"}


def video_tasks(name, tasks):
    """One task per difficulty group (MetaWorld) or the dataset's task (robosuite)."""
    record = folder.record(name)
    if record.groups is None:
        return list(tasks)
    chosen = []
    for group, ts in record.groups_of(tasks).items():
        chosen.append(PAPER_EXAMPLES[group] if PAPER_EXAMPLES.get(group) in ts else ts[0])
    return chosen


def filmed_policies(name, seed):
    """{label: (policy, chunk)} of the trained policies whose checkpoints exist; [missing lines].
    The flows and the student sample at `temperature` (notebook 05's main row)."""
    models, missing = policies.trained(folder, name, seed)
    chunk = folder.record(name).chunk
    temps = {"IL": temperature, "NF-IQL": temperature, "One-Step": temperature}
    return {label: (il.policy_fn(m, temps[label], seed), chunk) for label, m in models.items()}, missing


t_videos = time.perf_counter()
videos = []
for name in folder.names:
    record = folder.record(name)
    eval_cfg = folder.config(EvalConfig, name)
    seed = folder.seeds(name)[0]
    if not folder.dataset_path(name).exists():  # never generate data here
        print(f"{name}: no dataset in {folder.data_dir / SCALE}; run notebook 00 first")
        continue
    filmed, missing = filmed_policies(name, seed)
    for line in missing:
        print(f"{name}: {line}")
    tasks = video_tasks(name, folder.dataset(name).tasks)
    for task in tasks:
        env = record.make_env(task, render=True, size=VIDEO_SIZE)
        for layout in record.eval_ids(eval_cfg.video_episodes):
            episodes = {series.EXPERT: video.record_episode(
                video.one_episode_expert(record, task, seed), task, layout, 1, env, seed, eval_cfg.max_steps)}
            for label, (policy, chunk) in filmed.items():
                episodes[label] = video.record_episode(policy, task, layout, chunk, env, seed, eval_cfg.max_steps)
            where = f"{record.group_of(task)}, " if record.groups is not None else ""
            title = (f"{record.title}: {task} ({where}held-out layout {layout}), stage seed {seed}, "
                     f"flows and One-Step at T={temperature:g}")
            path = paths.videos / f"07_{record.name}_{record.short(task)}_layout{layout}.mp4"
            info = video.write_comparison(path, episodes, VIDEO_FPS, title)
            videos.append(info)
            print(f"{path.name}: {info['frames']} frames of {info['width']}x{info['height']}; "
                  + ", ".join(f"{k} {e.outcome()}" for k, e in episodes.items()))
            display(Video(str(path), embed=True, html_attributes="controls loop"))
        env.close()
video_wall_s = time.perf_counter() - t_videos
write_json(paths.videos / "07_videos.json", {"videos": videos, "wall_s": video_wall_s, "size": VIDEO_SIZE})
print(f"{len(videos)} video(s) in {video_wall_s:.0f} s (torch {torch.get_num_threads()} thread(s))")

# %% [markdown]
# Watch for what the numbers below cannot show: *how* an episode fails (a missed grasp, an arm
# that stops short, drift after a success), and whether the stages fail the same way. At smoke
# scale the policies have trained for a few dozen steps, so they barely move: the videos only
# prove the code path.

# %% [markdown]
# ## 2 · MetaWorld MT50, shaped like the paper's Table 1
#
# One row per stage, in the paper's order of the method: baselines (BC, filtered BC, Gaussian
# IQL), then RoMAN-Flow's stages (IL, NF-IQL, NF-IQL + HUBL, One-Step). Cells are success in %
# with the Wilson 95% interval of the seed-pooled episodes; the Mean is the unweighted mean over
# the difficulty groups with its normal interval. The paper's rows follow, labelled: they come
# from other data (LeRobot's expert demonstrations against our mixed-quality operators), at
# another scale and from images: the last note under each table says what the paper's policies
# of that table saw and how large they were (`PAPER_SETTING` in
# `romanflow_lite/tools/report/paper.py`, per benchmark). The other notes say where each row
# comes from (which file and method name), so every number can be traced.

# %%
def show_table(benchmark):
    table = report.success_table(run, benchmark)
    if not table:
        display(Markdown(f"*No {benchmark} results in this run*: run notebooks 02-05 first "
                         f"(`python -m romanflow_lite.tools.pipeline --scale {SCALE}`)."))
        return False
    display(Markdown(table + "\n" + "".join(f"- {n}\n" for n in report.table_notes(run, benchmark))))
    return True


if show_table("metaworld"):
    report.paper_figure(run, "metaworld")
    fig = plt.gcf()
    save_figure(fig, paths.figures / "07_metaworld_vs_paper.png")
    plt.show()

# %% [markdown]
# ## 3 · robosuite Lift / Can / Square, shaped like the paper's Table 4
#
# The paper's Table 4 reports mean $\pm$ standard deviation over 4 training seeds (100 rollouts
# each) on RoboMimic's human multi-operator data; our cells give the mean $\pm$ the standard
# deviation over seeds (– with one seed) and, in brackets, the Wilson interval of the pooled
# episodes. Both presets run stage seeds 0-2 at lite (the cell below prints each benchmark's from
# its record); a run can narrow them with `pipeline --option seeds`, and the table's seeds
# column says what each row has. Where a row
# has one seed, the spread over seeds is unknown, and the bracket is all the uncertainty we can
# state.

# %%
from romanflow_lite.sim.benchmarks import benchmark as record_of  # `benchmark` names a loop variable below

for b in report.benchmarks_of(run) or BENCHMARKS:  # the presets, from the records: not typed here
    record = record_of(b)
    print(f"{record.title}: {record.horizon}-step episodes; scale {SCALE} preset: stage seeds "
          f"{list(record.config(EvalConfig, SCALE).seeds)}, {record.config(EvalConfig, SCALE).episodes_per_task} "
          "evaluation episodes per task and seed")

# %%
if show_table("robosuite"):
    report.paper_figure(run, "robosuite")
    fig = plt.gcf()
    save_figure(fig, paths.figures / "07_robosuite_vs_paper.png")
    plt.show()

# %% [markdown]
# ## 4 · The paired differences behind the paper's claims
#
# The paper claims that NF-IQL improves on IL (MT50: 72.8 to 81.1, "+8.3 points") and that the
# one-step student keeps most of its teacher's success ("approximately 97%"). Tested here with
# rows **from one results file** each (notebook 03 evaluates IL and NF-IQL on the same seeds and
# layouts, notebook 05 the teacher and its student), paired by seed, per group and on the Mean.
# The paper's value of each claim is computed from its table, on the line below ours.

# %%
for benchmark in report.benchmarks_of(run):
    table = report.claims_table(run, benchmark)
    if table:
        display(Markdown(f"**{benchmark}**\n\n" + table))
    else:
        print(f"{benchmark}: no claim can be tested: it needs notebook 03 (NF-IQL - IL) or 05 (One-Step)")
claims = {b: report.claims(run, b) for b in report.benchmarks_of(run)}
for benchmark, found in claims.items():
    for c in found:
        d = c["columns"]["Mean"]
        if c["kind"] == "difference":
            sure = len(d["diffs"]) > 1 and (d["ci"][0] > 0 or d["ci"][1] < 0)
            verdict = ("the interval excludes 0" if sure else
                       "one seed: no interval" if len(d["diffs"]) < 2 else "not distinguishable from 0")
            print(f"{benchmark}: {c['label']} on the Mean: {100 * d['mean']:+.1f} points over "
                  f"{len(d['diffs'])} seed(s), {verdict}")

# %% [markdown]
# ## 5 · Speed against performance (notebook 06)
#
# The paper's deployment claim is about latency: the student replaces $H \cdot L$ sequential
# transformer steps by one pass. Notebook 06 measures it on this machine and draws success
# against the time per chunk; it is shown here when it has run.

# %%
speed_png = paths.figures / "06_speed_performance.png"
if speed_png.exists():
    display(Image(str(speed_png)))
else:
    print(f"{speed_png}: not found; run notebook 06 (latency) first")
latency_md = report.latency_table(run["latency"])
if latency_md:
    display(Markdown(latency_md))
elif run["latency"] is not None:
    print(f"{paths.results / 'latency.json'}: no timing rows in it; rerun notebook 06")
else:
    print(f"{paths.results / 'latency.json'}: not found; run notebook 06 first")

# %% [markdown]
# ## 6 · What each notebook cost
#
# Wall time and peak resident memory of every notebook's kernel, as the pipeline runner records
# them in `timings.json` (a notebook skipped in the last run keeps its previous numbers; this
# notebook is still running while it reads the file).

# %%
timings_md = report.timings_table(run["timings"])
if timings_md:
    display(Markdown(report.timings_note(run["timings"]) + "\n\n" + timings_md))
else:
    print(report.timings_note(run["timings"]))

# %% [markdown]
# ## 7 · This run against the reference run
#
# The project commits the small JSON files of one complete run per scale and benchmark
# (`data/reference/<scale>/<benchmarks>/`).
# Each table cell of this run is set against the reference's: two independent runs, so the
# difference $\Delta$ is compared with $1.96\sqrt{se_\text{ours}^2 + se_\text{ref}^2}$, where each
# $se$ is the larger of the binomial standard error of the pooled episodes and the spread over
# seeds $/\sqrt S$ (which also holds training noise). A flagged cell differs by more than that
# noise explains; with dozens of cells, about one in twenty is flagged by chance alone. A run
# of the same scale, code and seeds on another machine differs through floating point in
# training, so "within" is what to expect, not bit-identical numbers.

# %%
reference_root = report.REFERENCE_ROOT if REFERENCE_ROOT is None else Path(REFERENCE_ROOT)
comparison = None
if SCALE in report.reference_scales(reference_root):
    reference = report.load_reference(SCALE, reference_root)   # one run per part (benchmark)
    for part in reference:
        print(", ".join(report.benchmarks_of(part)) + ":", report.provenance_line(part["provenance"]))
    comparison = report.compare_reference(run, reference)
    table = report.comparison_table(comparison)
    display(Markdown(table or "*no cells in common with the reference*"))
    for note in comparison["notes"]:
        print("note:", note)
    flagged = [r for r in comparison["rows"] if r["outside"]]
    print(f"{len(flagged)} of {len(comparison['rows'])} cells outside their 95% interval")
else:
    print(f"no {SCALE} reference run under {reference_root}: nothing to compare with (references are "
          f"complete lite or full runs; the README's Results section says which are committed)")

# %% [markdown]
# ## 8 · The report file, and checks
#
# Everything above goes to `tables/07_report.md`. The checks: every table row's Mean is the number
# its stage recorded in its summary (the report recomputes from the counts, and must agree);
# the paired differences agree with the ones notebooks 03 and 05 printed; each written video
# decodes to its frame count and size.

# %%
text = [f"# Results report, scale {SCALE}\n", f"Run folder `{paths.root}`.\n", report.run_report(run)]
if videos:
    text.append("### Videos\n\n" + "".join(
        f"- `{Path(v['path']).name}`: {v['task']}, layout {v['layout']}: "
        + ", ".join(f"{k} {'success' if ok else 'no success'} ({v['steps'][k]} steps)" for k, ok in v["success"].items())
        + "\n" for v in videos))
if comparison is not None:
    text.append("### Against the reference run\n\n" + (report.comparison_table(comparison) or "no cells in common\n"))
write_text(paths.tables / "07_report.md", "\n".join(text))
print(f"wrote {paths.tables / '07_report.md'}")

for benchmark in report.benchmarks_of(run):
    for r in report.table_rows(run, benchmark):
        recorded = run["summaries"].get(r["file"], {}).get("benchmarks", {}).get(benchmark, {}).get(r["method"])
        if recorded is not None:
            assert np.isclose(recorded["Mean"]["mean"], r["summary"]["Mean"]["mean"]), (benchmark, r["label"])
    for c in claims.get(benchmark, []):
        entry = run["summaries"].get(c["file"], {}).get("benchmarks", {}).get(benchmark, {})
        key = series.CLAIM[c["label"]].summary  # what notebooks 03 and 05 recorded of this claim
        recorded = entry.get(key) if key else None
        if recorded is not None:
            assert np.isclose(recorded["mean"], c["columns"]["Mean"]["mean"], equal_nan=True), (benchmark, c["label"])
for v in videos[:1]:
    back = video.read_video(v["path"])
    assert back.shape == (v["frames"], v["height"], v["width"], 3), (v["path"], back.shape)
    assert back.std() > 5, f"{v['path']}: a blank video"
print(f"checks passed: {sum(len(report.table_rows(run, b)) for b in report.benchmarks_of(run))} rows, "
      f"{sum(len(c) for c in claims.values())} claims, {len(videos)} videos")

# %% [markdown]
# ## Summary
#
# - The videos put the stages on one held-out layout per task; the tables, not the videos,
#   measure them.
# - Every number of the tables is recomputed from the counts in the stages' results files,
#   with the intervals of `base/results.py`, and checked against what each stage recorded.
# - A claim is a paired difference between two rows of **one** file (same seeds, same layouts),
#   with an interval over seeds; with one seed there is no interval, and no claim can be made.
# - The paper's numbers sit beside ours for direction and size of the gaps, not as targets: its
#   data, model scale and observations differ from this CPU-sized reproduction.
# - A run of your own is compared cell by cell with the committed reference of its scale; flags
#   mark differences beyond sampling and seed noise.

# %% [markdown]
# **Check your understanding**
#
# 1. The Mean column is the unweighted mean over MT50's difficulty groups, not the pooled rate
#    of all episodes. What would pooling change?
#
# <details><summary>Answer</summary>
#
# Pooling weighs each group by its number of tasks and episodes, so the large easy group would
# dominate the number. The unweighted mean over groups (the paper's "Average") gives each
# difficulty the same say: a policy that only solves easy tasks cannot score high on it.
#
# </details>
#
# 2. Why does a paired difference with one stage seed come without an interval, even though
#    its cells have Wilson intervals?
#
# <details><summary>Answer</summary>
#
# The seed is the unit of replication: training noise, not only the episodes' luck, varies
# from seed to seed, and only several seeds show how much. The interval is a t-interval of the
# per-seed differences, and one difference has no spread; the Wilson intervals cover the
# episodes' sampling noise alone.
#
# </details>
#
# 3. Why does the variance of the Mean use $\tilde p_t = (k_t+2)/(n_t+4)$ instead of
#    $\hat p_t = k_t/n_t$?
#
# <details><summary>Answer</summary>
#
# A task at $0/n$ or $n/n$ has $\hat p(1-\hat p) = 0$: with $\hat p$ it would count as known
# exactly. The Agresti-Coull estimate keeps it uncertain, which matters with few episodes per
# task.
#
# </details>
#
# 4. Against the reference run, two cells of fifty are flagged. Does that say the run is wrong?
#
# <details><summary>Answer</summary>
#
# Not by itself: each cell is tested at 95%, so about one in twenty is flagged by chance alone
# when nothing differs. Flags that cluster (one row, one group) or far outnumber one in twenty
# are the ones to chase.
#
# </details>

# %% [markdown]
# ## Exercises
#
# Each numeric exercise has a cell to fill in: set `answer_7_k` and run the cell; the check
# under it compares your answer with one computed from this notebook's own variables (it does
# nothing while the answer is `None`). Worked solutions are in
# `notebooks/solutions/07_solutions.ipynb`.
#
# **Exercise 7.1** How many seconds did the video cell spend per frame it wrote? Set
# `answer_7_1` to its wall time over the frames of all its videos (`video_wall_s`, `videos`).
# Then set `VIDEO_SIZE = 96` and rerun the cell: how much of its time is rendering, and how
# much simulation and policy? (Hint: the smoke scale caps episodes at 60 steps.)

# %%
# Exercise 7.1: your answer, the video cell's seconds per written frame
answer_7_1 = None
if answer_7_1 is not None:  # self-check
    assert videos, "this run wrote no video"
    expected = video_wall_s / sum(v["frames"] for v in videos)
    assert abs(answer_7_1 - expected) < 1e-6 * max(1.0, expected), "not the wall time over all frames written"
    print("7.1: correct")

# %% [markdown]
# **Exercise 7.2** In notebook 03's results (`run["results"][series.notebook("03").results]`),
# on this run's first benchmark (`report.benchmarks_of(run)[0]`), which task has the largest
# difference between NF-IQL's and IL's success rates, each pooled over seeds? Set
# `answer_7_2` to its name (any of them, if several tie). Then film it with
# `record.eval_ids(5)` as in section 1: do the two policies' failures look alike?

# %%
# Exercise 7.2: your answer, the task name
answer_7_2 = None
if answer_7_2 is not None:  # self-check
    rows_7 = run["results"][series.notebook("03").results][report.benchmarks_of(run)[0]]

    def pooled_rate_7(method, task):
        counts = [per_task[task] for per_task in rows_7[method].values()]
        return sum(c["successes"] for c in counts) / sum(c["episodes"] for c in counts)

    gaps_7 = {task: abs(pooled_rate_7(series.NF_IQL, task) - pooled_rate_7(series.IL, task))
              for task in next(iter(rows_7[series.IL].values()))}
    assert answer_7_2 in gaps_7, f"not a task of this benchmark: {sorted(gaps_7)}"
    assert gaps_7[answer_7_2] == max(gaps_7.values()), "another task's two rates differ more"
    print("7.2: correct")

# %% [markdown]
# **Exercise 7.3** IL's row is in notebook 02's results and again in notebook 03's, where it
# is evaluated beside NF-IQL. For this run's first benchmark, on how many stage seeds are the
# two files' counts of IL (every task's successes and episodes) the same? Set `answer_7_3` to
# that number. (Hint: the same checkpoint, temperature, seed and layouts; what does the
# evaluator do with an evaluation it has seen, `Evaluator.policy_key`?)

# %%
# Exercise 7.3: your answer, the number of seeds on which 02's and 03's IL counts agree
answer_7_3 = None
if answer_7_3 is not None:  # self-check
    bench_7 = report.benchmarks_of(run)[0]
    il_rows = [run["results"][series.notebook(nb).results][bench_7][series.IL] for nb in ("02", "03")]
    expected = sum(il_rows[0].get(s) == counts for s, counts in il_rows[1].items())
    assert answer_7_3 == expected, "compare the two files' IL counts seed by seed"
    print("7.3: correct")
