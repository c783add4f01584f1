"""`python -m romanflow_lite.tools.report {reference,readme,tables,compare}`."""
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
    return ap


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
    return 0


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        if args.cmd == "reference":
            folder = save_reference(args.run_dir, args.root)
            update_readme(args.readme, args.root)
            print(f"reference: {folder}; {args.readme} regenerated. Commit both.")
        elif args.cmd == "readme":
            return _readme(args)
        elif args.cmd == "tables":
            print(run_report(load_run(args.run_dir)))
        else:
            return _compare(args)
    except (OSError, ValueError, KeyError) as e:  # a missing or damaged file: one line, not a traceback
        print(f"report: error: {e}", file=sys.stderr)
        return 1
    return 0
