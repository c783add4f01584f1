"""What the teacher's map z -> a looks like to a student, on one context at a time: two probes
of why the one-step students keep under half of the teacher's response to z (data/findings.md,
"The teacher's map from z to actions").

    python -m romanflow_lite.tools.z_map_probe taylor --run-dir runs/lite --dataset robosuite/lift --teacher il
    python -m romanflow_lite.tools.z_map_probe fixed --run-dir runs/lite --dataset robosuite/lift --teacher il \\
        --contexts 64 --latents 512 --steps 6000 --out probes/fixed_512.json

taylor: the teacher's first-order Taylor expansion at z = 0, a(0) + J(C) z (J by a finite
difference in float64), scored by `distill.z_response` against the exact inverse at the
deployment temperature: how far the map is from linear; and, along 8 random lines through
z = 0 per context, the largest step of the chunk over the median step (a map with jumps has a
large ratio), with the share of the teacher's z-variation in contexts at or above 5 and 20;
with `--probes`, each student_probe student's response to z in the contexts of each ratio band.

fixed: a fresh student of the preset's design fitted to the teacher's trajectories (eq. 15's
terms, lambda_s = lambda_a = 1) of `--latents` fixed latents on each of `--contexts` fixed
training contexts, and its z-response on fresh latents of those same contexts and on
validation contexts as it trains: whether a student can learn the z-map of contexts it is
trained on, and how many latents per context that takes.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from .. import distill, policies
from ..base.files import write_json
from ..config import DistillConfig, ILConfig
from ..run_folder import RunFolder
from ..student import make_student
from .jacobi_table import TEACHERS, add_teacher_argument, paired_actions, response_against_teacher


def taylor_actions(flow, z, context, eps: float = 1e-6):
    """a(0) + J(C) z, with J z = (a(eps z) - a(0)) / eps, in float64 (the flow is converted
    for the call and converted back)."""
    dtype = next(flow.parameters()).dtype
    f = flow.double()
    try:
        zd, cd = z.double(), context.double()
        a0 = f.inverse(torch.zeros_like(zd), cd).actions
        return (a0 + (f.inverse(eps * zd, cd).actions - a0) / eps).to(z.dtype)
    finally:
        flow.to(dtype)


def jump_ratio(chunks) -> float:
    """Chunks (points, H, d) along a line through z-space: the largest step between
    neighbouring points over the median step (1 for a straight, evenly traversed line)."""
    steps = (chunks[1:] - chunks[:-1]).flatten(1).norm(dim=1)
    return float(steps.max() / steps.median())


BUCKETS = {"under 5": (0, 5), "5 to 20": (5, 20), "20 and over": (20, np.inf)}  # jump ratio


def by_bucket(teacher, decode, obs, task, ratios, temperature: float, seed: int, latents: int = 16) -> dict:
    """The z-response (slope and explained pooled over every action dimension) of decode against
    the exact inverse in each jump-ratio bucket of contexts."""
    exact, approx = paired_actions(teacher, decode, obs, task, temperature, latents, seed)
    dev_t, dev_s = (x - x.mean(1, keepdim=True) for x in (exact, approx))
    out = {}
    for label, (lo, hi) in BUCKETS.items():
        m = torch.as_tensor((ratios >= lo) & (ratios < hi))
        if m.any():
            t, s = dev_t[m], dev_s[m]
            scale = t.pow(2).sum()
            out[label] = {"contexts": int(m.sum()), "slope": round(float((s * t).sum() / scale), 3),
                          "explained": round(float(1 - (s - t).pow(2).sum() / scale), 3)}
    return out


def taylor(teacher, obs, task, temperature: float, seed: int, students: dict | None = None,
           lines: int = 8, points: int = 101) -> dict:
    flow = teacher.flow
    H, d = flow.cfg.chunk, flow.cfg.action_dim
    out = {"taylor": response_against_teacher(teacher, lambda z, c: taylor_actions(flow, z, c), obs, task,
                                              temperature, 16, seed)}
    g = torch.Generator().manual_seed(seed + 1)
    t = torch.linspace(-1, 1, points)
    ratios, variation = [], []
    with torch.no_grad():
        context = teacher.encoder(obs, task)
        for ci in range(len(context)):
            lines_z = temperature * t[None, :, None, None] * torch.randn(lines, 1, H, d, generator=g)
            a = flow.inverse(lines_z.reshape(-1, H, d), context[ci:ci + 1].expand(lines * points, -1, -1)).actions
            a = a.reshape(lines, points, H, d)
            ratios.append(float(np.median([jump_ratio(a[k]) for k in range(lines)])))
            variation.append(float(((a - a.mean(1, keepdim=True)) ** 2).sum()))
    ratios, variation = np.array(ratios), np.array(variation)
    out["jump_ratio_quantiles_10_50_90"] = [round(float(q), 1) for q in np.quantile(ratios, [0.1, 0.5, 0.9])]
    out["share_of_variation_above"] = {str(k): round(float(variation[ratios >= k].sum() / variation.sum()), 3)
                                       for k in (5, 20)}
    out["students_by_jump_ratio"] = {label: by_bucket(teacher, decode, obs, task, ratios, temperature, seed + 3)
                                     for label, decode in (students or {}).items()}
    return out


def load_probe_students(teacher, folder: RunFolder, name: str, dirs: list[str]) -> dict:
    """student_probe output folders (student.pt, probe.json) as {folder name: decode(z, C)}."""
    out = {}
    for d in dirs:
        changes = json.loads((Path(d) / "probe.json").read_text())["changes"]
        st = distill.load_student(Path(d) / "student.pt", teacher, folder.config(DistillConfig, name, **changes))
        out[Path(d).name] = lambda z, c, st=st: st.student(z, c).actions
    return out


def fixed(teacher, train: dict, val: dict, cfg: DistillConfig, kind: str, latents: int, steps: int, lr: float,
          temperature: float, seed: int, batch: int = 256, reports: int = 6) -> list[dict]:
    """train, val: batches of windows (obs, task): the fixed training contexts and the validation ones."""
    flow = teacher.flow
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        c = teacher.encoder(train["obs"], train["task"]).repeat_interleave(latents, 0)
    z = temperature * torch.randn(len(c), flow.cfg.chunk, flow.cfg.action_dim, generator=g)
    with torch.no_grad():
        inv = flow.inverse(z, c)
    states, actions = distill.reverse_order(inv.states), inv.actions
    torch.manual_seed(seed)
    student = make_student(flow.cfg, cfg, kind)
    opt = torch.optim.Adam(student.parameters(), lr=lr)
    rows, start = [], time.perf_counter()
    every = max(1, steps // reports)
    for step in range(1, steps + 1):
        idx = torch.randint(0, len(c), (batch,), generator=g)
        target = distill.Trajectory(z=z[idx], states=[s[idx] for s in states], actions=actions[idx])
        loss, _, act = distill.trajectory_loss(student(z[idx], c[idx]), target, 1.0, 1.0)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(student.parameters(), cfg.grad_clip)
        opt.step()
        if step % every == 0 or step == steps:
            decode = lambda zz, cc: student(zz, cc).actions  # noqa: E731
            tr, va = (response_against_teacher(teacher, decode, b["obs"], b["task"], temperature, 16, seed + k)
                      for b, k in ((train, 11), (val, 12)))
            rows.append({"step": step, "s": round(time.perf_counter() - start), "loss": round(float(loss.detach()), 4),
                         "action_error": round(float(act.detach()), 4),
                         "train_contexts": {"slope": tr["slope"], "explained": tr["explained"]},
                         "val_contexts": {"slope": va["slope"], "explained": va["explained"]}})
            print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m romanflow_lite.tools.z_map_probe", description=__doc__.split("\n")[0])
    ap.add_argument("probe", choices=("taylor", "fixed"))
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--data-dir", default="data")
    ap.add_argument("--scale", default="lite")
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--seed", type=int, default=0)
    add_teacher_argument(ap)
    ap.add_argument("--contexts", type=int, default=64, help="contexts (fixed: training contexts)")
    ap.add_argument("--latents", type=int, default=512, help="fixed: latents per training context")
    ap.add_argument("--steps", type=int, default=1200)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--student", default="one_step")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--probes", nargs="*", default=[],
                    help="taylor: student_probe output folders whose students are scored per jump-ratio bucket")
    ap.add_argument("--out", help="write the result as JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    name = args.dataset
    folder = RunFolder("05", args.scale, args.seed, args.run_dir, args.data_dir, [name.split("/")[0]],
                       threads=args.threads)
    teacher = policies.load(folder, TEACHERS[args.teacher][0], name, args.seed)
    il_cfg = folder.config(ILConfig, name)
    data = folder.data(name, il_cfg.val_fraction)
    val = data.val.sample(min(len(data.val), args.contexts), np.random.default_rng(args.seed + 2))
    result = {"probe": args.probe, "dataset": name, "seed": args.seed, "teacher": args.teacher,
              "temperature": il_cfg.temperature}
    if args.probe == "taylor":
        students = load_probe_students(teacher, folder, name, args.probes)
        result.update(taylor(teacher, val["obs"], val["task"], il_cfg.temperature, args.seed + 2, students))
    else:
        train = data.train.sample(min(len(data.train), args.contexts), np.random.default_rng(args.seed + 5))
        cfg = folder.config(DistillConfig, name)
        result.update(latents=args.latents, steps=args.steps, lr=args.lr, student=args.student,
                      rows=fixed(teacher, train, val, cfg, args.student, args.latents, args.steps,
                                 args.lr, il_cfg.temperature, args.seed + 7))
    print(json.dumps({k: v for k, v in result.items() if k != "rows"}, indent=1))
    if args.out:
        write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
