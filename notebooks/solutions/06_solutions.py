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
# # 06 · Solutions: latency
#
# Worked solutions to the exercises of notebook 06, each followed by the self-check the
# notebook runs. Run notebook 06 first with the same `RUN_DIR` and `SCALE`: this reads its
# `results/latency.json` (the timed rows, the fitted cost model) and times a few policies
# again, with the notebook's own functions. Timings depend on the machine and its load: the
# numbers here are this run's, not the notebook's.

# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"
BENCHMARKS = ["metaworld", "robosuite"]
TEMPERATURE = None

# %% [markdown]
# ## The notebook's variables
#
# `rows` (section 3's timings per dataset), `threads`, the first timed dataset `name0`, the
# fitted cost model `model` (section 5) and the benchmark's flow config `base_flow`, read back
# from the notebook's results file; `swept` times random-weight policies of other sizes, as
# section 5 does.

# %%
import subprocess
import sys
import time

import torch

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from romanflow_lite.base.files import read_json
from romanflow_lite.base.timer import time_calls
from romanflow_lite.config import DistillConfig, ILConfig
from romanflow_lite.run_folder import RunFolder
from romanflow_lite.tools import latency as lt

folder = RunFolder("06", SCALE, SEED, RUN_DIR, DATA_DIR, BENCHMARKS)
latency = read_json(folder.paths.results / "latency.json")
rows = {name: d["rows"] for name, d in latency["datasets"].items()}
threads, model = latency["threads"], latency["latency_model"]
name0 = next(iter(latency["datasets"]))
base_flow = folder.flow_config(name0)
temperature = folder.temperature(TEMPERATURE)
sweep_repeats = max(3, latency["repeats"] // 3)
print(f"{name0}: rows at threads {threads}; cost model: fixed {1e3 * model['fixed_s']:.3f} ms, "
      f"{1e6 * model['per_layer_call_s']:.1f} us per layer call, {1e12 * model['per_mac_s']:.1f} ps per MAC "
      f"(R^2 {model['r2']:.3f}); H = {base_flow.chunk}, L = {base_flow.n_blocks}")


def swept(d_cfg=None, **changes):
    """Section 5's timing of random-weight policies of other sizes, at batch 1, one thread."""
    no_files = lt.checkpoint_files(folder.paths.checkpoints / "no such folder", name0, 0)
    p = lt.load_policies(folder.flow_config(name0, **changes), folder.config(ILConfig, name0),
                         d_cfg or folder.config(DistillConfig, name0), no_files, len(folder.record(name0).tasks), SEED)
    torch.set_num_threads(1)
    return p, lt.measure(p, [1], sweep_repeats, 2, temperature, SEED, only=("teacher_cached", "student"))


def median_of(measured, policy):
    return next(r["median_ms"] for r in measured if r["policy"] == policy)


# %% [markdown]
# ## Exercise 6.1
#
# The relative spread, IQR over median, of each policy at batch 1 and the smallest thread
# count. Which policy comes out on top changes from run to run on a shared machine: a short
# call (the student's, BC's) is hit harder, relative to its length, by the same interruption.

# %%
cells = [r for r in rows[name0] if r["threads"] == min(threads) and r["batch"] == 1]
for r in sorted(cells, key=lambda r: r["iqr_ms"] / r["median_ms"]):
    print(f"{r['policy']:15s} median {r['median_ms']:8.3f} ms, IQR {r['iqr_ms']:.3f} ms: {r['iqr_ms'] / r['median_ms']:.3f}")
widest = max(cells, key=lambda r: r["iqr_ms"] / r["median_ms"])
answer_6_1 = (widest["policy"], widest["iqr_ms"] / widest["median_ms"])

# %%
# Exercise 6.1: the self-check of the notebook
if answer_6_1 is not None:  # self-check
    cells_6 = [r for r in rows[name0] if r["threads"] == min(threads) and r["batch"] == 1]
    widest_6 = max(cells_6, key=lambda r: r["iqr_ms"] / r["median_ms"])
    assert answer_6_1[0] == widest_6["policy"], "another policy strays further relative to its median"
    assert abs(answer_6_1[1] - widest_6["iqr_ms"] / widest_6["median_ms"]) < 1e-6, "not its IQR over its median"
    print("6.1: correct")

# %% [markdown]
# Under load: the run's own policies (trained weights where the checkpoints exist), timed
# interleaved at 2 threads, first on the machine as it is, then while one more busy process
# (started here, stopped right after) takes a core. With 2 threads every operation waits for
# both; when one of them has lost its core, each operation waits for it to be scheduled
# again: a call then costs scheduler time slices per operation rather than arithmetic, and
# the IQRs widen. Which policy suffers most, relative to its own latency, is printed last;
# interleaving gives both the same load, so that comparison is fair even on a busy machine.

# %%
files = lt.checkpoint_files(folder.paths.checkpoints, name0, folder.seeds(name0)[0])
timed = lt.load_policies(base_flow, folder.config(ILConfig, name0), folder.config(DistillConfig, name0), files,
                         len(folder.record(name0).tasks), SEED)
obs1, task1 = lt.observation_batch(timed.teacher.encoder, 1, SEED)
calls = lt.policy_calls(timed, obs1, task1, temperature, SEED)
pair = {p: calls[p] for p in ("teacher_cached", "student")}
torch.set_num_threads(2)
quiet = time_calls(pair, 8, 1)
busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"])]
try:
    time.sleep(0.2)
    loaded = time_calls(pair, 8, 1)
finally:
    for proc in busy:
        proc.terminate()
        proc.wait()
for label, t in (("as it is", quiet), ("one more job", loaded)):
    print(f"{label:12s} " + ", ".join(f"{p} {v['median_ms']:.3f} ms (IQR {v['iqr_ms']:.3f})" for p, v in t.items())
          + f"; cached / student {t['teacher_cached']['median_ms'] / t['student']['median_ms']:.2f}x")
slowdown = {p: loaded[p]["median_ms"] / quiet[p]["median_ms"] for p in pair}
print("median with one more job over the median without: " + ", ".join(f"{p} {v:.1f}x" for p, v in slowdown.items())
      + f"; suffers most: {max(slowdown, key=slowdown.get)}")

# %% [markdown]
# ## Exercise 6.2
#
# The model's prediction $t = a + b\cdot\text{calls} + c\cdot\text{MACs}$ for both paths at
# $H = 32$, then the measurement. The model has one cost per sequential layer call whatever
# the call carries and a fixed cost fitted over all paths, so extrapolating past the sweep's
# largest $H$ leans on both; where the measurement misses, the per-call term (the cached
# teacher's one-token calls are cheaper than the sweep's average call) is the first suspect.

# %%
flow_32 = folder.flow_config(name0, chunk=32)
d_cfg = folder.config(DistillConfig, name0)
predicted = {"teacher_cached": lt.predict_latency(model, lt.teacher_cost(flow_32, "cached"), 1),
             "student": lt.predict_latency(model, lt.student_cost(flow_32, d_cfg), 1)}
answer_6_2 = predicted["teacher_cached"] / predicted["student"]
_, measured_32 = swept(chunk=32)
print(f"H = 32, batch 1: predicted {1e3 * predicted['teacher_cached']:.2f} ms (cached teacher) and "
      f"{1e3 * predicted['student']:.2f} ms (student), speed-up {answer_6_2:.2f}x; measured "
      f"{median_of(measured_32, 'teacher_cached'):.2f} and {median_of(measured_32, 'student'):.2f} ms, "
      f"{median_of(measured_32, 'teacher_cached') / median_of(measured_32, 'student'):.2f}x")

# %%
# Exercise 6.2: the self-check of the notebook
if answer_6_2 is not None:  # self-check
    flow_32 = folder.flow_config(name0, chunk=32)
    expected = (lt.predict_latency(model, lt.teacher_cost(flow_32, "cached"), 1)
                / lt.predict_latency(model, lt.student_cost(flow_32, folder.config(DistillConfig, name0)), 1))
    assert abs(answer_6_2 - expected) < 1e-6 * max(1.0, abs(expected)), "not the ratio of the model's predictions"
    print("6.2: correct")

# %% [markdown]
# ## Exercise 6.3
#
# Two layers per stage double the student's sequential calls, $(L+1) \cdot 2$, and its
# multiply-adds. The cached teacher's calls are $L H\,\mathrm{depth}$, so the teacher is
# predicted slower from the $H$ at which its extra calls outweigh the student's: a scan over
# $H$ with the model, then the deeper student and the teacher timed at that $H$.

# %%
deeper = folder.config(DistillConfig, name0, depth=2)


def predicted_at(H, who):
    f = folder.flow_config(name0, chunk=H)
    cost = lt.student_cost(f, deeper) if who == "student" else lt.teacher_cost(f, "cached")
    return lt.predict_latency(model, cost, 1)


crossing = next((H for H in range(1, 65) if predicted_at(H, "teacher") > predicted_at(H, "student")), None)
answer_6_3 = (1e3 * predicted_at(base_flow.chunk, "student"), crossing)
print(f"depth-2 student at H = {base_flow.chunk}: predicted {answer_6_3[0]:.3f} ms (cached teacher "
      f"{1e3 * predicted_at(base_flow.chunk, 'teacher'):.3f} ms); predicted faster than the teacher from H = {crossing}")
if crossing is not None:
    _, measured = swept(d_cfg=deeper, chunk=crossing)
    print(f"measured at H = {crossing}: cached teacher {median_of(measured, 'teacher_cached'):.3f} ms, "
          f"depth-2 student {median_of(measured, 'student'):.3f} ms")

# %%
# Exercise 6.3: the self-check of the notebook
if answer_6_3 is not None:  # self-check
    deeper_6 = folder.config(DistillConfig, name0, depth=2)

    def predicted_6(H, who):
        f = folder.flow_config(name0, chunk=H)
        cost = lt.student_cost(f, deeper_6) if who == "student" else lt.teacher_cost(f, "cached")
        return lt.predict_latency(model, cost, 1)

    expected_H = next((H for H in range(1, 65) if predicted_6(H, "teacher") > predicted_6(H, "student")), None)
    assert abs(answer_6_3[0] - 1e3 * predicted_6(base_flow.chunk, "student")) < 1e-6, "not the model's ms"
    assert answer_6_3[1] == expected_H, "not the smallest H at which the deeper student is predicted faster"
    print("6.3: correct")
