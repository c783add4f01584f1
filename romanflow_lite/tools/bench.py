"""Micro-benchmarks: `python -m romanflow_lite.tools.bench flow|latency|train [--scale lite] [--repeats N]`.

A small dispatcher: BENCHES maps a sub-command name to a function(args) -> dict of figures.
Every timing is the median over `repeats` calls after warm-up calls, with the torch thread
count stated (the README's Benchmark section). By default each bench runs twice, at 1 thread and at
torch's default count (this machine's cores), one column each: on a small CPU the cached
inverse's ratio to the naive one depends on it, because the naive path's larger products
use a second core better than the cached path's one-token steps do.
"""
from __future__ import annotations

import argparse
import sys
from typing import Callable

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


BENCHES: dict[str, Callable] = {"flow": bench_flow, "latency": latency.bench,
                                "train": train_bench.bench}
# options only one bench takes (e.g. latency's --batch): bench name -> adds them to the parser
BENCH_OPTIONS: dict[str, Callable[[argparse.ArgumentParser], None]] = {
    "latency": latency.add_arguments, "train": train_bench.add_arguments}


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
