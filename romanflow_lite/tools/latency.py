"""Latency of the policies, measured honestly, and the cost model that explains it.

Used by notebook 06 and by `python -m romanflow_lite.tools.bench latency` (`bench`, `add_arguments`).

What is timed. The call the rollout harness makes (`sim/rollout.py`): observations (B, obs_dim)
and task ids (B,) as numpy arrays in, an action chunk (B, H, d) as a numpy array out, through the
policy objects the stages evaluate (`FlowPolicy.act`, `OneStepPolicy.act`, `GaussianBC.act`), so
the context encoder, the conversions and the clamp are inside the time. The policies:

    teacher_naive    the NF-IQL AR-NF, its inverse recomputing the prefix at every position
    teacher_cached   the same flow through the key-value cached inverse (decode.FastCache): the
                     fastest correct teacher, the one every speed-up here is measured against
    jacobi_k         the same flow decoded by k parallel Jacobi sweeps per block (jacobi.py), k in
                     JACOBI_SWEEPS: the training-free parallel decoder a student has to beat
    student          the one-step student with the teacher's encoder, sampled at the teacher's
                     temperature as notebook 05's main row (z = 0 costs the same pass)
    bc               the Gaussian-BC baseline (one MLP pass): the floor

How. `base/timer.time_calls`: untimed warm-up calls, then rounds in which every policy is called once,
in an order rotated from round to round, so that a change of load on a shared machine hits all
policies alike; per policy the median and the inter-quartile range of the per-call
`time.perf_counter` times. The torch thread count is the caller's (the bench and the notebook
run at 1 thread and at torch's default) and is recorded with every row.

Correctness in the same run: a speed-up only counts between correct paths. `check_cached_inverse`
decodes the same z and context through the cached and the naive inverse and raises if they
differ; `check_student` checks the timed student path against the student's full forward pass
and, where it came from a checkpoint, its weights against the file's.

Cost model (`teacher_cost`, `student_cost`), in token-layers: one token pushed through one
transformer layer. Per chunk, with n_c context tokens, H positions, L blocks of `depth` layers:

    naive    every position j of every block reruns the prefix of n_c + j + 1 tokens:
             L depth (H n_c + H (H + 1) / 2) token-layers, L H depth layer calls in sequence
    cached   a prefill of n_c + 1 tokens, then one token per position:
             L depth (n_c + H) token-layers, still L H depth layer calls in sequence
    student  one pass of n_c + H tokens through (L + 1) stages of depth_s layers:
             (L + 1) depth_s (n_c + H) token-layers, (L + 1) depth_s layer calls

A token-layer costs 12 W^2 multiply-adds at width W (qkv 3 W^2, projection W^2, MLP 8 W^2), plus
2 W per query-key pair of attention. At batch 1 a CPU is bound by per-call overhead, so latency
follows the sequential layer calls (the teacher's grow with H L, the student's with L only); at
a large batch it follows the multiply-adds. `fit_latency_model` fits t = a + b calls + c MACs.

latency.json (notebook 06 writes it to results/; notebook 07 reads it):

    {"scale", "seed", "threads": [1, ...], "machine": {...}, "temperature",
     "datasets": {name: {"benchmark", "chunk", "eval_batch", "weights": {policy: "trained"|"random"},
                         "checkpoints": {policy: file name}, "parameters": {policy: int},
                         "checks": {...}, "rows": [ROW, ...],
                         "speedup": {"<threads>": {"<batch>": {"student_over_cached", ...}}}}},
     "cost": {...}, "sweeps": {...}, "latency_model": {...}}
    ROW = {"policy", "threads", "batch", "repeats", "median_ms", "q1_ms", "q3_ms", "iqr_ms",
           "per_step_ms" (median_ms / H: per control step, the chunk's H actions are executed)}
"""
from __future__ import annotations

import os
import platform
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from .. import policies, series
from ..base.files import load_checkpoint
from ..base.timer import time_calls
from ..config import DistillConfig, FlowConfig, ILConfig
from ..jacobi import SWEEPS, JacobiPolicy
from ..student import STUDENTS, OneStepPolicy, count_parameters

JACOBI_SWEEPS = SWEEPS  # jacobi.SWEEPS: the k notebook 05 evaluates
POLICIES = ("teacher_naive", "teacher_cached", *(f"jacobi_{k}" for k in JACOBI_SWEEPS), "student", "bc")
LABELS = {"teacher_naive": "NF-IQL teacher, naive inverse",
          "teacher_cached": "NF-IQL teacher, cached inverse",
          **{f"jacobi_{k}": f"NF-IQL teacher, Jacobi k={k}" for k in JACOBI_SWEEPS},
          "student": "One-Step student", "bc": "Gaussian BC"}
RANDOM_OBS_DIM = 39  # random-weight policies see MetaWorld's 39-dim state (only the encoder's first layer)


# ----------------------------------------------------------------------------- the harness

def parse_counts(text: str, option: str) -> list[int]:
    """"1,50" -> [1, 50] for a command-line option of positive integers, else a ValueError
    naming the option."""
    try:
        counts = [int(part) for part in str(text).split(",")]
    except ValueError:
        counts = []
    if not counts or min(counts) < 1:
        raise ValueError(f"{option}: expected integers >= 1 separated by commas, got {text!r}")
    return counts


# ----------------------------------------------------------------------------- the policies

@dataclass
class Policies:
    """The timed models of one dataset and where their weights came from."""

    teacher: nn.Module        # FlowPolicy (the NF-IQL actor)
    student: OneStepPolicy    # the teacher's encoder, then the student
    bc: nn.Module             # GaussianBC
    weights: dict = field(default_factory=dict)      # policy -> "trained" | "random"
    checkpoints: dict = field(default_factory=dict)  # policy -> Path of the file it came from

    def parameters(self) -> dict:
        """Inference-time parameters of each policy (the encoder counted in each)."""
        teacher = count_parameters(self.teacher)
        return {"teacher_naive": teacher, "teacher_cached": teacher,
                **{f"jacobi_{k}": teacher for k in JACOBI_SWEEPS},
                "student": count_parameters(self.student), "bc": count_parameters(self.bc)}


def checkpoint_files(checkpoints: str | os.PathLike, name: str, seed: int) -> dict[str, Path]:
    """The files notebooks 03, 05 and 02 write for dataset `name` (the series manifest's names):
    the NF-IQL teacher, the student and the BC baseline of stage seed `seed`."""
    folder = Path(checkpoints)
    return {"teacher": folder / series.checkpoint_name(series.NFIQL, name, seed),
            "student": folder / series.checkpoint_name(series.STUDENT, name, seed),
            "bc": folder / series.checkpoint_name(series.IL_BC, name, seed)}


def _randomise_heads(flow: nn.Module, seed: int) -> None:
    """Random (not zero) output heads, so a random teacher is a generic flow, not the
    identity, and the cached/naive check compares two non-trivial decodes."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for block in flow.blocks:
            block.head.weight.copy_(0.02 * torch.randn(block.head.weight.shape, generator=gen))


def load_policies(flow_cfg: FlowConfig, il_cfg: ILConfig, d_cfg: DistillConfig,
                  files: Mapping[str, Path], n_tasks: int, seed: int = 0) -> Policies:
    """The teacher, student and BC for timing: each from its file in `files` (checkpoint_files)
    when it exists, else same-sized random weights. The student needs its teacher's encoder,
    so it is random whenever the teacher is. A file made for other sizes is refused (the
    loaders' one-line error naming the file and the setting)."""
    from .. import distill, il

    teacher_file, student_file, bc_file = (Path(files[k]) for k in ("teacher", "student", "bc"))
    weights, used = {}, {}
    if teacher_file.exists():
        sizes = policies.recorded_sizes(teacher_file, "actors", "flow")
        teacher = policies.load_file(series.NFIQL, teacher_file, flow_cfg, il_cfg)
        weights["teacher"], used["teacher"] = "trained", teacher_file
    else:
        sizes = policies.Sizes(RANDOM_OBS_DIM, n_tasks)
        teacher = il.build_policy("flow", sizes, flow_cfg, il_cfg, seed).eval().requires_grad_(False)
        _randomise_heads(teacher.flow, seed)
        weights["teacher"] = "random"
    if student_file.exists() and weights["teacher"] == "trained":
        student = policies.load_file(series.STUDENT, student_file, flow_cfg, il_cfg, d_cfg, teacher)
        weights["student"], used["student"] = "trained", student_file
    else:
        net = distill.build_student(teacher, d_cfg, seed).requires_grad_(False)
        student = OneStepPolicy(teacher.encoder, net).eval()
        weights["student"] = "random"
    if bc_file.exists():
        bc = policies.load_file(series.IL_BC, bc_file, flow_cfg, il_cfg)
        weights["bc"], used["bc"] = "trained", bc_file
    else:
        bc = il.build_policy("bc", sizes, flow_cfg, il_cfg, seed).eval()
        weights["bc"] = "random"
    return Policies(teacher, student, bc.requires_grad_(False), weights, used)


def observation_batch(encoder: nn.Module, batch: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Observations (batch, obs_dim) float32 drawn around the encoder's normalisation (the
    training data's mean and std) and task ids cycling over its tasks: what the harness feeds.
    The models' cost does not depend on the values; plausible ones keep a trained flow in range."""
    rng = np.random.default_rng(seed)
    mean, std = encoder.obs_mean.cpu().numpy(), encoder.obs_std.cpu().numpy()
    obs = (mean + std * rng.standard_normal((batch, encoder.obs_dim))).astype(np.float32)
    return obs, np.arange(batch) % encoder.n_tasks


def policy_calls(policies: Policies, obs: np.ndarray, task: np.ndarray, temperature: float,
                 seed: int = 0) -> dict[str, Callable[[], np.ndarray]]:
    """One zero-argument call per timed policy: the rollout harness's call on this batch, each
    sampling policy with its own generator (il.policy_fn's), the teacher, its Jacobi decodes and
    the student at `temperature`, BC at its mean."""
    def call(model, temp, decode):
        gen = torch.Generator().manual_seed(seed)
        return lambda: model.act(obs, task, temperature=temp, generator=gen, decode=decode)
    return {"teacher_naive": call(policies.teacher, temperature, "naive"),
            "teacher_cached": call(policies.teacher, temperature, "fast"),
            **{f"jacobi_{k}": call(JacobiPolicy(policies.teacher, k), temperature, None) for k in JACOBI_SWEEPS},
            "student": call(policies.student, temperature, None),
            "bc": call(policies.bc, 0.0, "fast")}


# ----------------------------------------------------------------------------- checks

@torch.no_grad()
def check_cached_inverse(teacher: nn.Module, obs: np.ndarray, task: np.ndarray, seed: int = 0,
                         tol: float = 1e-4) -> float:
    """The largest difference between the cached and the naive inverse on the same z ~ N(0, I)
    (wider than any sampling temperature) and the same contexts, before the clamp (which could
    hide a difference); an AssertionError if it exceeds `tol`: a wrong cache's speed does not
    count."""
    obs_t = torch.as_tensor(obs, dtype=torch.float32)
    ctx = teacher.encoder(obs_t, torch.as_tensor(task, dtype=torch.long))
    cfg = teacher.flow_cfg
    gen = torch.Generator().manual_seed(seed)
    z = torch.randn(len(ctx), cfg.chunk, cfg.action_dim, generator=gen)
    cached = teacher.flow.inverse(z, ctx, decode="fast").actions
    naive = teacher.flow.inverse(z, ctx, decode="naive").actions
    diff = float((cached - naive).abs().max())
    if not diff <= tol:  # also catches NaN
        raise AssertionError(f"the cached inverse (decode='fast') and the naive one differ by "
                             f"{diff:.3g} > {tol:g} on the same z and context: the cache is wrong, "
                             "and its timing would not count")
    return diff


@torch.no_grad()
def check_student(student: OneStepPolicy, obs: np.ndarray, task: np.ndarray,
                  checkpoint: Path | None = None) -> dict:
    """The timed student path (OneStepStudent.actions, what `act` runs) equals the student's
    full forward pass bit for bit, at z = 0 and at a drawn z (the timed call samples), and, for a
    student loaded from `checkpoint`, every weight
    equals the file's EMA weights (what distill.load_student deploys). Raises otherwise."""
    net = student.student
    ctx = student.encoder(torch.as_tensor(obs, dtype=torch.float32),
                          torch.as_tensor(task, dtype=torch.long))
    shape = (len(ctx), net.flow_cfg.chunk, net.flow_cfg.action_dim)
    for z in (torch.zeros(shape), torch.randn(shape, generator=torch.Generator().manual_seed(0))):
        if not torch.equal(net.actions(z, ctx), net(z, ctx).actions):
            raise AssertionError("the student's deployment path (OneStepStudent.actions) differs from "
                                 "its forward pass")
    out = {"deploy_path_equals_forward": True, "matches_checkpoint": None}
    if checkpoint is not None:
        saved = load_checkpoint(checkpoint)["ema"]
        now = net.state_dict()
        bad = sorted(k for k in set(saved) | set(now)
                     if k not in saved or k not in now or not torch.equal(saved[k], now[k]))
        if bad:
            raise AssertionError(f"{checkpoint}: the timed student's weights differ from the "
                                 f"file's 'ema' weights at {bad[:3]}{' ...' if len(bad) > 3 else ''}")
        out["matches_checkpoint"] = True
    return out


# ----------------------------------------------------------------------------- one measurement

def measure(policies: Policies, batches: Sequence[int], repeats: int, warmup: int = 3,
            temperature: float = 0.5, seed: int = 0, only: Sequence[str] = POLICIES) -> list[dict]:
    """Rows (see the module docstring) of the `only` policies at each batch size, at the
    current torch thread count, each batch size timed interleaved."""
    unknown = sorted(set(only) - set(POLICIES))
    if unknown:
        raise ValueError(f"measure: unknown policies {unknown}; choose from {list(POLICIES)}")
    rows, H = [], policies.teacher.flow_cfg.chunk
    for B in batches:
        obs, task = observation_batch(policies.teacher.encoder, B, seed)
        calls = policy_calls(policies, obs, task, temperature, seed)
        timed = time_calls({p: calls[p] for p in only}, repeats, warmup)
        for policy, t in timed.items():
            rows.append({"policy": policy, "threads": torch.get_num_threads(), "batch": B, **t,
                         "per_step_ms": t["median_ms"] / H})
    return rows


def speedups(rows: Sequence[dict]) -> dict:
    """{threads: {batch: ratios of medians}}: the student and BC against the cached teacher,
    the cached teacher against the naive one."""
    table: dict = {}
    for r in rows:
        table.setdefault(str(r["threads"]), {}).setdefault(str(r["batch"]), {})[r["policy"]] = r["median_ms"]
    out: dict = {}
    for threads, per_batch in table.items():
        for batch, ms in per_batch.items():
            ratios = {}
            if "teacher_cached" in ms:
                for p, key in (("student", "student_over_cached"), ("bc", "bc_over_cached")):
                    if p in ms:
                        ratios[key] = ms["teacher_cached"] / ms[p]
                if "teacher_naive" in ms:
                    ratios["cached_over_naive"] = ms["teacher_naive"] / ms["teacher_cached"]
            out.setdefault(threads, {})[batch] = ratios
    return out


def machine() -> dict:
    """What a timing depends on besides the code: CPU, torch and the load at the time."""
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "torch": torch.__version__,
            "torch_default_threads": torch.get_num_threads(),
            "load_average_1_5_15min": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


# ----------------------------------------------------------------------------- cost model

@dataclass(frozen=True)
class Cost:
    """The work of generating one chunk (batch 1): sequential layer calls, token-layers and
    attention query-key pairs, at transformer width `width`."""

    layer_calls: int
    token_layers: int
    attention_pairs: int
    width: int

    def macs(self, batch: int = 1) -> int:
        """Multiply-adds of the transformer layers: 12 W^2 per token-layer, 2 W per attention pair."""
        return batch * (12 * self.width ** 2 * self.token_layers + 2 * self.width * self.attention_pairs)


def teacher_cost(cfg: FlowConfig, decode: str) -> Cost:
    """The AR-NF inverse's work: decode "naive" (each position reruns its prefix) or "cached"
    (prefill of the context and start token, then one token per position; the reference cache
    `nets.KVCache`, which `decode.FastCache` is tested equal to)."""
    L, H, nc, depth = cfg.n_blocks, cfg.chunk, cfg.n_context, cfg.depth
    if decode == "naive":
        tokens = [nc + j + 1 for j in range(H)]               # the prefix at position j
        pairs = [t * t for t in tokens]
    elif decode == "cached":
        tokens = [nc + 1] + [1] * (H - 1)                      # prefill, then one token per step
        pairs = [(nc + 1) ** 2] + [nc + 1 + j for j in range(1, H)]  # keys: everything fed so far
    else:
        raise ValueError(f"teacher_cost: decode must be 'naive' or 'cached', got {decode!r}")
    return Cost(layer_calls=L * depth * H, token_layers=L * depth * sum(tokens),
                attention_pairs=L * depth * sum(pairs), width=cfg.width)


def student_cost(flow_cfg: FlowConfig, cfg: DistillConfig) -> Cost:
    """One bidirectional pass over n_c + H tokens through (L + 1) stages of cfg.depth layers."""
    layers, T = (flow_cfg.n_blocks + 1) * cfg.depth, flow_cfg.n_context + flow_cfg.chunk
    return Cost(layer_calls=layers, token_layers=layers * T, attention_pairs=layers * T * T,
                width=cfg.width)


def fit_latency_model(layer_calls: Sequence[float], macs: Sequence[float],
                      seconds: Sequence[float]) -> dict:
    """Least squares t = a + b layer_calls + c macs over measured points: a the fixed cost
    (encoder, conversions), b the overhead of one sequential layer call, c the time per
    multiply-add. Needs at least 3 points that are not collinear."""
    X = np.column_stack([np.ones(len(seconds)), np.asarray(layer_calls, float), np.asarray(macs, float)])
    y = np.asarray(seconds, float)
    if X.shape[0] != len(layer_calls) or X.shape[0] != len(macs) or X.shape[0] < 3:
        raise ValueError(f"fit_latency_model: need >= 3 points of equal length, got "
                         f"{len(layer_calls)}, {len(macs)}, {len(seconds)}")
    if np.linalg.matrix_rank(X) < 3:
        raise ValueError("fit_latency_model: the points do not separate calls from MACs "
                         "(vary the batch or the sizes)")
    (a, b, c), *_ = np.linalg.lstsq(X, y, rcond=None)
    return {"fixed_s": float(a), "per_layer_call_s": float(b), "per_mac_s": float(c)}


def predict_latency(model: Mapping[str, float], cost: Cost, batch: int = 1) -> float:
    """Seconds per chunk that `fit_latency_model`'s coefficients predict for `cost` at `batch`."""
    return model["fixed_s"] + model["per_layer_call_s"] * cost.layer_calls + model["per_mac_s"] * cost.macs(batch)


def evaluation_batch(n_tasks: int, episodes_per_task: int, max_envs: int) -> int:
    """The batch of the rollout harness's first policy call: every env of the pool built by
    `sim.rollout.make_env_pool` (max(1, min(episodes, max_envs // n_tasks)) envs per task)."""
    return n_tasks * max(1, min(episodes_per_task, max_envs // n_tasks))


# ----------------------------------------------------------------------------- command line

def _option(convert: Callable, option: str) -> Callable:
    """An argparse type that turns a ValueError into a message naming the option."""
    import argparse

    def parse(text: str):
        try:
            return convert(text)
        except ValueError as e:  # argparse prefixes "argument <option>: "
            raise argparse.ArgumentTypeError(str(e).removeprefix(f"{option}: ")) from None
    parse.__name__ = option
    return parse


def _dataset(name: str) -> str:
    from ..sim.benchmarks import of_dataset
    of_dataset(name)  # a ValueError naming the benchmarks or the per-task form
    return name


def _folder(text: str) -> Path:
    from ..base.files import project_path
    path = project_path(text)
    if not path.is_dir():
        raise ValueError(f"no such folder {str(path)!r}")
    return path


def _non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise ValueError(f"expected an integer >= 0, got {text!r}")
    return value


def add_arguments(parser) -> None:
    """The options of `bench latency` (the dispatcher's --scale, --repeats, --threads, --json too)."""
    parser.add_argument("--batch", type=_option(lambda s: parse_counts(s, "--batch"), "--batch"),
                        default=[1, 50], help="batch sizes, e.g. 1,50 (default; 50 is MetaWorld's "
                                              "evaluation batch at lite)")
    parser.add_argument("--dataset", type=_option(_dataset, "--dataset"), default="metaworld",
                        help="whose sizes and checkpoints: metaworld (default), robosuite/lift, ...")
    parser.add_argument("--run-dir", type=_option(_folder, "--run-dir"), default=None,
                        help="run folder whose checkpoints to time (default runs/<scale>; "
                             "same-sized random weights where a checkpoint is missing)")
    parser.add_argument("--seed", type=_option(_non_negative, "--seed"), default=0,
                        help="stage seed of the teacher and student checkpoints")
    parser.add_argument("--warmup", type=_option(_non_negative, "--warmup"), default=3,
                        help="untimed rounds before the timed ones")
    parser.add_argument("--student", choices=STUDENTS, default=None,
                        help="which student design to time (student.STUDENTS; default: the "
                             "preset's DistillConfig.student); a checkpoint of another design is "
                             "refused, so time a design other than the run's with random weights "
                             "(--run-dir of a folder without its checkpoint)")


def bench(args) -> dict:
    """`bench latency` at the current thread count: the POLICIES at each --batch, with the
    checks, the speed-ups, per-control-step figures and the cost model's counts."""
    from ..sim.benchmarks import of_dataset
    from ..base.files import project_path

    record, _ = of_dataset(args.dataset)
    scale = args.scale
    # the dispatcher's --chunk / --action-dim resize the models (the paper's H = 16, say); no
    # checkpoint of the dataset fits them then, so every policy gets random weights
    resized = {k: v for k, v in (("chunk", getattr(args, "chunk", None)),
                                 ("action_dim", getattr(args, "action_dim", None))) if v is not None}
    flow_cfg = FlowConfig.at(scale, **{"chunk": record.chunk, "action_dim": record.action_dim, **resized})
    chosen = {"student": args.student} if getattr(args, "student", None) else {}
    il_cfg, d_cfg = record.config(ILConfig, scale), record.config(DistillConfig, scale, **chosen)
    run_dir = args.run_dir if args.run_dir is not None else project_path(f"runs/{scale}")
    folder = Path(run_dir) / "checkpoints"
    files = checkpoint_files(folder / "(resized: none fit)" if resized else folder, args.dataset, args.seed)
    policies = load_policies(flow_cfg, il_cfg, d_cfg, files, len(record.tasks), args.seed)
    obs, task = observation_batch(policies.teacher.encoder, max(args.batch), args.seed)
    diff = check_cached_inverse(policies.teacher, obs, task, args.seed)
    student_ok = check_student(policies.student, obs, task, policies.checkpoints.get("student"))
    r = {"scale": scale, "dataset": args.dataset, "chunk": flow_cfg.chunk, "threads": torch.get_num_threads(),
         "repeats": args.repeats, "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
         "student_design": d_cfg.student, "weights": ", ".join(f"{k} {v}" for k, v in policies.weights.items()),
         "run_dir": str(run_dir), **{f"params_{k}": v for k, v in policies.parameters().items()
                                       if k != "teacher_naive" and not k.startswith("jacobi")},
         "max_abs_diff_cached_naive": diff,
         "student_matches_checkpoint": student_ok["matches_checkpoint"] or "no checkpoint (random)"}
    rows = measure(policies, args.batch, args.repeats, args.warmup, il_cfg.temperature, args.seed)
    for row in rows:
        B, p = row["batch"], row["policy"]
        r[f"{p}_ms_b{B}"], r[f"{p}_iqr_ms_b{B}"] = row["median_ms"], row["iqr_ms"]
        if p in ("teacher_cached", "student"):
            r[f"{p}_ms_per_step_b{B}"] = row["per_step_ms"]
    for B, ratios in speedups(rows)[str(torch.get_num_threads())].items():
        r.update({f"{k}_b{B}": v for k, v in ratios.items()})
    costs = {"naive": teacher_cost(flow_cfg, "naive"), "cached": teacher_cost(flow_cfg, "cached"),
             "student": student_cost(flow_cfg, d_cfg)}
    for name, c in costs.items():
        r[f"layer_calls_{name}"], r[f"token_layers_{name}"] = c.layer_calls, c.token_layers
    return r
