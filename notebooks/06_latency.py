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
# # 06 · Latency
#
# **Prerequisites:** notebook 01's section on the sequential inverse and notebook 05 (the
# one-step student); the checkpoints of notebooks 02, 03 and 05 in the run folder (without
# them the policies are timed with random weights of the same sizes, and the table says so).
#
# **Time:** smoke under 1 min, lite about 2.5 min, reference mode not measured yet on the 2-core CPU
#
# **Reference mode** (`REFERENCE = True`, or `pipeline --reference`): the notebook times the
# committed reference's shipped teacher, student and BC (`data/reference/`).
#
# RoMAN-Flow's deployment claim is a latency claim: on LIBERO-Long at chunk length $H = 16$
# the one-step student generates an action chunk in about 81.5 ms where its NF-IQL teacher
# needs about 697 ms ($8.55\times$), at the teacher's success. The paper does not state the
# hardware, and its released code contains no latency measurement, so this notebook builds
# one and measures the kit's own policies on this CPU.
#
# **What you will learn**
#
# - how to time code honestly: warm-up, `time.perf_counter`, medians and inter-quartile
#   ranges instead of a mean, interleaving the compared policies on a shared machine, the
#   torch thread count, and what a single number hides;
# - what is timed: observations in, an action chunk out, through the policy objects the
#   evaluation uses (context encoder included), against the **fastest correct teacher** (the
#   key-value cached inverse), checked to give the naive inverse's actions in the same run;
# - a cost model in token-layers and sequential layer calls, and how well it predicts the
#   timings; latency against the chunk length $H$ and the number of blocks $L$;
# - the speed-performance figure (success against latency, marker area proportional to the
#   inference-time parameters), shaped like the paper's.
#
# **The numbers** (per chunk; a chunk's $H$ actions are executed before the policy is asked
# again, so the latency per control step is chunk latency $/H$):
#
# | path | sequential layer calls | token-layers |
# |---|---|---|
# | naive inverse | $L H\,\mathrm{depth}$ | $L\,\mathrm{depth}\,(H n_c + H(H+1)/2)$ |
# | cached inverse | $L H\,\mathrm{depth}$ | $L\,\mathrm{depth}\,(n_c + H)$ |
# | Jacobi, $k$ sweeps per block | $L k\,\mathrm{depth}$ | $L k\,\mathrm{depth}\,(n_c + H)$ |
# | one-step student | $(L+1)\,\mathrm{depth}_s$ | $(L+1)\,\mathrm{depth}_s\,(n_c + H)$ |
#
# A token-layer is one token through one transformer layer, $12W^2$ multiply-adds at width
# $W$. The cache removes the teacher's recomputation but not its sequence: $H L$ positions
# still wait for each other. The Jacobi decoder (notebook 05) shortens the sequence to $k$
# full passes per block without training, exact at $k = H$; the student removes it.

# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"
BENCHMARKS = ["metaworld", "robosuite"]  # whose policies to time (their checkpoints, if present)
TEMPERATURE = None       # the teacher's sampling temperature; None: ILConfig default (notebooks 02-05)
THREADS = None           # torch thread counts to time at; None: 1 and torch's default
REPEATS = None           # timed rounds per figure; None: by scale
REFERENCE = False        # True: the reference's shipped models, not trained here (romanflow_lite/shipped.py)

# %%
import math
import time

import matplotlib.pyplot as plt
import numpy as np
import torch
from torch.profiler import profile

import romanflow_lite  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from romanflow_lite import series
from romanflow_lite.base import results as res
from romanflow_lite.base.files import write_json, write_text
from romanflow_lite.base.timer import time_calls
from romanflow_lite.config import CollectConfig, DistillConfig, EvalConfig, ILConfig
from romanflow_lite.run_folder import RunFolder
from romanflow_lite.sim.benchmarks import result_groups
from romanflow_lite.tools import latency as lt
from romanflow_lite.tools.plots import save_figure

folder = RunFolder("06", SCALE, SEED, RUN_DIR, DATA_DIR, BENCHMARKS, reference=REFERENCE)
paths = folder.paths
DEFAULT_THREADS = torch.get_num_threads()
threads = sorted({1, DEFAULT_THREADS}) if THREADS is None else list(THREADS)
repeats = REPEATS or {"smoke": 10, "lite": 40, "full": 60}[SCALE]
sweep_repeats = max(3, repeats // 3)
temperature = folder.temperature(TEMPERATURE)
# one dataset per benchmark is timed, its first: robosuite's per-task networks share every size
# but the encoder's input width (the task's observation), so they cost the same
first_of = {}
for name in folder.names:
    first_of.setdefault(folder.record(name).name, name)
TIMED = list(first_of.values())
machine = lt.machine()
print(f"scale {SCALE}; timed datasets {TIMED}; thread counts {threads} (torch default {DEFAULT_THREADS}); "
      f"{repeats} timed rounds per figure, {sweep_repeats} in the sweeps; teacher temperature {temperature}")
print(machine)

# %% [markdown]
# ## 1 · Timing honestly
#
# **The harness times what it says.** `time_calls` (`romanflow_lite/base/timer.py`) runs untimed warm-up rounds, then
# rounds in which each policy is called once, in an order rotated from round to round, and
# keeps every call's `time.perf_counter` interval (a monotonic clock with sub-microsecond
# resolution; `time.time` can jump and is coarser). A fake policy that sleeps a known time is
# the simplest check: `sleep` never returns early, so its median can only be a little above.

# %%
fake = time_calls({"sleep 5 ms": lambda: time.sleep(0.005), "sleep 12 ms": lambda: time.sleep(0.012)},
                        repeats=5, warmup=1)
for name, t in fake.items():
    print(f"{name}: median {t['median_ms']:.2f} ms, IQR {t['iqr_ms']:.2f} ms over {t['repeats']} calls")
assert 5.0 <= fake["sleep 5 ms"]["median_ms"] < 5.0 + 40 and 12.0 <= fake["sleep 12 ms"]["median_ms"] < 12.0 + 40
print({k: time.get_clock_info(k).resolution for k in ("perf_counter", "time")}, "(clock resolution, s)")


# %% [markdown]
# **Warm-up, spread, interleaving.** Below, a freshly loaded teacher's first calls, then the
# spread of many calls of the same policy, then two *identical* calls timed in two ways: one
# block after the other, and interleaved. Any ratio other than 1 between identical calls is
# the measurement's own error; on a machine where other jobs come and go, blocks catch
# different loads and interleaving shares them out.

# %%
def load(name):
    for stem in (series.NFIQL, series.STUDENT, series.IL_BC):  # reference mode: the shipped ones
        folder.checkpoint(stem, name, folder.seeds(name)[0])
    files = lt.checkpoint_files(paths.checkpoints, name, folder.seeds(name)[0])
    return lt.load_policies(folder.flow_config(name), folder.config(ILConfig, name),
                            folder.config(DistillConfig, name), files, len(folder.record(name).tasks), SEED)


name0 = TIMED[0]
torch.set_num_threads(1)
probe = load(name0)
obs1, task1 = lt.observation_batch(probe.teacher.encoder, 1, SEED)
cached1 = lt.policy_calls(probe, obs1, task1, temperature, SEED)["teacher_cached"]
first_calls = []
for _ in range(8):
    t0 = time.perf_counter()
    cached1()
    first_calls.append(1e3 * (time.perf_counter() - t0))
spread = []
for _ in range(4 * repeats):
    t0 = time.perf_counter()
    cached1()
    spread.append(1e3 * (time.perf_counter() - t0))


def blocks(fn_a, fn_b, n):
    """Median of n calls of fn_a, then of n calls of fn_b (the naive way)."""
    out = []
    for fn in (fn_a, fn_b):
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        out.append(np.median(ts))
    return out[1] / out[0]


same_blocks = [blocks(cached1, cached1, repeats) for _ in range(3)]
same_inter = [(lambda r: r["B"]["median_ms"] / r["A"]["median_ms"])(
    time_calls({"A": cached1, "B": cached1}, repeats, 2)) for _ in range(3)]
print(f"first 8 calls (ms): {np.round(first_calls, 2)}; then median {np.median(spread):.2f} ms, mean "
      f"{np.mean(spread):.2f} ms, IQR [{np.percentile(spread, 25):.2f}, {np.percentile(spread, 75):.2f}], "
      f"max {np.max(spread):.2f}")
print(f"ratio of two identical calls: blocks {np.round(same_blocks, 3)}, interleaved {np.round(same_inter, 3)}")

fig, axes = plt.subplots(1, 3, figsize=(16, 4))
axes[0].plot(range(1, 9), first_calls, "o-")
axes[0].axhline(np.median(spread), color="k", ls="--", lw=0.8, label="median after warm-up")
axes[0].set(title=f"{name0}: first calls of a loaded teacher (cached, batch 1)", xlabel="call number",
            ylabel="latency (ms)")
axes[0].legend(fontsize=8)
axes[1].hist(spread, bins=40)
for value, label, style in ((np.median(spread), "median", "-"), (np.mean(spread), "mean", "--")):
    axes[1].axvline(value, color="k", ls=style, lw=1, label=f"{label} {value:.2f} ms")
axes[1].set(title=f"{len(spread)} calls of the same policy", xlabel="latency (ms)", ylabel="calls")
axes[1].legend(fontsize=8)
axes[2].plot(same_blocks, "o", label="one block, then the other")
axes[2].plot(same_inter, "s", label="interleaved")
axes[2].axhline(1, color="k", lw=0.8)
axes[2].set(title="two identical calls: measured ratio", xlabel="trial", ylabel="ratio of medians (1 = exact)")
axes[2].legend(fontsize=8)
fig.tight_layout()
save_figure(fig, paths.figures / "06_timing_honestly.png")
plt.show()

# %% [markdown]
# The histogram is why a single number needs its spread: the median is the typical call, the
# mean is pulled by the slow tail (another job took the core, the allocator, a page fault),
# and the IQR says how far one call strays. Threads are the other hidden setting: torch
# splits large products over cores, but a one-token step of the cached inverse is too small to
# split, so the gain from a second core depends on the batch (and is negative when another
# job holds that core). Every row below states its thread count.
#
# ## 2 · The policies, and checks before any timing
#
# For the first dataset of each benchmark (`TIMED`: robosuite's three per-task networks differ
# only in the encoder's input width): the NF-IQL teacher of notebook 03 (seed `folder.seeds(name)[0]`), its
# student from notebook 05 and the Gaussian BC of notebook 02, from this run folder where the
# checkpoints exist, else same-sized random weights (timing does not depend on the values; the
# table says which). Then, in the same run, two checks: the cached and the naive inverse give
# the same chunk for the same $z$ and context, and the timed student path
# (`OneStepStudent.actions`, which skips the state read-outs a deployment does not use) gives
# its full forward pass's chunk bit for bit, with the weights of its checkpoint.

# %%
policies, checks, eval_batch = {}, {}, {}
for name in TIMED:
    p = policies[name] = load(name)
    obs, task = lt.observation_batch(p.teacher.encoder, 8, SEED)
    checks[name] = {"max_abs_diff_cached_naive": lt.check_cached_inverse(p.teacher, obs, task, SEED),
                    **lt.check_student(p.student, obs, task, p.checkpoints.get("student"))}
    record, e_cfg = folder.record(name), folder.config(EvalConfig, name)
    # the tasks notebook 00 generated data for (a per-task dataset: one), as the stage layer has them
    n_eval_tasks = 1 if record.per_task else len(folder.config(CollectConfig, name).tasks or record.tasks)
    eval_batch[name] = lt.evaluation_batch(n_eval_tasks, e_cfg.episodes_per_task, e_cfg.max_envs)
    print(f"{name}: weights {p.weights}; files {[f.name for f in p.checkpoints.values()]}; parameters "
          f"{p.parameters()}; evaluation batch {eval_batch[name]}; checks {checks[name]}")

# %% [markdown]
# ## 3 · Chunk latency at batch 1 and at the evaluation batch
#
# Batch 1 is a robot asking for its next chunk; the evaluation batch is what the rollout
# harness sends (`sim/rollout.py`: every env of the pool at once). All the policies are
# timed interleaved at each batch, at each thread count.

# %%
rows = {name: [] for name in TIMED}
for n in threads:
    torch.set_num_threads(n)
    for name, p in policies.items():
        rows[name] += lt.measure(p, sorted({1, eval_batch[name]}), repeats, 3, temperature, SEED)
torch.set_num_threads(DEFAULT_THREADS)
speed = {name: lt.speedups(r) for name, r in rows.items()}
lines = ["| dataset | threads | batch | " + " | ".join(lt.LABELS[p] for p in lt.POLICIES)
         + " | student / cached | per control step: cached, student |", "|---" * (5 + len(lt.POLICIES)) + "|"]
for name, rs in rows.items():
    H = policies[name].teacher.flow_cfg.chunk
    for n in threads:
        for B in sorted({1, eval_batch[name]}):
            cell = {r["policy"]: r for r in rs if r["threads"] == n and r["batch"] == B}
            ms = " | ".join(f"{cell[p]['median_ms']:.2f} [{cell[p]['q1_ms']:.2f}, {cell[p]['q3_ms']:.2f}]"
                            for p in lt.POLICIES)
            lines.append(f"| {name} (H={H}) | {n} | {B} | {ms} | {speed[name][str(n)][str(B)]['student_over_cached']:.2f}x | "
                         f"{cell['teacher_cached']['per_step_ms']:.3f}, {cell['student']['per_step_ms']:.3f} ms |")
table = "\n".join(lines) + "\n"
print(f"median [quartiles] ms per chunk, {repeats} interleaved rounds, load average at start "
      f"{machine['load_average_1_5_15min']}\n")
print(table)
write_text(paths.tables / "06_latency.md",
    f"Chunk latency (ms, median [quartiles]) on {machine['processor']}, {machine['cpu_count']} cores, "
    f"torch {machine['torch']}, scale {SCALE}\n\n" + table)

fig, axes = plt.subplots(1, len(TIMED), figsize=(7 * len(TIMED), 4.2), squeeze=False)
for ax, name in zip(axes[0], TIMED):
    combos = [(n, B) for n in threads for B in sorted({1, eval_batch[name]})]
    width = 0.8 / len(lt.POLICIES)
    for k, p in enumerate(lt.POLICIES):
        cell = [next(r for r in rows[name] if (r["threads"], r["batch"], r["policy"]) == (n, B, p)) for n, B in combos]
        med = np.array([c["median_ms"] for c in cell])
        err = [med - [c["q1_ms"] for c in cell], np.array([c["q3_ms"] for c in cell]) - med]
        ax.bar(np.arange(len(combos)) + k * width, med, width, yerr=err, capsize=2, label=lt.LABELS[p])
    ax.set_xticks(np.arange(len(combos)) + 0.4 - width / 2, [f"{n} thr, batch {B}" for n, B in combos])
    ax.set_yscale("log")
    ax.set(title=f"{name}: chunk latency (weights: {policies[name].weights['teacher']} teacher)",
           xlabel="torch threads, batch", ylabel="latency per chunk (ms, log scale)")
    ax.legend(fontsize=7)
fig.tight_layout()
save_figure(fig, paths.figures / "06_latency.png")
plt.show()

# %% [markdown]
# ## 4 · Where the student's time goes
#
# A chunk from the student is: the numpy-to-tensor conversion and the context encoder (shared
# with the teacher), one pass of the student, and the clamp and conversion back. Timing the
# pieces interleaved splits the chunk latency; the profiler then splits the student's pass by
# operation. At batch 1 every operation works on a handful of tokens, so each costs a few
# microseconds of fixed overhead rather than arithmetic: the count of sequential operations,
# not the multiply-adds, sets the latency.

# %%
torch.set_num_threads(1)
p0 = policies[name0]
obs1, task1 = lt.observation_batch(p0.teacher.encoder, 1, SEED)
with torch.no_grad():
    obs_t, task_t = torch.as_tensor(obs1), torch.as_tensor(task1)
    ctx1 = p0.student.encoder(obs_t, task_t)
    z1 = torch.zeros(1, p0.teacher.flow_cfg.chunk, p0.teacher.flow_cfg.action_dim)
    calls0 = lt.policy_calls(p0, obs1, task1, temperature, SEED)
    pieces = time_calls({"student act (whole chunk)": calls0["student"],
                               "context encoder": lambda: p0.student.encoder(obs_t, task_t),
                               "student pass (actions only)": lambda: p0.student.student.actions(z1, ctx1),
                               "student forward (all read-outs)": lambda: p0.student.student(z1, ctx1),
                               "teacher act (cached)": calls0["teacher_cached"],
                               "teacher inverse alone": lambda: p0.teacher.flow.inverse(z1, ctx1)},
                              repeats, 3)
for k, v in pieces.items():
    print(f"{k:32s} {v['median_ms']:7.3f} ms [{v['q1_ms']:.3f}, {v['q3_ms']:.3f}]")
rest = pieces["student act (whole chunk)"]["median_ms"] - pieces["context encoder"]["median_ms"] \
    - pieces["student pass (actions only)"]["median_ms"]
print(f"the draw of z, conversions, checks and clamp (the rest of the student's act): {rest:.3f} ms")


OP_GROUPS = {"matmul (addmm)": ("addmm", "mm", "bmm"), "GELU": ("gelu",), "fused attention (SDPA)": ("attention",),
             "layer norm": ("layer_norm",)}


def op_profile(fn, n=20):
    """Per chunk: the torch operations dispatched from Python (top-level profiler events) and
    the self CPU time (ms) by group of operations, over n profiled calls after 5 untimed ones.
    The profiler adds its own overhead per operation: compare the groups, not the totals."""
    for _ in range(5):
        fn()
    with profile() as prof:
        for _ in range(n):
            fn()
    ms = dict.fromkeys([*OP_GROUPS, "other ops"], 0.0)
    for e in prof.key_averages():
        group = next((g for g, keys in OP_GROUPS.items() if any(k in e.key for k in keys)), "other ops")
        ms[group] += e.self_cpu_time_total / 1e3 / n
    ops = sum(e.cpu_parent is None for e in prof.events()) / n
    return {"ops_per_chunk": ops, "ms_by_group": ms}


ops = {"One-Step student": op_profile(calls0["student"]),
       "NF-IQL teacher, cached": op_profile(calls0["teacher_cached"], 5),
       "Gaussian BC": op_profile(calls0["bc"])}
torch.set_num_threads(DEFAULT_THREADS)
for who, o in ops.items():
    print(f"{who}: {o['ops_per_chunk']:.0f} torch operations per chunk; profiled self CPU ms: "
          + ", ".join(f"{g} {v:.3f}" for g, v in o["ms_by_group"].items()))
ops_ratio = ops["NF-IQL teacher, cached"]["ops_per_chunk"] / ops["One-Step student"]["ops_per_chunk"]
time_ratio = pieces["teacher act (cached)"]["median_ms"] / pieces["student act (whole chunk)"]["median_ms"]
print(f"the cached teacher dispatches {ops_ratio:.1f}x the student's operations per chunk and takes "
      f"{time_ratio:.1f}x its time: {pieces['teacher act (cached)']['median_ms'] * 1e3 / ops['NF-IQL teacher, cached']['ops_per_chunk']:.1f} "
      f"us per operation against the student's "
      f"{pieces['student act (whole chunk)']['median_ms'] * 1e3 / ops['One-Step student']['ops_per_chunk']:.1f} "
      "(its operations carry all n_c + H tokens, the teacher's steps one)")
fig, axes = plt.subplots(1, 2, figsize=(15, 3.6), gridspec_kw={"width_ratios": [2, 1]})
left = np.zeros(len(ops))
for g in next(iter(ops.values()))["ms_by_group"]:
    vals = np.array([o["ms_by_group"][g] for o in ops.values()])
    axes[0].barh(list(ops), vals, left=left, label=g)
    left += vals
axes[0].set_xscale("log")
axes[0].set(title=f"{name0}, batch 1, 1 thread: profiled self CPU time per chunk by operation",
            xlabel="ms per chunk (log scale; profiler overhead included)", ylabel="policy")
axes[0].legend(fontsize=7, loc="lower right")
axes[1].barh(list(ops), [o["ops_per_chunk"] for o in ops.values()])
axes[1].set(title="torch operations dispatched per chunk", xlabel="operations per chunk", ylabel="")
fig.tight_layout()
save_figure(fig, paths.figures / "06_student_profile.png")
plt.show()

# %% [markdown]
# ## 5 · The cost model against the timings: latency over $H$ and $L$
#
# Random weights at this scale's widths, batch 1 and the evaluation batch, 1 thread. Sweep
# the chunk length $H$ at the scale's $L$, then $L$ at the benchmark's $H$. The teacher's
# sequential calls grow with $H L$ (linear in each), the student's with $L$ only (flat in $H$).
# The fit $t = a + b\cdot\text{calls} + c\cdot\text{MACs}$ over all the sweep's points
# separates the fixed cost $a$ (encoder and conversions), the overhead of one sequential layer
# call $b$ and the time per multiply-add $c$; its predictions are drawn as lines.

# %%
H_SWEEP = [2, 4, 8, 12, 16]
L_SWEEP = {"smoke": [1, 2, 4], "lite": [1, 2, 4, 6, 8], "full": [1, 2, 4, 6, 8]}[SCALE]
SWEPT = ("teacher_naive", "teacher_cached", "student")
record0 = folder.record(name0)
base_flow = folder.flow_config(name0)
SWEEP_BATCH = eval_batch[name0]


def swept(**changes):
    flow_cfg = folder.flow_config(name0, **changes)
    no_files = lt.checkpoint_files(paths.checkpoints / "no such folder", name0, 0)  # random weights
    p = lt.load_policies(flow_cfg, folder.config(ILConfig, name0), folder.config(DistillConfig, name0), no_files,
                         len(record0.tasks), SEED)
    return p, lt.measure(p, sorted({1, SWEEP_BATCH}), sweep_repeats, 2, temperature, SEED, only=SWEPT)


def cost_of(p, policy):
    f, d = p.teacher.flow_cfg, p.student.student.cfg
    return lt.student_cost(f, d) if policy == "student" else lt.teacher_cost(f, policy.split("_")[1])


torch.set_num_threads(1)
sweep = {"H": {}, "L": {}}
for H in H_SWEEP:
    sweep["H"][H] = swept(chunk=H)
for L in L_SWEEP:
    sweep["L"][L] = swept(n_blocks=L)
torch.set_num_threads(DEFAULT_THREADS)
points = [(cost_of(p, r["policy"]), r["batch"], r["median_ms"] / 1e3)
          for axis in sweep.values() for p, rs in axis.values() for r in rs]
model = lt.fit_latency_model([c.layer_calls for c, _, _ in points], [c.macs(B) for c, B, _ in points],
                             [t for _, _, t in points])
pred = np.array([lt.predict_latency(model, c, B) for c, B, _ in points])
meas = np.array([t for _, _, t in points])
r2 = 1 - np.sum((meas - pred) ** 2) / np.sum((meas - meas.mean()) ** 2)
print(f"fit over {len(points)} points: fixed {1e3 * model['fixed_s']:.3f} ms, {1e6 * model['per_layer_call_s']:.1f} us "
      f"per sequential layer call, {1e12 * model['per_mac_s']:.1f} ps per multiply-add "
      f"({1e-9 / model['per_mac_s']:.1f} GMAC/s); R^2 {r2:.3f}")

fig, axes = plt.subplots(1, 3, figsize=(18, 4.3))
for ax, (axis, label) in zip(axes[:2], (("H", "chunk length H"), ("L", "flow blocks L"))):
    xs = sorted(sweep[axis])
    for policy, colour in zip(SWEPT, ("C3", "C0", "C2")):
        for B, style in zip(sorted({1, SWEEP_BATCH}), ("o", "s")):
            ms = [next(r["median_ms"] for r in sweep[axis][x][1] if r["policy"] == policy and r["batch"] == B) for x in xs]
            fit = [1e3 * lt.predict_latency(model, cost_of(sweep[axis][x][0], policy), B) for x in xs]
            ax.plot(xs, ms, style, color=colour, label=f"{lt.LABELS[policy]}, batch {B}")
            ax.plot(xs, fit, "-" if B == 1 else "--", color=colour, lw=0.8)
    ax.set_yscale("log")
    ax.set(title=f"latency against {label} (lines: the fitted cost model)", xlabel=label,
           ylabel="latency per chunk (ms, log scale)")
    ax.legend(fontsize=6)
axes[2].loglog(1e3 * meas, 1e3 * pred, "o", ms=3)
lim = [1e3 * min(meas.min(), pred.min()) * 0.8, 1e3 * max(meas.max(), pred.max()) * 1.2]
axes[2].plot(lim, lim, "k--", lw=0.8)
axes[2].set(title=f"cost model against the timings (R^2 {r2:.2f})", xlabel="measured latency (ms)",
            ylabel="predicted latency (ms)")
fig.tight_layout()
save_figure(fig, paths.figures / "06_cost_model.png")
plt.show()
ratio_H = {H: next(r["median_ms"] for r in rs if r["policy"] == "teacher_cached" and r["batch"] == 1)
           / next(r["median_ms"] for r in rs if r["policy"] == "student" and r["batch"] == 1)
           for H, (_, rs) in sweep["H"].items()}
print("student / cached teacher at batch 1, 1 thread, over H: " + ", ".join(f"H={H}: {v:.1f}x" for H, v in ratio_H.items()))

# %% [markdown]
# ### The cost model on sliders: the committed lite reference
#
# The fit above is this run's, on this machine. The sliders below use the coefficients that
# the committed lite reference run fitted (its `results/latency.json`, with the machine it
# records) at the sizes it timed, and nothing is timed or trained when they move: set the
# chunk length $H$, the flow blocks $L$, the batch and the student's layers per stage, and
# read the predicted chunk latency of the naive and the cached teacher and of the student, and
# the speed-up. Circles are what that run measured at 1 thread (its sweeps, random weights;
# its timed policies, trained weights), drawn wherever the other settings match; the paper's
# own speed-up (LIBERO-Long, $H = 16$, hardware not stated) is marked on the right. The model
# has one cost per sequential layer call for every path: where a path's circles leave its line,
# that single number is too coarse for it (compare the cached teacher's one-token calls with
# the naive teacher's whole-prefix calls). A deeper student, too, is one slider away.

# %%
import json

from IPython.display import display

from romanflow_lite.base.files import project_path
from romanflow_lite.tools import widgets

timed_benchmarks = [folder.record(n).name for n in TIMED]
reference_latency = [p for p in sorted(project_path("data/reference/lite").glob("*/results/latency.json"))
                     if any(d["benchmark"] in timed_benchmarks for d in json.loads(p.read_text())["datasets"].values())]
if reference_latency:
    cost_explorer = widgets.CostModelExplorer.from_reference(reference_latency[0])
    display(cost_explorer.widget)
    ref_paper = cost_explorer.paper or {}
    for H in sorted({cost_explorer.flow_cfg.chunk, ref_paper.get("H", 16)}):  # for papermill
        pred = widgets.predicted_latency_ms(cost_explorer.model, cost_explorer.flow_cfg, cost_explorer.d_cfg,
                                            H, cost_explorer.flow_cfg.n_blocks, 1, cost_explorer.d_cfg.depth)
        print(f"{cost_explorer.title}, H {H}, batch 1: predicted cached teacher {pred['teacher_cached']['ms']:.2f} ms, "
              f"student {pred['student']['ms']:.2f} ms, speed-up {pred['teacher_cached']['ms'] / pred['student']['ms']:.2f}x")
else:
    print(f"no committed lite reference latency.json for {timed_benchmarks}: the sliders need one")

# %% [markdown]
# Read the left panel against the table at the top: the cached teacher's calls are
# $L H\,\mathrm{depth}$, so at batch 1 its latency rises linearly with $H$; the student's
# $(L+1)\,\mathrm{depth}_s$ calls do not depend on $H$, so its latency stays flat until its
# multiply-adds (which do grow with $H$) matter, at the larger batch. The speed-up at batch 1
# therefore grows with $H$, and the paper's $H = 16$ is the favourable end; the counts give
# the ceiling $L H\,\mathrm{depth} / ((L+1)\,\mathrm{depth}_s)$ of calls, which the fixed cost
# $a$ (paid by both) and the student's wider calls pull down.
#
# ## 6 · Speed against performance
#
# Success (unweighted mean over groups, or over tasks, with its 95% interval) from the stage
# results files, against the batch-1 latency at 1 thread of section 3; the marker area is
# proportional to the inference-time parameters (encoder included). The IL flow is the same
# network and decode as the NF-IQL teacher, so it shares the cached teacher's latency. The
# teacher decoded by $k$ Jacobi sweeps per block (notebook 05 evaluates it on the first seed,
# $k < H$) is the training-free parallel decoder: a student earns its training where it sits
# above and to the left of those points. Students and Jacobi-$k$ sample at the teacher's
# temperature; the student's $z = 0$ row costs the same pass.

# %%
SOURCES = {  # row: (the notebook whose results file holds it, method in it, timed policy)
    "IL (AR-NF)": (series.notebook("02"), series.IL, "teacher_cached"),
    "NF-IQL teacher, cached inverse": (series.notebook("03"), series.NF_IQL, "teacher_cached"),
    "NF-IQL teacher, naive inverse": (series.notebook("03"), series.NF_IQL, "teacher_naive"),
    **{f"NF-IQL teacher, Jacobi k={k}": (series.notebook("05"), series.jacobi_row(k), f"jacobi_{k}")
       for k in lt.JACOBI_SWEEPS},
    "One-Step student": (series.notebook("05"), series.one_step_at(temperature), "student"),
    "One-Step student, z = 0": (series.notebook("05"), series.ONE_STEP_Z0, "student"),
    series.BC: (series.notebook("02"), series.BC, "bc"),
}
loaded, missing = {}, []
for notebook, _, _ in SOURCES.values():
    file = notebook.results_file()
    path = paths.results / file
    if file in loaded or file in missing:
        continue
    if path.exists():
        loaded[file] = res.load_results(path)
    else:
        missing.append(file)
        print(f"{path}: not found; run notebook {notebook.number} first (same RUN_DIR and SCALE): its rows are left out")
T_FIG = min(threads)  # the figure's thread count (1 by default)
points_of = {}
for bench_name, name in first_of.items():
    ms = {r["policy"]: r["median_ms"] for r in rows[name] if r["threads"] == T_FIG and r["batch"] == 1}
    params = policies[name].parameters()
    for row, (notebook, method, policy) in SOURCES.items():
        file = notebook.results_file()
        table_ = loaded.get(file, {}).get(bench_name, {})
        if method == series.ONE_STEP_Z0 and method not in table_:
            method = series.ONE_STEP_Z0_BEFORE  # the same row in a results file of an older version
        if method not in table_:
            if file in loaded:
                print(f"{bench_name}: no row {method!r} in results/{file}: its point is left out")
            continue
        s = res.method_summary(table_[method], result_groups(loaded[file], bench_name))["Mean"]
        points_of.setdefault(bench_name, []).append(dict(row=row, latency_ms=ms[policy], success=s["mean"], ci=s["ci"],
                                                         episodes=s["episodes"], params=params[policy], policy=policy))
fig, axes = plt.subplots(1, max(1, len(first_of)), figsize=(10 * max(1, len(first_of)), 5), squeeze=False)
biggest = max([q["params"] for pts in points_of.values() for q in pts] or [1])
for ax, bench_name in zip(axes[0], first_of):
    for k, q in enumerate(points_of.get(bench_name, [])):
        ax.scatter(q["latency_ms"], q["success"], s=40 + 1500 * q["params"] / biggest, alpha=0.6, color=f"C{k}",
                   label=f"{q['row']} ({q['params'] / 1e6:.2f}M params)")
        ax.errorbar(q["latency_ms"], q["success"], yerr=[[q["success"] - q["ci"][0]], [q["ci"][1] - q["success"]]],
                    color=f"C{k}", capsize=3)
    ax.set_xscale("log")
    H = policies[first_of[bench_name]].teacher.flow_cfg.chunk
    ax.set(title=f"{folder.record(first_of[bench_name]).title}: speed against performance (H={H}, batch 1, {T_FIG} thread(s))",
           xlabel="action-chunk latency (ms, log scale)", ylabel="success rate (mean over groups / tasks)",
           ylim=(-0.05, 1.05))
    if points_of.get(bench_name):
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1), markerscale=0.3)
    else:
        ax.text(0.5, 0.5, "no results files yet:\n" + ", ".join(missing), ha="center", transform=ax.transAxes)
fig.tight_layout()
save_figure(fig, paths.figures / "06_speed_performance.png")
plt.show()

# %% [markdown]
# ## 7 · What we measured, written down
#
# `results/latency.json` keeps every row (policy, threads, batch, median, quartiles, repeats,
# per control step), the checks, the weights' origin, the parameter counts, the sweeps, the
# fitted cost model and the machine with its load; notebook 07 reads it and the figure.

# %%
summary = {
    "scale": SCALE, "seed": SEED, "threads": threads, "machine": machine, "temperature": temperature,
    "repeats": repeats, "paper": {"teacher_ms": 697, "student_ms": 81.5, "speedup": 8.55, "H": 16,
                                  "benchmark": "LIBERO-Long", "hardware": "not stated"},
    "datasets": {name: {"benchmark": folder.record(name).name, "chunk": policies[name].teacher.flow_cfg.chunk,
                        "eval_batch": eval_batch[name], "weights": policies[name].weights,
                        "checkpoints": {k: v.name for k, v in policies[name].checkpoints.items()},
                        "parameters": policies[name].parameters(), "checks": checks[name],
                        "rows": rows[name], "speedup": speed[name],
                        "cost": {k: vars(cost_of(policies[name], k)) for k in SWEPT}}
                 for name in TIMED},
    "student_profile": {"dataset": name0, "pieces_ms": {k: v["median_ms"] for k, v in pieces.items()},
                        "operations": ops},
    "sweeps": {axis: {str(x): rs for x, (_, rs) in values.items()} for axis, values in sweep.items()},
    "sweep_batch": SWEEP_BATCH, "latency_model": {**model, "r2": float(r2)},
    "speed_performance": points_of, "missing_results": missing,
    "figure": "figures/06_speed_performance.png",
}
write_json(paths.results / "latency.json", summary)
for name, c in checks.items():
    assert c["max_abs_diff_cached_naive"] < 1e-4 and c["deploy_path_equals_forward"], name
    if policies[name].weights["student"] == "trained":
        assert c["matches_checkpoint"], name
for name, rs in rows.items():
    assert all(math.isfinite(r["median_ms"]) and r["median_ms"] > 0 for r in rs), name
    assert {(r["policy"], r["threads"], r["batch"]) for r in rs} == {
        (p, n, B) for p in lt.POLICIES for n in threads for B in {1, eval_batch[name]}}, name
for name in TIMED:
    best = speed[name][str(T_FIG)]["1"]["student_over_cached"]
    print(f"{name}: at batch 1, {T_FIG} thread(s) the student is {best:.2f}x faster than the cached teacher "
          f"(paper: 8.55x at H=16 on LIBERO-Long); weights {policies[name].weights}")

# %% [markdown]
# ## Summary
#
# - A latency is a distribution: report the median with its quartiles, after warm-up, with
#   the thread count, and compare policies interleaved, never one block after another.
# - The speed-up counts only against the fastest correct teacher: the cached inverse, checked
#   equal to the naive one in the same run. The cache cuts the teacher's token-layers from
#   quadratic to linear in $H$ but leaves its $H L$ sequential steps.
# - At batch 1 on a CPU the latency follows the sequential layer calls (plus a fixed cost
#   both paths pay), so the student's gain grows with $H$; at the evaluation batch the
#   multiply-adds start to count, and the gain shrinks.

# %% [markdown]
# **Check your understanding**
#
# 1. Why does every row report the median and the quartiles of many calls rather than their
#    mean?
#
# <details><summary>Answer</summary>
#
# Latencies have a slow tail (another job takes the core, the allocator, a page fault) that
# pulls the mean up and makes it jump between runs; the median is the typical call and stays
# put, and the quartiles say how far one call strays (section 1's histogram).
#
# </details>
#
# 2. Why is the student's speed-up taken against the cached inverse, and why must the cached
#    and the naive inverse be checked equal in the same run?
#
# <details><summary>Answer</summary>
#
# A speed-up against a slower teacher than one could deploy would credit the student with
# what a key-value cache gives for free; the cached inverse is the fastest correct teacher in
# the package. The check makes sure the cache is correct on these weights: a wrong cache's
# speed does not count.
#
# </details>
#
# 3. At batch 1 the cached teacher's latency grows linearly with $H$ and the student's hardly
#    at all. Which column of the table at the top explains it?
#
# <details><summary>Answer</summary>
#
# The sequential layer calls: $L H\,\mathrm{depth}$ for the teacher (each position waits for
# the one before it), $(L+1)\,\mathrm{depth}_s$ for the student, with no $H$ in it. At batch 1
# a call costs mostly fixed overhead, not arithmetic, so the count of calls sets the latency.
#
# </details>
#
# 4. Why does the student's gain shrink at the evaluation batch?
#
# <details><summary>Answer</summary>
#
# A larger batch raises the multiply-adds of every call but not the number of calls. The
# student's calls carry all $n_c + H$ tokens of the whole batch, so its arithmetic starts to
# count, while the teacher's per-call overhead is shared by more rows: the cost model's MAC
# term grows for both and the call term, where the student wins, weighs less.
#
# </details>

# %% [markdown]
# ## Exercises
#
# Each numeric exercise has a cell to fill in: set `answer_6_k` and run the cell; the check
# under it compares your answer with one computed from this notebook's own variables (it does
# nothing while the answer is `None`). Worked solutions are in
# `notebooks/solutions/06_solutions.ipynb`.
#
# **Exercise 6.1** Which policy's latency strays furthest relative to its median, at batch 1
# and the run's smallest thread count (`min(threads)`) for `name0`? Set `answer_6_1 =
# (policy, IQR / median)` from section 3's `rows`. Then rerun section 3 with `THREADS = [2]`
# while another job runs (`./run.sh test` in a terminal): how much do the medians and the IQRs
# move, and which policy suffers most?

# %%
# Exercise 6.1: your answer, (policy, its IQR over its median) with the largest ratio
answer_6_1 = None
if answer_6_1 is not None:  # self-check
    cells_6 = [r for r in rows[name0] if r["threads"] == min(threads) and r["batch"] == 1]
    widest_6 = max(cells_6, key=lambda r: r["iqr_ms"] / r["median_ms"])
    assert answer_6_1[0] == widest_6["policy"], "another policy strays further relative to its median"
    assert abs(answer_6_1[1] - widest_6["iqr_ms"] / widest_6["median_ms"]) < 1e-6, "not its IQR over its median"
    print("6.1: correct")

# %% [markdown]
# **Exercise 6.2** From section 5's fitted cost model (`model`), predict the cached teacher's
# speed-up over the student at $H = 32$, batch 1 (`lt.teacher_cost`, `lt.student_cost` and
# `lt.predict_latency` on `folder.flow_config(name0, chunk=32)`) and set `answer_6_2` to the
# ratio of the two predicted latencies. Then check it with `swept(chunk=32)`: how far is the
# measurement from the prediction, and which term of the model would you suspect?

# %%
# Exercise 6.2: your answer, predicted cached-teacher latency over predicted student latency at H = 32
answer_6_2 = None
if answer_6_2 is not None:  # self-check
    flow_32 = folder.flow_config(name0, chunk=32)
    expected = (lt.predict_latency(model, lt.teacher_cost(flow_32, "cached"), 1)
                / lt.predict_latency(model, lt.student_cost(flow_32, folder.config(DistillConfig, name0)), 1))
    assert abs(answer_6_2 - expected) < 1e-6 * max(1.0, abs(expected)), "not the ratio of the model's predictions"
    print("6.2: correct")

# %% [markdown]
# **Exercise 6.3** Make the student deeper, two layers per stage
# (`folder.config(DistillConfig, name0, depth=2)`). Where does the cost model put its latency
# at the benchmark's $H$ (`base_flow.chunk`), batch 1, in ms, and what is the smallest $H$
# from 1 to 64 at which the cached teacher's predicted latency is above the deeper student's
# (None if there is none)? Set `answer_6_3 = (ms, H)`. Time the deeper student at that $H$ to
# see whether the machine agrees.

# %%
# Exercise 6.3: your answer, (the depth-2 student's predicted ms at base_flow.chunk, the smallest H it beats)
answer_6_3 = None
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
