"""Micro-benchmarks: `python -m romanflow_lite.tools.bench flow|latency|train|eval [--scale lite] [--repeats N]`.

A small dispatcher: BENCHES maps a sub-command name to a function(args) -> dict of figures.
Every timing is the median over `repeats` calls after warm-up calls, with the torch thread
count stated (the README's Benchmark section). By default each bench runs twice, at 1 thread and at
torch's default count (this machine's cores), one column each: on a small CPU the cached
inverse's ratio to the naive one depends on it, because the naive path's larger products
use a second core better than the cached path's one-token steps do.

`eval` is the exception: whole evaluations, not repeated calls (`--repeats` is unused), at the
torch thread count the process has unless --threads is given. It evaluates one policy (an
untrained AR-NF of the scale's size sampled at the scale's temperature, or --checkpoint's IL
flow) on the scale's EvalConfig once per --workers count, the envs stepped in that many worker
processes (`sim/env_processes.py`), and prints per count the episodes, env steps, wall seconds,
episodes and env steps per second and the speed-up over the first count; it stops with an error
if any episode ends differently under another count.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import torch
from tqdm.auto import tqdm

from ..config import SCALES, FlowConfig
from . import latency, train_bench
from ..base.files import write_json
from ..base.timer import median_ms, time_calls


def bench_flow(args) -> dict:
    """Size, training step, log-prob throughput and inverse latency (cached vs naive)."""
    from ..flow import ARFlow  # the model is only imported by the sub-command that needs it

    torch.manual_seed(0)
    overrides = {k: v for k, v in (("chunk", args.chunk), ("action_dim", args.action_dim))
                 if v is not None}
    cfg = FlowConfig.at(args.scale, **overrides)
    flow = ARFlow(cfg)
    # random (not zero) output heads, so the timed flow is a generic one, not the identity
    for block in flow.blocks:
        torch.nn.init.normal_(block.head.weight, std=0.02)

    def batch(B):
        return (torch.rand(B, cfg.chunk, cfg.action_dim) * 2 - 1,
                torch.randn(B, cfg.n_context, cfg.context_dim))

    r = {"scale": args.scale, "chunk": cfg.chunk, "action_dim": cfg.action_dim,
         "threads": torch.get_num_threads(), "repeats": args.repeats,
         "params": sum(p.numel() for p in flow.parameters())}

    progress = tqdm(total=4, desc="bench flow", leave=False)
    opt = torch.optim.Adam(flow.parameters(), lr=1e-4)
    a, c = batch(256)

    def train_step():
        loss = -flow(a, c, noise=True).log_prob.mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    r["train_step_ms_b256"] = median_ms(train_step, args.repeats)
    progress.update()

    a, c = batch(1024)
    with torch.inference_mode():
        ms = median_ms(lambda: flow.log_prob(a, c), args.repeats)
    r["log_prob_samples_per_s_b1024"] = 1024 / (ms / 1e3)
    progress.update()

    for B in (1, 64):
        _, c = batch(B)
        z = torch.randn(B, cfg.chunk, cfg.action_dim)
        with torch.inference_mode():
            # a speed-up only counts between correct paths: they must give the same chunk
            diff = flow.inverse(z, c, "fast").actions - flow.inverse(z, c, "naive").actions
            r[f"max_abs_diff_cached_naive_b{B}"] = diff.abs().max().item()
            t = time_calls({"cached": lambda: flow.inverse(z, c, "fast"),
                            "naive": lambda: flow.inverse(z, c, "naive")}, args.repeats)
        for name, timing in t.items():
            r[f"inverse_{name}_ms_b{B}"] = timing["median_ms"]
        r[f"speedup_cached_over_naive_b{B}"] = r[f"inverse_naive_ms_b{B}"] / r[
            f"inverse_cached_ms_b{B}"]
        progress.update()
    progress.close()
    return r


# ----------------------------------------------------------------------------- bench eval

def add_eval_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `bench eval` (the dispatcher's --scale, --threads, --json too)."""
    parser.add_argument("--benchmark", type=latency._option(_eval_target, "--benchmark"), default="robosuite",
                        help="robosuite (default: the scale's first robosuite dataset, lift), metaworld, "
                             "or a dataset such as robosuite/can")
    parser.add_argument("--workers", type=latency._option(lambda s: latency.parse_counts(s, "--workers"),
                                                          "--workers"), default=None,
                        help="env worker counts to compare, e.g. 1,2 (default: 1 and eval_workers(): "
                             "$ROMANFLOW_EVAL_WORKERS or the CPUs)")
    parser.add_argument("--episodes-per-task", type=latency._option(lambda s: latency.parse_counts(
        s, "--episodes-per-task")[0], "--episodes-per-task"), default=None,
                        help="episodes per task (default: the scale's EvalConfig)")
    parser.add_argument("--data-dir", default="data",
                        help="the data folder: datasets are read from DIR/<scale>/ (notebook 00's)")
    parser.add_argument("--checkpoint", default=None,
                        help="a trained IL flow checkpoint of the dataset (notebook 02) instead of an "
                             "untrained AR-NF")
    parser.add_argument("--seed", type=latency._option(latency._non_negative, "--seed"), default=0,
                        help="evaluation seed (and the untrained flow's weights)")


def _eval_target(text: str) -> str:
    from ..sim.benchmarks import benchmark, of_dataset
    if "/" in text:
        of_dataset(text)  # a ValueError naming the per-task form
    else:
        benchmark(text)
    return text


def eval_dataset(target: str, scale: str) -> str:
    """A --benchmark value -> its dataset: itself, or a per-task benchmark's first dataset at `scale`."""
    from ..config import CollectConfig
    from ..sim.benchmarks import benchmark

    if "/" in target:
        return target
    record = benchmark(target)
    tasks = [record.canonical(t) for t in record.config(CollectConfig, scale).tasks] or list(record.tasks)
    return record.dataset_names(tasks)[0]


def eval_policy(name: str, scale: str, data_dir, checkpoint=None, seed: int = 0):
    """(model, tasks, what) for dataset `name`: an untrained AR-NF of the scale's FlowConfig
    (built as notebook 02 builds it, with the dataset's state normalisation), or `checkpoint`'s
    IL flow."""
    from .. import il
    from ..base.files import project_path
    from ..config import ILConfig
    from ..datasets import load_dataset
    from ..prepare import prepare
    from ..sim import collect
    from ..sim.benchmarks import of_dataset

    record, task = of_dataset(name)
    dataset = load_dataset(collect.existing_dataset(data_dir, scale, name), progress=False)
    il_cfg = record.config(ILConfig, scale, task=task)
    data = prepare(dataset, record, il_cfg.val_fraction, seed)
    flow_cfg = FlowConfig.at(scale, chunk=record.chunk, action_dim=record.action_dim)
    if checkpoint is None:
        return il.build_policy("flow", data, flow_cfg, il_cfg, seed).eval(), dataset.tasks, "untrained AR-NF"
    model = il.load_policy("flow", data, flow_cfg, il_cfg, project_path(checkpoint))
    return model, dataset.tasks, f"IL flow {Path(checkpoint).name}"


def compare_workers(make_policy: Callable, tasks: Sequence[str], episodes_per_task: int, cfg, chunk: int,
                    workers: Sequence[int], seed: int = 0, progress: bool = True) -> tuple[dict, dict]:
    """Evaluate `make_policy()` (a fresh policy, same seed, each time) on EvalConfig `cfg`'s pool
    once per worker count: (flat report, {workers: EvalRun}). Building the pool is timed apart
    (build_s); the rates are the evaluation loop's (EvalRun.wall_s)."""
    from ..sim import rollout

    workers = list(dict.fromkeys(workers))
    report = {"tasks": len(tasks), "episodes_per_task": episodes_per_task, "max_envs": cfg.max_envs,
              "max_steps": cfg.max_steps, "chunk": chunk, "workers": ",".join(map(str, workers))}
    runs = {}
    for w in tqdm(workers, desc="bench eval", leave=False, disable=not progress):
        t0 = time.perf_counter()
        envs = rollout.make_env_pool(tasks, episodes_per_task, cfg.max_envs, workers=w)
        built = time.perf_counter() - t0
        try:
            run = rollout.evaluate(make_policy(), tasks, episodes_per_task, seed=seed, chunk=chunk,
                                   max_envs=cfg.max_envs, envs=envs, max_steps=cfg.max_steps,
                                   progress=progress)
        finally:
            rollout.close_pool(envs)
        runs[w] = run
        n = len(run.episodes)
        report.update({f"w{w}_processes": getattr(envs, "workers", 1), f"w{w}_build_s": built,
                       f"w{w}_episodes": n, f"w{w}_env_steps": run.env_steps, f"w{w}_wall_s": run.wall_s,
                       f"w{w}_episodes_per_s": n / run.wall_s,
                       f"w{w}_env_steps_per_s": run.env_steps / run.wall_s,
                       f"w{w}_speedup_over_w{workers[0]}": runs[workers[0]].wall_s / run.wall_s})
    report["first_difference"] = first_difference(runs)
    report["outcomes_identical"] = not report["first_difference"]
    return report, runs


def first_difference(runs: dict) -> str:
    """Where the runs {workers: EvalRun} first disagree on an episode or a total; "" if nowhere."""
    (w0, base), *rest = runs.items()
    for w, run in rest:
        for a, b in zip(base.episodes, run.episodes):
            if a != b:
                return f"workers {w0} and {w}: episode {a} against {b}"
        for key in ("counts", "env_steps", "policy_calls"):
            if getattr(base, key) != getattr(run, key):
                return f"workers {w0} and {w}: {key} {getattr(base, key)} against {getattr(run, key)}"
        if len(base.episodes) != len(run.episodes):
            return f"workers {w0} and {w}: {len(base.episodes)} against {len(run.episodes)} episodes"
    return ""


def bench_eval(args) -> dict:
    """`bench eval` at the current thread count: the same evaluation at each --workers count."""
    from .. import il
    from ..config import EvalConfig, ILConfig
    from ..sim import rollout
    from ..sim.benchmarks import of_dataset
    from ..sim.env_processes import eval_workers, usable_cpus

    if getattr(args, "chunk", None) is not None or getattr(args, "action_dim", None) is not None:
        raise ValueError("bench eval: --chunk and --action-dim do not apply (the benchmark's H and d)")
    name = eval_dataset(args.benchmark, args.scale)
    record, task = of_dataset(name)
    cfg = record.config(EvalConfig, args.scale, task=task)
    model, tasks, what = eval_policy(name, args.scale, args.data_dir, args.checkpoint, args.seed)
    temperature = ILConfig.at(args.scale).temperature  # the runs' default (RunFolder.temperature)
    episodes = args.episodes_per_task or cfg.episodes_per_task
    n_envs = len(tasks) * rollout.envs_per_task(len(tasks), episodes, cfg.max_envs)
    workers = args.workers or sorted({1, eval_workers(n_envs)})
    report, _ = compare_workers(lambda: il.policy_fn(model, temperature, args.seed), tasks, episodes, cfg,
                                record.chunk, workers, args.seed)
    if not report["outcomes_identical"]:
        raise RuntimeError(f"bench eval: the episodes differ between worker counts: "
                           f"{report['first_difference']}")
    return {"scale": args.scale, "dataset": name, "policy": what, "temperature": temperature,
            "seed": args.seed, "threads": torch.get_num_threads(), "cpus": usable_cpus(), **report}


BENCHES: dict[str, Callable] = {"flow": bench_flow, "latency": latency.bench,
                                "train": train_bench.bench, "eval": bench_eval}
# options only one bench takes (e.g. latency's --batch): bench name -> adds them to the parser
BENCH_OPTIONS: dict[str, Callable[[argparse.ArgumentParser], None]] = {
    "latency": latency.add_arguments, "train": train_bench.add_arguments, "eval": add_eval_arguments}
# benches that run once, at the process's torch thread count, unless --threads is given
AT_PROCESS_THREADS = {"eval"}


def thread_counts(text: str | None) -> list[int]:
    """--threads "1,2" -> [1, 2]; None -> 1 and torch's default count (once if that is 1)."""
    if text is None:
        return sorted({1, torch.get_num_threads()})
    return latency.parse_counts(text, "--threads")


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(prog="python -m romanflow_lite.tools.bench",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("bench", choices=sorted(BENCHES), help="what to benchmark")
    parser.add_argument("--scale", default="lite", choices=SCALES)
    parser.add_argument("--repeats", type=int, default=20, help="timed calls per figure")
    parser.add_argument("--chunk", type=int, default=None, help="override FlowConfig.chunk H")
    parser.add_argument("--action-dim", type=int, default=None,
                        help="override FlowConfig.action_dim d")
    parser.add_argument("--threads", default=None,
                        help="torch thread counts to run at, e.g. 1,2 (default: 1 and torch's "
                             "default count)")
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    argv = sys.argv[1:] if argv is None else list(argv)
    named = next((a for a in argv if a in BENCHES), None)  # the sub-command, before parsing
    if named in BENCH_OPTIONS:
        BENCH_OPTIONS[named](parser)
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    try:
        if args.threads is None and args.bench in AT_PROCESS_THREADS:
            counts = [torch.get_num_threads()]
        else:
            counts = thread_counts(args.threads)
    except ValueError as err:
        parser.error(str(err))
    default = torch.get_num_threads()
    results = []
    try:
        for n in counts:
            torch.set_num_threads(n)
            results.append(BENCHES[args.bench](args))
    finally:
        torch.set_num_threads(default)
    keys = list(dict.fromkeys(k for r in results for k in r))
    width = max(map(len, keys))

    def shown(value):
        return f"{value:.3g}" if isinstance(value, float) else str(value)
    for key in keys:
        print(f"{key:<{width}}  " + "  ".join(f"{shown(r.get(key, '-')):>10}" for r in results))
    if args.json:
        write_json(args.json, results)
    return results


if __name__ == "__main__":
    main()
