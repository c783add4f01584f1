"""One distillation run against a run folder's NF-IQL teacher, with any DistillConfig changes,
scored as notebook 05 scores its student: success at z = 0 and at the teacher's temperature, and
the z-response per action dimension; for choosing a student design on training-range layouts
without touching the evaluation's.

    python -m romanflow_lite.tools.student_probe --run-dir runs/lite --dataset robosuite/can \\
        --seed 0 --set student=affine prior_latents=4 lambda_dev=1 --episodes 40 --first-layout 20000 \\
        --out probes/can_affine

The student's checkpoint goes to OUT/student.pt (a rerun with the same settings resumes or
returns at once), the scores to OUT/probe.json. The teacher is scored in the same run on the
same layouts, so each row is a student/teacher pair. `--teacher il` distils notebook 02's IL flow
instead (the network NF-IQL starts from, there before notebook 03 has run); `--no-rollouts`
keeps the z-response only.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .. import distill, il, policies, trainer
from ..base.files import write_json
from ..config import DistillConfig, EvalConfig, ILConfig
from ..run_folder import RunFolder
from ..sim import rollout
from .jacobi_table import TEACHERS, add_teacher_argument, response_against_teacher


def parse_changes(items: list[str]) -> dict:
    """NAME=VALUE pairs, each VALUE JSON (a bare word is a string): the DistillConfig changes."""
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in DistillConfig.__dataclass_fields__:
            raise ValueError(f"--set {item!r}: expected NAME=VALUE with NAME a DistillConfig field "
                             f"({', '.join(DistillConfig.__dataclass_fields__)})")
        try:
            out[name] = json.loads(value)
        except json.JSONDecodeError:
            out[name] = value
    return out


def score(policy_fn, tasks, episodes, goal_ids, seed, cfg, chunk) -> dict:
    run = rollout.evaluate(policy_fn, tasks, episodes, goal_ids=goal_ids, seed=seed, chunk=chunk,
                           max_envs=cfg.max_envs, max_steps=cfg.max_steps)
    s, n = (sum(c[k] for c in run.counts.values()) for k in ("successes", "episodes"))
    return {"successes": s, "episodes": n, "per_task": run.counts, "outcomes": rollout.outcomes(run)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m romanflow_lite.tools.student_probe", description=__doc__.split("\n")[0])
    ap.add_argument("--run-dir", required=True, help="the run folder holding the teacher (notebook 03's, or 02's with --teacher il)")
    ap.add_argument("--data-dir", default="data")
    ap.add_argument("--scale", default="lite")
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE", help="DistillConfig changes")
    ap.add_argument("--episodes", type=int, help="episodes per task (default: the preset's)")
    ap.add_argument("--first-layout", type=int, help="layouts first.. for every task (see jacobi_table)")
    ap.add_argument("--out", required=True, help="folder for the student's checkpoint and probe.json")
    ap.add_argument("--threads", type=int, default=2)
    add_teacher_argument(ap)
    ap.add_argument("--no-rollouts", action="store_true", help="the z-response only")
    args = ap.parse_args(argv)

    name = args.dataset
    folder = RunFolder("05", args.scale, args.seed, args.run_dir, args.data_dir, [name.split("/")[0]],
                       threads=args.threads)
    cfg = folder.config(DistillConfig, name, **parse_changes(args.set))
    stem = TEACHERS[args.teacher][0]
    teacher = policies.load(folder, stem, name, args.seed)
    il_cfg = folder.config(ILConfig, name)
    temperature = il_cfg.temperature
    data = folder.data(name, il_cfg.val_fraction)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    learner = distill.Distiller(teacher, distill.build_student(teacher, cfg, args.seed), cfg)
    history = trainer.fit(learner, data.train, out / "student.pt", seed=args.seed, desc=f"probe {name}",
                          inputs=folder.inputs(name, teacher=folder.upstream(stem, name, args.seed)))
    student = distill.load_student(out / "student.pt", teacher, cfg)

    ev = folder.config(EvalConfig, name)
    episodes = args.episodes or ev.episodes_per_task
    goal_ids = None if args.first_layout is None else list(range(args.first_layout, args.first_layout + episodes))
    tasks, H = folder.dataset(name).tasks, teacher.flow_cfg.chunk
    vb = data.val.sample(min(len(data.val), 64), np.random.default_rng(args.seed + 2))
    result = {"dataset": name, "seed": args.seed, "teacher": stem, "changes": parse_changes(args.set),
              "temperature": temperature,
              "layouts": "held-out" if args.first_layout is None else f"from {args.first_layout}",
              "final_loss": {k: float(history[k][-1]) for k in history if k != "step" and history[k]},
              "z_response": response_against_teacher(teacher, lambda z, c: student.student(z, c).actions,
                                                     vb["obs"], vb["task"], temperature, 16, args.seed + 2),
              "rows": {}}
    rows = {"teacher": (teacher, temperature), "student z=0": (student, 0.0),
            f"student T={temperature:g}": (student, temperature)}
    for label, (model, temp) in ({} if args.no_rollouts else rows).items():
        result["rows"][label] = score(il.policy_fn(model, temp, args.seed), tasks, episodes, goal_ids,
                                      args.seed, ev, H)
        r = result["rows"][label]
        print(f"{name} {label}: {r['successes']}/{r['episodes']}", flush=True)
    t = result["rows"].get("teacher", {}).get("successes")
    for label in list(result["rows"])[1:]:
        result["rows"][label]["ratio_to_teacher"] = (result["rows"][label]["successes"] / t) if t else None
    print("z-response slope per dim:", result["z_response"]["slope"])
    write_json(out / "probe.json", result)
    return result


if __name__ == "__main__":
    main()
