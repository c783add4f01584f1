"""The series on a Slurm cluster: `pipeline --executor slurm`, through submitit.

    python -m romanflow_lite.tools.pipeline --scale lite --executor slurm [--partition P]
                                            [--cpus 2] [--mem-gb 8] [--time-min 240]

Jobs (`plan`). A notebook whose manifest entry says `split` (series.Notebook: 02-05) becomes one
job per dataset and stage seed (MetaWorld's one dataset; robosuite one per task), each running
the notebook narrowed by the run options `benchmarks`, `tasks` and `job_seeds`, then one job
that runs the whole notebook: it loads their checkpoints (a finished training returns at once),
keeps their rows (`skip_evaluated`) and writes the tables, the summary and the stamp, as the
local runner does. Any other notebook is one job. A job waits (sbatch --dependency=afterok) for
the jobs that make what it reads (`graph.prerequisites`): a part for the same dataset and
seed's part of each split notebook it reads, else for that notebook's last job; so 03 of
robosuite/lift seed 1 starts when 02 of robosuite/lift seed 1 is done, beside every other
part. When a job fails, Slurm cancels the jobs that wait for it (--kill-on-invalid-dep=yes) and
the others go on; the runner names each failed job with its log.

Files. submitit's logs: RUN_DIR/slurm/<job id>_0_log.out and .err; each job's executed notebook
RUN_DIR/notebooks/jobs/<job>.ipynb and its record <job>.json (status, wall and CPU seconds, peak
memory, node, Slurm job id; rewritten every HEARTBEAT_S while the job runs, so a job killed with
its node still says what it had spent; and `attempts`, what every earlier run of the job spent:
the cost of a run resumed across interruptions and reruns is the sum, tools/report/costs.py). Several jobs of one notebook merge their rows into one results
file under a lock (base.files.locked), and a whole-notebook job adds its entry to timings.json
under one too.

Resume. Submitting again skips every notebook whose stamp says done (as the local runner does)
and every part whose record says it ended well under the same settings, unless a job it waits
for runs again; a part that does run again reuses its finished checkpoints.

A job gets `--cpus` CPUs: its TORCH_THREADS, and WORKERS_PER_CPU evaluation workers per CPU
(ROMANFLOW_EVAL_WORKERS; sim/env_processes.py).
A notebook that times code (01, 06: `Notebook.times_code`) gets a node to itself (--exclusive).
"""
from __future__ import annotations

import os
import resource
import socket
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

from ...base.files import locked, read_json, write_json
from .errors import EXIT_INTERRUPTED, EXIT_NOTEBOOK, PipelineError
from .execute import keep_executed, open_record, run_notebook
from .request import NotebookFile, Run, declares, manifest_of
from .graph import prerequisites
from .stamps import declared_inputs, declared_outputs, identities, is_done, stamp_for, stamp_path

# the states squeue shows for a job that may still run
WAITING = {"PENDING", "CONFIGURING", "RUNNING", "COMPLETING", "SUSPENDED", "REQUEUED", "RESIZING"}


@dataclass(frozen=True)
class SlurmSettings:
    """What each job asks the cluster for (pipeline --partition, --cpus, --mem-gb, --time-min)."""

    partition: str | None = None   # None: the cluster's default partition
    cpus: int = 2
    mem_gb: float = 8.0
    time_min: int = 240
    poll_s: float = 3.0            # how often the runner looks at the queue

    def __post_init__(self):
        for name, low in (("cpus", 1), ("mem_gb", 0.1), ("time_min", 1), ("poll_s", 0.1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value < low:
                raise PipelineError(f"--{name.replace('_', '-')} must be a number >= {low}, got {value!r}")


@dataclass
class Job:
    """One job of the plan: a notebook, whole (`options` None: the run's) or one part of it."""

    name: str                       # "02_robosuite_lift_s1" (a part), "02" (the whole notebook)
    nb: NotebookFile
    options: dict | None = None     # a part's run options; None: the whole notebook
    deps: list[str] = field(default_factory=list)
    dataset: str | None = None      # a part's dataset and stage seed
    seed: int | None = None

    @property
    def whole(self) -> bool:
        return self.options is None


def _part_name(nb: NotebookFile, dataset: str, seed: int) -> str:
    return f"{nb.number}_{dataset.replace('/', '_')}_s{seed}"


def plan(run: Run) -> list[Job]:
    """The jobs of the selected notebooks, in series order, each after the jobs it waits for."""
    from ...run_folder import RunFolder
    from ...run_options import RunOptions
    from ...sim.benchmarks import of_dataset

    needs = prerequisites(list(run.notebooks), run.manifest)
    by_name = {nb.name: nb for nb in run.notebooks}
    parts: dict[str, dict] = {}   # split notebook -> {(dataset, seed): part job name}
    jobs = []
    for nb in run.notebooks:
        ups = [by_name[u] for u in needs[nb.name]]
        if not run.declared(nb).split:
            jobs.append(Job(nb.number, nb, deps=[u.number for u in ups]))
            continue
        folder = RunFolder(nb.number, run.scale, run.seed, run.run_dir, run.data_dir,
                           options=RunOptions.make(**(run.options or {})))
        parts[nb.name] = {}
        for dataset in folder.names:
            record, task = of_dataset(dataset)
            for seed in folder.seeds(dataset):
                options = {**(run.options or {}), "benchmarks": [record.name], "job_seeds": [seed]}
                if task is not None:
                    options["tasks"] = [task]
                deps = [parts[u.name].get((dataset, seed), u.number) if u.name in parts else u.number
                        for u in ups]
                name = _part_name(nb, dataset, seed)
                parts[nb.name][(dataset, seed)] = name
                jobs.append(Job(name, nb, options, deps, dataset, seed))
        jobs.append(Job(nb.number, nb, deps=list(parts[nb.name].values())))
    return jobs


# ----------------------------------------------------------------------------- on the node

def job_folder(run_dir: Path) -> Path:
    return Path(run_dir) / "notebooks" / "jobs"


def _spec(run: Run, job: Job, settings: SlurmSettings) -> dict:
    """What a job needs on its node: plain values (submitit pickles them)."""
    return {"job": job.name, "notebook": str(job.nb.path), "number": job.nb.number, "scale": run.scale,
            "seed": run.seed, "run_dir": str(run.run_dir), "data_dir": str(run.data_dir), "cwd": str(run.cwd),
            "run_options": run.options, "options": job.options, "force": run.force, "cpus": settings.cpus,
            "deps": list(job.deps), "dataset": job.dataset, "stage_seed": job.seed,
            "exclusive": run.declared(job.nb).times_code}


def part_inputs(run: Run, job: Job) -> dict:
    """sha256 of what a part reads: its dataset and the upstream checkpoints of its dataset and
    stage seed (checkpoints/NN_<stem>_<dataset>_s<seed>*.pt of the notebooks it reads)."""
    from ... import series
    from ...sim import collect

    files = {"dataset": collect.dataset_path(run.data_dir, run.scale, job.dataset)}
    tail = series.checkpoint_name("X", job.dataset, job.seed)[2:-3]  # "_<dataset>_s<seed>"
    for stem in run.declared(job.nb).reads:
        for path in sorted(run.paths.checkpoints.glob(f"{stem}*{tail}*.pt")):
            files[path.name] = path
    return identities({k: [p] for k, p in files.items()})


def part_stamp(run: Run, job: Job) -> dict:
    """What a part depended on: the notebook, settings, presets, its options and its inputs."""
    return stamp_for(replace(run, options=job.options), job.nb, part_inputs(run, job))


def execute_job(spec: dict) -> dict:
    """Run one job on its node (submitit calls this); return its record. Raises RuntimeError
    naming the notebook, cell and cause when it fails, so Slurm marks the job failed."""
    from ...sim.env_processes import WORKERS_PER_CPU, WORKERS_VAR

    # the job's CPUs, not the node's (under task/none a job may run on every CPU of its node)
    os.environ[WORKERS_VAR] = str(WORKERS_PER_CPU * spec["cpus"])
    folder = job_folder(Path(spec["run_dir"]))
    folder.mkdir(parents=True, exist_ok=True)
    nb = NotebookFile(spec["number"], Path(spec["notebook"]))
    # a notebook with a node to itself sets its own threads (06 times at 1 and at all cores)
    threads = spec["cpus"] if declares(nb.path, "TORCH_THREADS") and not spec.get("exclusive") else None
    run = _job_run(spec, nb, folder)
    # a part's stamp is taken here, where the jobs it waits for are done: the inputs it runs on
    stamp = None if spec["options"] is None else part_stamp(
        run, Job(spec["job"], nb, spec["options"], dataset=spec["dataset"], seed=spec["stage_seed"]))
    path = folder / f"{spec['job']}.json"
    record = {"job": spec["job"], "notebook": nb.name, "options": spec["options"], "deps": spec.get("deps", []),
              "node": socket.gethostname(), "slurm_job_id": os.environ.get("SLURM_JOB_ID"),
              "cpus": spec["cpus"], "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "status": "running",
              "attempts": earlier_attempts(path)}
    write_json(path, record)
    cpu0 = _children_cpu_s()
    start = time.perf_counter()
    with heartbeat(path, record, start, cpu0):
        status, error, extra = _run_job(spec, run, nb, threads, folder)
    record.update({"status": status, "wall_s": round(time.perf_counter() - start, 2),
                   "cpu_s": round(_children_cpu_s() - cpu0, 2), "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
                   "stamp": stamp, **{k: v for k, v in extra.items() if v is not None}})
    if error:
        record["error"] = error
    write_json(path, record)
    if status != "ok":
        raise RuntimeError(f"job {spec['job']} ({nb.path.name}) {status}: {error}")
    return record


HEARTBEAT_S = 60.0  # how often a running job's record is rewritten with what it has spent


def earlier_attempts(path: Path) -> list[dict]:
    """What the earlier runs of a job spent, from its record at `path` (none: a first run): its
    own `attempts` and its last run, "interrupted" if that never wrote its end (a killed node)."""
    if not path.exists():
        return []
    prev = read_json(path)
    if not isinstance(prev.get("wall_s"), (int, float)):  # killed before its first heartbeat
        return list(prev.get("attempts", []))
    last = {k: prev.get(k) for k in ("slurm_job_id", "started", "status", "wall_s", "cpu_s")}
    if last["status"] == "running":
        last["status"] = "interrupted"
    return list(prev.get("attempts", [])) + [last]


def _tree_cpu_s() -> float:
    """CPU seconds of this process's live descendants (each with the children it reaped)."""
    import psutil

    total = 0.0
    for child in psutil.Process().children(recursive=True):
        try:
            t = child.cpu_times()
        except psutil.Error:  # it ended meanwhile: its time moves to the reaped children's
            continue
        total += t.user + t.system + getattr(t, "children_user", 0.0) + getattr(t, "children_system", 0.0)
    return total


@contextmanager
def heartbeat(path: Path, record: dict, start: float, cpu0: float, every: float = HEARTBEAT_S):
    """Rewrite the running job's record every `every` seconds with its wall and CPU seconds so
    far, from a background thread that stops when the block ends."""
    stop = threading.Event()

    def beat():
        while not stop.wait(every):
            write_json(path, {**record, "wall_s": round(time.perf_counter() - start, 2),
                              "cpu_s": round(_children_cpu_s() - cpu0 + _tree_cpu_s(), 2)})

    thread = threading.Thread(target=beat, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


def _run_job(spec: dict, run: Run, nb: NotebookFile, threads: int | None, folder: Path) -> tuple[str, str | None, dict]:
    """Execute the job's notebook (whole, or a part narrowed by its options): (status, error, extra)."""
    if spec["options"] is None:
        return _run_whole(spec, run, nb, threads)
    from .worker import run_one

    parameters = {"SCALE": spec["scale"], "SEED": spec["seed"], "RUN_DIR": spec["run_dir"],
                  "DATA_DIR": spec["data_dir"]}
    if threads is not None:
        parameters["TORCH_THREADS"] = threads
    fd, tmp = tempfile.mkstemp(prefix=f".{spec['job']}.ipynb.", suffix=".tmp", dir=folder)
    os.close(fd)
    result = run_one(nb.path, Path(tmp), parameters, Path(spec["cwd"]), spec["options"])
    status = result["status"]
    extra = {"peak_rss_mb": result.get("peak_rss_mb"), "cell_index": result.get("cell_index"),
             "cell_first_line": result.get("cell_first_line")}
    keep_executed(Path(tmp), folder / f"{spec['job']}.ipynb", folder / f"{spec['job']}.failed.ipynb",
                  status == "ok")
    return status, result.get("error"), extra


def _children_cpu_s() -> float:
    use = resource.getrusage(resource.RUSAGE_CHILDREN)
    return use.ru_utime + use.ru_stime


def _job_run(spec: dict, nb: NotebookFile, folder: Path) -> Run:
    """The request as the job sees it: the run's settings, this notebook, its own timings file."""
    return Run(scale=spec["scale"], seed=spec["seed"], run_dir=Path(spec["run_dir"]),
               data_dir=Path(spec["data_dir"]), cwd=Path(spec["cwd"]), notebooks=(nb,), manifest=manifest_of(),
               options=spec["run_options"], force=spec["force"], timings_file=folder / f"{spec['job']}.timings.json")


def _run_whole(spec: dict, run: Run, nb: NotebookFile, threads: int | None) -> tuple[str, str | None, dict]:
    """The whole notebook, through the local runner's run_notebook (stamp, executed copy,
    timings): its own timings file, then its entry merged into the run's timings.json."""
    record = open_record(run)
    kernel_options = {**(spec["run_options"] or {}), "skip_evaluated": True}  # the parts' rows stay
    status, error = "ok", None
    try:
        run_notebook(run, record, nb, threads, kernel_options=kernel_options)
    except PipelineError as e:
        status, error = record["notebooks"].get(nb.name, {}).get("status", "failed"), str(e)
    entry = record["notebooks"].get(nb.name, {})
    shared = Path(spec["run_dir"]) / "timings.json"
    with locked(shared):  # whole jobs of other notebooks may finish at the same time
        timings = read_json(shared) if shared.exists() else {}
        timings.update({k: v for k, v in record.items() if k != "notebooks"})
        timings.setdefault("notebooks", {})[nb.name] = {**entry, "executor": "slurm"}
        write_json(shared, timings)
    return status, error, {"peak_rss_mb": entry.get("peak_rss_mb")}


# ----------------------------------------------------------------------------- the runner's side

def skipped(run: Run, jobs: list[Job]) -> set[str]:
    """The jobs not to submit: notebooks done with these settings and inputs (and their parts),
    and parts whose record says they ended well under the same settings, unless a job they wait
    for is submitted."""
    done_nb = set()
    if not run.force:
        for nb in {j.nb.name: j.nb for j in jobs}.values():
            stamp = stamp_for(run, nb, identities(declared_inputs(run, nb)))
            if is_done(declared_outputs(run, nb), stamp, stamp_path(run, nb)):
                done_nb.add(nb.name)
    skip = set()
    for job in jobs:  # series order: a job's dependencies are decided before it
        if job.nb.name in done_nb and not any(d not in skip for d in job.deps):
            skip.add(job.name)
        elif not job.whole and not run.force and all(d in skip for d in job.deps):
            path = job_folder(run.run_dir) / f"{job.name}.json"
            rec = read_json(path) if path.exists() else {}
            if rec.get("status") == "ok" and rec.get("stamp") == part_stamp(run, job):
                skip.add(job.name)
    return skip


def run_on_slurm(run: Run, settings: SlurmSettings) -> dict:
    """Submit the plan's jobs (those not done) with their dependencies, then follow them to the
    end; return {job: state}. Raises PipelineError naming each failed job and its log."""
    from tqdm.auto import tqdm

    try:
        import submitit
    except ImportError:
        raise PipelineError("--executor slurm needs the submitit package (pip install submitit; "
                            "./run.sh setup installs it)") from None
    jobs = plan(run)
    skip = skipped(run, jobs)
    for name in sorted(skip):
        tqdm.write(f"skip job {name}: done with these settings", file=sys.stderr)
    executor = submitit.AutoExecutor(folder=run.run_dir / "slurm")
    if executor.cluster != "slurm":
        raise PipelineError("--executor slurm: no Slurm cluster here (sbatch not found or not answering); "
                            "run without --executor for the local runner")
    ledger = run.run_dir / "slurm" / "submitted.json"  # {job: Slurm id} of the last submission
    earlier = read_json(ledger) if ledger.exists() else {}
    alive = _queued([str(i) for i in earlier.values()])
    if alive:
        raise PipelineError(f"jobs of an earlier submission to {run.run_dir} are still queued or running "
                            f"(Slurm ids {', '.join(sorted(alive))}): wait for them, or cancel them "
                            f"(scancel {' '.join(sorted(alive))}) and submit again")
    submitted: dict[str, object] = {}
    try:
        for job in jobs:
            if job.name in skip:
                continue
            ids = [submitted[d].job_id for d in job.deps if d in submitted]
            extra = {"kill_on_invalid_dep": "yes"}
            if run.declared(job.nb).times_code:  # its tables are timings: a node of its own
                extra["exclusive"] = True
            if ids:
                extra["dependency"] = "afterok:" + ":".join(ids)
            executor.update_parameters(name=f"romanflow-{job.name}", timeout_min=settings.time_min,
                                       cpus_per_task=settings.cpus, mem_gb=settings.mem_gb, nodes=1,
                                       tasks_per_node=1, slurm_partition=settings.partition,
                                       slurm_additional_parameters=extra)
            submitted[job.name] = executor.submit(execute_job, _spec(run, job, settings))
            write_json(ledger, {n: j.job_id for n, j in submitted.items()})
            tqdm.write(f"submitted job {job.name}: Slurm job {submitted[job.name].job_id}"
                       + (f", after {', '.join(d for d in job.deps if d in submitted)}" if ids else ""),
                       file=sys.stderr)
        states = follow(run, submitted, settings)
    except KeyboardInterrupt as e:
        _cancel(submitted)
        raise PipelineError(f"interrupted by the user ({e or 'SIGINT'}): cancelled the submitted jobs "
                            f"{', '.join(submitted) or '(none)'}", EXIT_INTERRUPTED) from None
    except BaseException:  # a failed submission or squeue: no job goes on without its runner
        _cancel(submitted)
        raise
    failed = {n: s for n, s in states.items() if s != "ok"}
    if failed:
        lines = [f"{n} {s} (log {_log_of(submitted[n])})" for n, s in failed.items()]
        raise PipelineError(f"{len(failed)} of {len(submitted)} Slurm job(s) did not end well: " + "; ".join(lines),
                            EXIT_NOTEBOOK)
    return states


def follow(run: Run, submitted: dict, settings: SlurmSettings) -> dict[str, str]:
    """Wait until no submitted job is queued or running; each job's end: "ok", "failed" (its
    record or submitit says so) or "cancelled" (it never ran: a job it waited for failed).
    A failure is reported when seen, while the other jobs go on."""
    from tqdm.auto import tqdm

    states: dict[str, str] = {}
    bar = tqdm(total=len(submitted), desc="slurm jobs", unit="job")
    try:
        while len(states) < len(submitted):
            queued = _queued([j.job_id for j in submitted.values()])
            for name, job in submitted.items():
                if name in states or queued.get(job.job_id, "") in WAITING:
                    continue
                states[name] = _ended(run, name, job)
                bar.update(1)
                if states[name] != "ok":
                    tqdm.write(f"job {name} {states[name]}: log {_log_of(job)}", file=sys.stderr)
            if len(states) < len(submitted):
                time.sleep(settings.poll_s)
    finally:
        bar.close()
    return states


def _queued(job_ids: list[str]) -> dict[str, str]:
    """{job id: state} of those still in the queue (squeue shows neither finished nor
    cancelled jobs); a job pending on a dependency that can never be met is cancelled by
    Slurm (--kill-on-invalid-dep), so it leaves the queue too."""
    if not job_ids:
        return {}
    out = subprocess.run(["squeue", "-h", "-o", "%i %T", "-j", ",".join(job_ids)], capture_output=True,
                         text=True, check=False)
    if out.returncode != 0 and "Invalid job id" not in out.stderr:
        raise PipelineError(f"squeue failed ({out.returncode}): {out.stderr.strip()}")
    return dict(line.split()[:2] for line in out.stdout.splitlines() if len(line.split()) >= 2)


def _ended(run: Run, name: str, job) -> str:
    path = job_folder(run.run_dir) / f"{name}.json"
    record = read_json(path) if path.exists() else {}
    if record.get("slurm_job_id") != str(job.job_id):  # it never started: a record of an earlier submission
        return "cancelled" if not Path(job.paths.result_pickle).exists() else "failed"
    return "ok" if record.get("status") == "ok" else "failed"


def _log_of(job) -> str:
    return str(job.paths.stderr)


def _cancel(submitted: dict) -> None:
    ids = [j.job_id for j in submitted.values()]
    if ids:
        subprocess.run(["scancel", *ids], capture_output=True, check=False)
