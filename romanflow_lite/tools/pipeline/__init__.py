"""Run the notebook series headless with papermill: `python -m romanflow_lite.tools.pipeline`.

Each notebook runs with the parameters SCALE, SEED, RUN_DIR and DATA_DIR injected, in a worker
process of its own, and is skipped when its stamp says it is done; what it writes and reads is
declared in the series manifest, romanflow_lite/series.py. One module per idea:

    request.py   the checked request (`Run`): scale, --only, --option, data folder; the run
                 folder's lock and orphaned temporaries
    stamps.py    what a finished notebook depended on, and the done/skip decision
    execute.py   one notebook on the runner's side: skip or run, timings.json, its executed copy
    worker.py    the worker process: papermill, the kernel, signals, how a run ended
    graph.py     what waits for what (the manifest's declared inputs against outputs)
    schedule.py  run_pipeline: the order and --jobs
    slurm.py     --executor slurm: the series as Slurm jobs (submitit), their dependencies and logs
    slurm_cluster.py  a single-node Slurm in a scratch folder, for tests and trying it out
    cli.py       the command line (argparse, exit statuses); __main__.py its early signals
    errors.py    PipelineError and the exit statuses

The names below load on first use (PEP 562), so that `python -m romanflow_lite.tools.pipeline`
imports nothing before __main__.py has installed its Ctrl-C handler; keep torch, tqdm and
papermill out of the modules' top-level imports all the same.
"""
import importlib

_SUBMODULES = ("cli", "errors", "execute", "graph", "request", "schedule", "slurm", "slurm_cluster", "stamps", "worker")
_EXPORTS = {
    "cli": ("EPILOG", "main"),
    "errors": ("EXIT_DISK_FULL", "EXIT_INTERRUPTED", "EXIT_KERNEL_DIED", "EXIT_NOTEBOOK", "EXIT_OK",
               "EXIT_REQUEST", "STATUS_EXIT", "PipelineError"),
    "request": ("NOTEBOOKS_DIR", "REPO_ROOT", "NotebookFile", "Run", "check_options",
                "check_parameters_cell", "discover", "manifest_of", "parse_options", "select"),
    "graph": ("depends_on", "prerequisites"),
    "schedule": ("run_pipeline",),
    "stamps": ("file_sha256", "is_done", "preset_configs", "source_sha256", "stamp_for"),
}
_HOME = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_HOME)


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    if name in _HOME:
        value = getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HOME) | set(_SUBMODULES))
