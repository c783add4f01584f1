"""The command line: `python -m romanflow_lite.tools.pipeline` (see __main__.py).

    python -m romanflow_lite.tools.pipeline --scale smoke|lite|full [--only 00,01] [--run-dir DIR]
                                            [--data-dir DIR] [--seed N] [--force | --fresh]
                                            [--jobs N] [--option NAME=VALUE ...]
                                            [--executor local|slurm] [--partition P] [--cpus N]
                                            [--mem-gb G] [--time-min M]

`--option` sets the run options (`run_options.RunOptions`: which seeds, baselines on or
off, keep already evaluated rows), the operations knobs that are not notebook parameters. Each
value is JSON of the option's kind (true/false, a list of seeds or names), checked with the
data folder before any notebook runs: a mistyped one is a request error (exit 2).

Faults end in one line `pipeline: error: ...` naming the notebook, the cell (when known) and the
cause, with an exit status a script can test (EXIT_* in errors.py, listed in EPILOG). SIGTERM,
like SIGINT, stops the running kernel.
"""
from __future__ import annotations

import argparse
import signal
import sys

from ...config import SCALES, check_scale
from .errors import EXIT_INTERRUPTED, EXIT_OK, EXIT_REQUEST, PipelineError
from .request import parse_options
from .schedule import run_pipeline
from .worker import WORKER_FLAG, worker_main

EPILOG = """\
skipping: a notebook is skipped when its outputs exist and its stamp matches: scale, seed, data
  folder, --option values, notebook source, the presets resolved at the scale (config.py and
  sim/benchmarks.py), and the sha256 of what it reads (its declared inputs in
  romanflow_lite/series.py: the datasets, 02's checkpoints for 03). New data reruns the
  notebooks that read it, and what reads their new outputs; unrelated notebooks stay skipped.
--force   re-executes the selected notebooks; training is resumable and deterministic, so finished
          checkpoints are reused unless their recorded inputs changed.
--fresh   deletes the selected notebooks' checkpoints (RUN_DIR/checkpoints/<NN>_*) first, then
          re-executes them: everything retrains.

exit status:
  0    every selected notebook is done
  1    a notebook failed (a cell raised, or its declared outputs are missing)
  2    bad request (unknown scale or option, --only naming nothing, a run folder in use, ...)
  3    disk full (in a cell, or writing the executed notebook, timings.json or a stamp)
  4    the kernel died (killed by a signal; SIGKILL usually means out of memory)
  130  interrupted (Ctrl-C or SIGTERM); the kernel is stopped, timings.json says "interrupted"
"""


def _interrupt(signum, frame):
    """SIGTERM (and SIGINT) as KeyboardInterrupt naming the signal, so both stop the kernel."""
    raise KeyboardInterrupt(signal.Signals(signum).name)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m romanflow_lite.tools.pipeline",
                                description="Run the notebook series with papermill.",
                                epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scale", default="lite", help=f"one of {', '.join(SCALES)} (default lite)")
    p.add_argument("--only", help="comma-separated notebook numbers, e.g. 02,03")
    p.add_argument("--run-dir", help="output folder (default runs/<scale>)")
    p.add_argument("--data-dir", default="data", help="dataset folder (default data)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--force", action="store_true",
                   help="re-execute the selected notebooks even if done (checkpoints are reused)")
    p.add_argument("--fresh", action="store_true",
                   help="delete the selected notebooks' checkpoints first, then re-execute them")
    p.add_argument("--jobs", type=int, default=1,
                   help="notebooks run at once, each once the notebooks it reads from are done "
                        "(e.g. 04 and 05 together after 03; 01 and 06 time code and run alone); "
                        "each then gets its share of the CPU as TORCH_THREADS (default 1)")
    p.add_argument("--reference", action="store_true",
                   help="reference mode: notebooks read the committed reference's shipped models "
                        "(data/reference/<scale>/*/checkpoints) instead of training them, replay a "
                        "sample of its episodes and say how many outcomes match (default run dir "
                        "runs/<scale>-reference)")
    p.add_argument("--executor", choices=("local", "slurm"), default="local",
                   help="local: run the notebooks here (default); slurm: submit them as jobs to a Slurm "
                        "cluster through submitit, one per notebook, dataset and stage seed, with the "
                        "series' dependencies (tools/pipeline/slurm.py)")
    p.add_argument("--partition", help="slurm: the partition (default: the cluster's default)")
    p.add_argument("--cpus", type=int, default=2, help="slurm: CPUs per job (its torch threads and "
                   "evaluation workers; default 2)")
    p.add_argument("--mem-gb", type=float, default=8.0, help="slurm: memory per job in GB (default 8)")
    p.add_argument("--time-min", type=int, default=240, help="slurm: time limit per job in minutes (default 240)")
    p.add_argument("--option", action="append", metavar="NAME=VALUE",
                   help="a run option (romanflow_lite.run_options.RunOptions), e.g. "
                        "seeds=[1,2], baselines=false, skip_evaluated=true, tasks=[\"lift\"], "
                        "benchmarks=[\"metaworld\"]")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == [WORKER_FLAG]:
        worker_main(argv[1])
        return 0
    args = parser().parse_args(argv)
    try:
        check_scale(args.scale)
        options = parse_options(args.option)  # imports the simulators: still under the early handler
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, _interrupt)
        slurm = None
        if args.executor == "slurm":
            from .slurm import SlurmSettings
            slurm = SlurmSettings(partition=args.partition, cpus=args.cpus, mem_gb=args.mem_gb,
                                  time_min=args.time_min)
        run_pipeline(scale=args.scale, only=args.only, run_dir=args.run_dir,
                     data_dir=args.data_dir, seed=args.seed, force=args.force, fresh=args.fresh,
                     options=options, jobs=args.jobs, slurm=slurm, reference=args.reference)
    except PipelineError as e:
        print("pipeline: error: " + " ".join(str(e).split("\n")), file=sys.stderr)
        return e.code
    except ValueError as e:
        print(f"pipeline: error: {e}", file=sys.stderr)
        return EXIT_REQUEST
    except KeyboardInterrupt as e:  # between notebooks: nothing was running
        print(f"pipeline: error: interrupted by the user ({e or 'SIGINT'}) between notebooks",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK
