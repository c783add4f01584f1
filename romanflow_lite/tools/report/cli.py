"""`python -m romanflow_lite.tools.report {reference,readme,tables,compare,times}`."""
from __future__ import annotations

import argparse
import sys

from .compare import compare_reference, comparison_table
from .document import run_report
from .load import load_run, run_scale
from .readme import README, update_readme
from .reference import REFERENCE_ROOT, load_reference, reference_scales, save_reference


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m romanflow_lite.tools.report",
                                 description="Results report, reference run and README section.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("reference", help="copy a finished run's results into data/reference/<scale>/<benchmarks>/, "
                                         "then regenerate the README's Results section")
    r.add_argument("--run-dir", required=True)
    r.add_argument("--root", default=str(REFERENCE_ROOT))
    r.add_argument("--readme", default=str(README))
    m = sub.add_parser("readme", help="regenerate the README's Results section from data/reference/")
    m.add_argument("--check", action="store_true", help="exit 1 if the README is not up to date")
    m.add_argument("--root", default=str(REFERENCE_ROOT))
    m.add_argument("--readme", default=str(README))
    t = sub.add_parser("tables", help="print a run's report")
    t.add_argument("--run-dir", required=True)
    c = sub.add_parser("compare", help="a run's cells against the reference of its scale")
    c.add_argument("--run-dir", required=True)
    c.add_argument("--root", default=str(REFERENCE_ROOT))
    w = sub.add_parser("times", help="rewrite each notebook's Time line and the README's time column from "
                                     "the recorded runs (data/reference/)")
    w.add_argument("--record", choices=("smoke", "reference"),
                   help="first store this run's wall times: a smoke run, or a lite run in reference mode")
    w.add_argument("--run-dir", help="the run folder --record reads")
    w.add_argument("--check", action="store_true", help="exit 1 if a Time line or the README column is stale")
    w.add_argument("--root", default=str(REFERENCE_ROOT))
    w.add_argument("--readme", default=str(README))
    return ap


def _times(args) -> int:
    from pathlib import Path

    from . import times as tm
    if args.record:
        if not args.run_dir:
            raise ValueError("times --record needs --run-dir")
        print(f"recorded {args.record}: {tm.record(args.record, args.run_dir, args.root)['notebooks']}")
    recorded = tm.recorded_times(args.root)
    readme = Path(args.readme)
    new_readme = tm.readme_table(readme.read_text(), recorded)
    if args.check:
        stale = tm.stale_notebooks(recorded) + (["README.md"] if new_readme != readme.read_text() else [])
        if stale:
            print(f"stale Time lines: {', '.join(stale)}; run python -m romanflow_lite.tools.report times")
            return 1
        print("Time lines up to date")
        return 0
    changed = tm.update_notebooks(recorded)
    if new_readme != readme.read_text():
        readme.write_text(new_readme)
        changed.append("README.md")
    print(f"rewritten: {', '.join(changed) or 'nothing (up to date)'}")
    return 0


def _readme(args) -> int:
    changed = update_readme(args.readme, args.root, check=args.check)
    if args.check and changed:
        print(f"{args.readme}: the Results section is stale; run python -m romanflow_lite.tools.report readme")
        return 1
    print(f"{args.readme}: {'regenerated' if changed else 'up to date'}")
    return 0


def _compare(args) -> int:
    run = load_run(args.run_dir)
    scale = run_scale(run)
    if scale is None or scale not in reference_scales(args.root):
        print(f"no reference run for scale {scale} under {args.root}")
        return 1
    comparison = compare_reference(run, load_reference(scale, args.root))
    print(comparison_table(comparison) or "no cells in common")
    print("".join(f"- {n}\n" for n in comparison["notes"]), end="")
    flagged = sum(r["outside"] for r in comparison["rows"])
    print(f"{flagged} of {len(comparison['rows'])} cells outside their 95% interval")
    print(episode_identity_report(args.run_dir, scale, args.root))
    return 0


def episode_identity_report(run_dir, scale: str, root) -> str:
    """Episode by episode, each results key's evaluation log against the reference's."""
    from pathlib import Path

    from ...base.files import read_json
    from . import replay
    from .reference import reference_parts
    parts, lines = reference_parts(scale, root), []
    for log_path in sorted((Path(run_dir) / "results").glob("*_eval_log.json")):
        key = log_path.name[: -len("_eval_log.json")]
        check = replay.episode_identity(read_json(log_path), replay.reference_eval_log(parts, key))
        if check["compared"]:
            lines.append(f"- {key}: {replay.identity_line(check)}")
    return ("episodes against the reference's evaluation logs:\n" + "\n".join(lines)) if lines else \
        "episodes: no evaluation of this run has per-episode outcomes the reference also has"


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        if args.cmd == "reference":
            folder = save_reference(args.run_dir, args.root)
            update_readme(args.readme, args.root)
            print(f"reference: {folder}; {args.readme} regenerated. Commit both.")
        elif args.cmd == "readme":
            return _readme(args)
        elif args.cmd == "times":
            return _times(args)
        elif args.cmd == "tables":
            print(run_report(load_run(args.run_dir)))
        else:
            return _compare(args)
    except (OSError, ValueError, KeyError) as e:  # a missing or damaged file: one line, not a traceback
        print(f"report: error: {e}", file=sys.stderr)
        return 1
    return 0
