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
# # 07 · Solutions: results report
#
# Worked solutions to the exercises of notebook 07, each followed by the self-check the
# notebook runs. Run notebook 07 first with the same `RUN_DIR`, `SCALE` and `DATA_DIR`: this
# reads the run's results files and the video index notebook 07 wrote
# (`videos/07_videos.json`), and plays a few more episodes, at a small size, into a
# temporary folder (nothing is written to the run folder).

# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"
TEMPERATURE = None
TORCH_THREADS = 2

# %% [markdown]
# ## The notebook's variables
#
# `run` (every stage file of the run folder, `report.load_run`), and the video cell's `videos`
# and `video_wall_s`, from the index it wrote.

# %%
import tempfile
import time
from pathlib import Path

from IPython.display import Video, display

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from romanflow_lite import il, policies, series
from romanflow_lite.base.files import read_json
from romanflow_lite.config import EvalConfig
from romanflow_lite.run_folder import RunFolder
from romanflow_lite.sim import rollout
from romanflow_lite.tools import report, video

folder = RunFolder("07", SCALE, SEED, RUN_DIR, DATA_DIR, threads=TORCH_THREADS)
temperature = folder.temperature(TEMPERATURE)
run = report.load_run(folder.paths.root)
index = read_json(folder.paths.videos / "07_videos.json")
videos, video_wall_s = index["videos"], index["wall_s"]
scratch = Path(tempfile.mkdtemp(prefix="07_solutions_"))
print(f"{len(videos)} video(s) of {index['size']} px in {video_wall_s:.1f} s; benchmarks {report.benchmarks_of(run)}")

# %% [markdown]
# ## Exercise 7.1
#
# The video cell's wall time over the frames it wrote. Each written frame is one simulator
# step of every filmed policy side by side (the expert, IL, NF-IQL, One-Step), each rendered,
# plus the policies' calls once per chunk.

# %%
answer_7_1 = video_wall_s / sum(v["frames"] for v in videos)
print(f"{answer_7_1 * 1e3:.1f} ms per written frame ({sum(v['frames'] for v in videos)} frames)")

# %%
# Exercise 7.1: the self-check of the notebook
if answer_7_1 is not None:  # self-check
    assert videos, "this run wrote no video"
    expected = video_wall_s / sum(v["frames"] for v in videos)
    assert abs(answer_7_1 - expected) < 1e-6 * max(1.0, expected), "not the wall time over all frames written"
    print("7.1: correct")

# %% [markdown]
# Rendering against simulation: the scripted expert plays one held-out episode of the first
# filmed task on an env that renders at 224 px (twice: the first episode also pays the
# renderer's start-up), at 96 px, and on one that does not render. The last one is
# simulation and policy alone; the differences are rendering. Only the rendering depends on
# the size, and it is paid per step whatever the policy.

# %%
first_video = videos[0]
name = next(n for n in folder.names if first_video["task"] in folder.dataset(n).tasks)
record = folder.record(name)
task, layout = first_video["task"], first_video["layout"]
max_steps = folder.config(EvalConfig, name).max_steps
expert = video.one_episode_expert(record, task, SEED)
cost = {}
for size in (224, 224, 96, None):
    env = record.make_env(task, render=size is not None, **({"size": size} if size else {}))
    t0 = time.perf_counter()
    played = rollout.evaluate(expert, [task], 1, goal_ids=[layout], seed=SEED, chunk=1, render=size is not None,
                              envs={task: [env]}, progress=False, max_steps=max_steps)
    cost[size] = (time.perf_counter() - t0, played.env_steps)
    env.close()
    expert = video.one_episode_expert(record, task, SEED)  # robosuite's experts keep a phase: a fresh one
sim_s, steps = cost[None]
for size in (224, 96):
    s, _ = cost[size]
    print(f"{size} px: {s:.2f} s for {steps} steps, rendering {max(0.0, s - sim_s):.2f} s "
          f"({max(0.0, s - sim_s) / s:.0%} of it)")
print(f"no rendering: {sim_s:.2f} s (simulation and the expert)")

# %% [markdown]
# ## Exercise 7.2
#
# Pool each task's counts over seeds, for both rows of notebook 03's file (same seeds, same
# layouts), and take the largest absolute difference of the two rates.

# %%
bench = report.benchmarks_of(run)[0]
rows_03 = run["results"][series.notebook("03").results][bench]


def pooled_rate(method, task):
    counts = [per_task[task] for per_task in rows_03[method].values()]
    return sum(c["successes"] for c in counts) / sum(c["episodes"] for c in counts)


gaps = {task: pooled_rate(series.NF_IQL, task) - pooled_rate(series.IL, task)
        for task in next(iter(rows_03[series.IL].values()))}
answer_7_2 = max(gaps, key=lambda task: abs(gaps[task]))
for task, gap in sorted(gaps.items(), key=lambda kv: -abs(kv[1]))[:5]:
    print(f"{task:24s} NF-IQL {pooled_rate(series.NF_IQL, task):.2f}, IL {pooled_rate(series.IL, task):.2f}: {gap:+.2f}")
print(f"largest difference: {answer_7_2}" + (" (every task ties at this scale)" if len(set(map(abs, gaps.values()))) == 1 else ""))

# %%
# Exercise 7.2: the self-check of the notebook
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
# Filming it: IL and NF-IQL of the first stage seed on held-out layouts of that task, as
# section 1 films them (the flows at temperature $T$). The exercise asks for
# `eval_ids(5)`; at smoke two layouts at 96 px show the method in a few seconds.

# %%
name = next(n for n in folder.names if folder.record(n).name == bench and answer_7_2 in folder.dataset(n).tasks)
record, seed = folder.record(name), folder.seeds(name)[0]
models, missing = policies.trained(folder, name, seed)
n_layouts = 2 if SCALE == "smoke" else 5
env = record.make_env(answer_7_2, render=True, size=96)
for layout in record.eval_ids(n_layouts):
    episodes = {label: video.record_episode(il.policy_fn(models[label], temperature, seed), answer_7_2, layout,
                                            record.chunk, env, seed, folder.config(EvalConfig, name).max_steps)
                for label in ("IL", "NF-IQL") if label in models}
    path = scratch / f"{record.short(answer_7_2)}_layout{layout}.mp4"
    info = video.write_comparison(path, episodes, 30, f"{answer_7_2}, held-out layout {layout}")
    print(f"layout {layout}: " + ", ".join(f"{k} {e.outcome()}" for k, e in episodes.items()) + f" ({info['frames']} frames)")
    display(Video(str(path), embed=True, html_attributes="controls loop"))
env.close()
for line in missing:
    print(line)

# %% [markdown]
# ## Exercise 7.3
#
# Both notebooks evaluate IL of stage seed $s$ (its own checkpoint) at temperature $T$ with
# seed $s$ on the same held-out layouts, so the episodes are the same and so are the counts:
# notebook 03 does not even roll them out again. The evaluator keys an evaluation by what fixes
# it (`Evaluator.policy_key`: the checkpoint's bytes, temperature, seed, layouts) and takes an
# earlier notebook's counts for the same key. Every seed agrees; the report still takes IL's row
# from 03's file, where it sits beside the NF-IQL row it is paired with.

# %%
il_rows = [run["results"][series.notebook(nb).results][bench][series.IL] for nb in ("02", "03")]
answer_7_3 = sum(il_rows[0].get(s) == counts for s, counts in il_rows[1].items())
print(f"{bench}: IL's counts agree on {answer_7_3} of the {len(il_rows[1])} seed(s) of notebook 03's row")

# %%
# Exercise 7.3: the self-check of the notebook
if answer_7_3 is not None:  # self-check
    bench_7 = report.benchmarks_of(run)[0]
    il_rows = [run["results"][series.notebook(nb).results][bench_7][series.IL] for nb in ("02", "03")]
    expected = sum(il_rows[0].get(s) == counts for s, counts in il_rows[1].items())
    assert answer_7_3 == expected, "compare the two files' IL counts seed by seed"
    print("7.3: correct")
