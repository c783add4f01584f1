"""The Jacobi decoder of a trained NF-IQL teacher (or, with --teacher il, notebook 02's IL flow)
against its sweeps k: success, z-response and latency, the training-free points a student has
to beat on the speed-success plane.

    python -m romanflow_lite.tools.jacobi_table --run-dir runs/lite --dataset metaworld --seed 0 \\
        [--sweeps 1,2,4,H] [--episodes 4] [--repeats 30]

Per k (`jacobi.JacobiPolicy`, k = H is the exact inverse, the teacher itself):

    success      held-out episodes at the teacher's temperature, with the evaluation's layouts
                 and seeds (the first `--episodes` of each task; default: the preset's);
    z-response   `distill.z_response` of Jacobi-k against the exact inverse, on validation
                 contexts with the same K latents for both: slope 1 moves with z as the teacher;
    latency      median wall and thread-CPU ms per call at batch 1 and at the evaluation batch,
                 at one torch thread, the cached teacher timed in the same rounds.

Writes RUN_DIR/results/jacobi_<dataset>_s<seed>.json and prints the table.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from .. import distill, il, jacobi, policies, series
from ..base.files import write_json
from ..base.timer import time_calls
from ..config import EvalConfig, ILConfig
from ..run_folder import RunFolder
from ..sim import rollout
from .latency import evaluation_batch, observation_batch


# --teacher: the flow a probe decodes or distils, its checkpoint stem and its name in a table
TEACHERS = {"nfiql": (series.NFIQL, "the NF-IQL teacher"), "il": (series.IL_FLOW, "the IL flow")}


def add_teacher_argument(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--teacher", choices=sorted(TEACHERS), default="nfiql",
                    help="notebook 03's NF-IQL actor (default) or notebook 02's IL flow (there before 03 has run)")


def parse_sweeps(text: str, chunk: int) -> list[int]:
    out = []
    for part in text.split(","):
        part = part.strip()
        k = chunk if part in ("H", "h") else int(part)
        if not 1 <= k <= chunk:
            raise ValueError(f"--sweeps: {part!r}: each k must be in 1..H={chunk} (or H)")
        out.append(k)
    return sorted(set(out))


def paired_actions(teacher, decode, obs, task, temperature: float, latents: int, seed: int):
    """(exact, approx), each (contexts, latents, H, d): the teacher's exact inverse and
    `decode(z, context) -> actions` on the same contexts (obs, task) repeated `latents` times and
    the same z ~ N(0, T^2 I)."""
    f = teacher.flow_cfg
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        ctx = teacher.encoder(obs, task).repeat_interleave(latents, 0)
        z = temperature * torch.randn(len(ctx), f.chunk, f.action_dim, generator=g)
        shape = (-1, latents, f.chunk, f.action_dim)
        return teacher.flow.inverse(z, ctx).actions.reshape(shape), decode(z, ctx).reshape(shape)


def response_against_teacher(teacher, decode, obs, task, temperature: float, latents: int, seed: int) -> dict:
    """distill.z_response of `decode(z, context) -> actions` against the teacher's exact inverse
    (`paired_actions`)."""
    exact, approx = paired_actions(teacher, decode, obs, task, temperature, latents, seed)
    return {k: [round(float(x), 4) for x in v] for k, v in distill.z_response(exact, approx).items()}


def z_response_of(teacher, sweeps: int, obs, task, temperature: float, latents: int, seed: int) -> dict:
    """z_response of Jacobi-`sweeps` against the exact inverse, same contexts and latents."""
    return response_against_teacher(teacher, lambda z, c: jacobi.jacobi_inverse(teacher.flow, z, c, sweeps).actions,
                                    obs, task, temperature, latents, seed)


def latency(teacher, sweeps: list[int], batches: list[int], repeats: int, temperature: float) -> list[dict]:
    """Median ms per call (wall and thread CPU) of the cached teacher and each Jacobi-k."""
    rows = []
    for B in batches:
        obs, task = observation_batch(teacher.encoder, B)
        calls = {"teacher_cached": lambda: teacher.act(obs, task, temperature=temperature,
                                                       generator=torch.Generator().manual_seed(0))}
        for k in sweeps:
            p = jacobi.JacobiPolicy(teacher, k)
            calls[f"jacobi_{k}"] = (lambda p=p: p.act(obs, task, temperature=temperature,
                                                      generator=torch.Generator().manual_seed(0)))
        for clock_name, clock in (("wall", time.perf_counter), ("cpu", time.thread_time)):
            for name, t in time_calls(calls, repeats, warmup=3, clock=clock).items():
                rows.append(dict(policy=name, batch=B, clock=clock_name, median_ms=t["median_ms"],
                                 threads=torch.get_num_threads()))
    return rows


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m romanflow_lite.tools.jacobi_table", description=__doc__.split("\n")[0])
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--data-dir", default="data")
    ap.add_argument("--scale", default="lite")
    ap.add_argument("--dataset", required=True, help="metaworld, robosuite/can, ...")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sweeps", default="1,2,4,H")
    ap.add_argument("--episodes", type=int, help="episodes per task (default: the preset's)")
    ap.add_argument("--first-layout", type=int,
                    help="layouts first..first+episodes-1 for every task instead of the held-out ones "
                         "(robosuite: ids that no dataset episode uses, e.g. 20000 (the lite datasets use 10000 "
                         "to 10599), to choose settings without touching the evaluation placements)")
    ap.add_argument("--contexts", type=int, default=64)
    ap.add_argument("--latents", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--no-rollouts", action="store_true", help="z-response and latency only")
    add_teacher_argument(ap)
    args = ap.parse_args(argv)

    folder = RunFolder("05", args.scale, args.seed, args.run_dir, args.data_dir,
                       [args.dataset.split("/")[0]], threads=1)
    name = args.dataset
    stem = TEACHERS[args.teacher][0]
    teacher = policies.load(folder, stem, name, args.seed)
    H = teacher.flow_cfg.chunk
    sweeps = parse_sweeps(args.sweeps, H)
    temperature = folder.config(ILConfig, name).temperature
    data = folder.data(name, folder.config(ILConfig, name).val_fraction)
    vb = data.val.sample(min(len(data.val), args.contexts), np.random.default_rng(args.seed + 2))
    table = {"dataset": name, "seed": args.seed, "teacher": stem, "scale": args.scale, "temperature": temperature, "H": H,
             "threads": 1, "layouts": "held-out" if args.first_layout is None else f"from {args.first_layout}",
             "rows": {}}
    cfg = folder.config(EvalConfig, name)
    episodes = args.episodes or cfg.episodes_per_task
    tasks = folder.dataset(name).tasks
    for k in sweeps:
        row = {"z_response": z_response_of(teacher, k, vb["obs"], vb["task"], temperature, args.latents,
                                           args.seed + 2)}
        if not args.no_rollouts:
            torch.set_num_threads(2)  # the rollouts: the evaluation's own thread count
            goal_ids = None if args.first_layout is None else list(range(args.first_layout, args.first_layout + episodes))
            run = rollout.evaluate(il.policy_fn(jacobi.JacobiPolicy(teacher, k), temperature, args.seed), tasks,
                                   episodes, goal_ids=goal_ids, seed=args.seed, chunk=H, max_envs=cfg.max_envs,
                                   max_steps=cfg.max_steps)
            torch.set_num_threads(1)
            s, n = (sum(c[x] for c in run.counts.values()) for x in ("successes", "episodes"))
            row.update(successes=s, episodes=n, per_task=run.counts, wall_s=round(run.wall_s, 1))
        table["rows"][str(k)] = row
        print(f"k={k}: slope {row['z_response']['slope']}" +
              (f", success {row['successes']}/{row['episodes']}" if "successes" in row else ""), flush=True)
    batches = [1, evaluation_batch(len(tasks), cfg.episodes_per_task, cfg.max_envs)]
    table["latency"] = latency(teacher, sweeps, batches, args.repeats, temperature)
    own = "" if args.teacher == "nfiql" else f"_{args.teacher}"  # an IL table does not overwrite the teacher's
    write_json(folder.paths.results / f"jacobi_{name.replace('/', '_')}_s{args.seed}{own}.json", table)
    print(markdown(table))
    return table


def markdown(table: dict) -> str:
    lat = {(r["policy"], r["batch"], r["clock"]): r["median_ms"] for r in table["latency"]}
    batches = sorted({r["batch"] for r in table["latency"]})
    head = ("| k | success | z-response slope per dim (min) | " +
            " | ".join(f"ms, batch {b} (cpu)" for b in batches) + " |")
    of = {stem: label for stem, label in TEACHERS.values()}[table.get("teacher", series.NFIQL)]
    lines = [f"Jacobi decoder of {of}, {table['dataset']} seed {table['seed']}, T = {table['temperature']}, "
             f"H = {table['H']}, 1 thread", "", head, "|" + "---|" * (3 + len(batches))]
    for k, row in table["rows"].items():
        slope = row["z_response"]["slope"]
        succ = f"{row['successes']}/{row['episodes']}" if "successes" in row else "-"
        lines.append(f"| {k}{' (exact)' if int(k) == table['H'] else ''} | {succ} | "
                     f"{' '.join(f'{x:.2f}' for x in slope)} ({min(slope):.2f}) | " +
                     " | ".join(f"{lat.get((f'jacobi_{k}', b, 'cpu'), float('nan')):.1f}" for b in batches) + " |")
    lines.append("| cached teacher | | | " + " | ".join(
        f"{lat.get(('teacher_cached', b, 'cpu'), float('nan')):.1f}" for b in batches) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
