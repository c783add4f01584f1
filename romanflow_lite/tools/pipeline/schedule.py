"""The run of the series: `run_pipeline`, the notebooks' order and, with --jobs, which run at once.

Notebooks run in series order (00, 01, ...). `--jobs N` runs up to N notebooks at once, each as
soon as the notebooks it reads from are done (`prerequisites`: declared inputs against declared
outputs and checkpoint prefixes), e.g. 04 and 05 together after 03; notebooks that time code
(`Notebook.times_code` in romanflow_lite/series.py: 01, 06) run alone. A notebook sharing the CPU
gets TORCH_THREADS = cpu_count // N when its parameters cell declares it. After a failure nothing
new starts; the running ones finish, and the first failure is raised.
"""
from __future__ import annotations

import os
import time
from concurrent import futures
from pathlib import Path

from ...config import check_scale
from .errors import EXIT_INTERRUPTED, PipelineError, save_json
from .execute import open_record, record_interrupted, run_notebook
from .graph import prerequisites
from .request import (REPO_ROOT, NotebookFile, Run, check_request, discover, lock_run_dir, manifest_of,
                      open_run_dir, release_run_dir, resolve, select)
from .worker import stop_live_workers


def run_pipeline(scale: str = "lite", only: str | None = None, run_dir: str | Path | None = None,
                 data_dir: str | Path = "data", seed: int = 0, force: bool = False,
                 notebooks_dir: Path | None = None, cwd: Path = REPO_ROOT,
                 options: dict | None = None, fresh: bool = False, jobs: int = 1,
                 manifest=None, slurm=None, reference: bool = False) -> dict:
    """Run (part of) the series; return the timings record. Raises PipelineError on failure
    (its `code` is the exit status).

    options: run options (`run_options.RunOptions`: seeds, baselines, ...), the
    operations knobs that are not notebook parameters; they are part of the stamp.
    force: re-execute the selected notebooks even if done. fresh: also delete their checkpoints
    first (implies force). jobs: notebooks run at once, each once those it reads from are done
    (`prerequisites`; 1: one after another). manifest: the notebooks' declarations
    (`romanflow_lite.series.Notebook`s; default: `series.SERIES` as it is when called).
    reference: every notebook that declares REFERENCE runs with REFERENCE=True (the reference's
    shipped models; run_dir defaults to runs/<scale>-reference).
    slurm: a slurm.SlurmSettings to run the notebooks as jobs on a Slurm cluster (slurm.py)
    instead of here; the runner then follows the jobs and returns {job: how it ended}."""
    started = time.time()
    check_scale(scale)
    if not (isinstance(jobs, int) and jobs >= 1):
        raise PipelineError(f"--jobs must be a whole number >= 1, got {jobs!r}")
    if reference and slurm is not None:  # a class period on one machine: nothing to spread
        raise PipelineError("--reference runs the series here from the shipped models; drop --executor slurm")
    run = Run(scale=scale, seed=seed, cwd=cwd,
              run_dir=resolve(run_dir if run_dir is not None else
                              Path("runs") / (f"{scale}-reference" if reference else scale), cwd),
              data_dir=resolve(data_dir, cwd), notebooks=tuple(select(discover(notebooks_dir), only)),
              manifest=manifest_of(manifest), options=options, force=force or fresh, fresh=fresh,
              jobs=jobs, started=started, reference=bool(reference))
    check_request(run)
    lock = lock_run_dir(run.run_dir)
    try:
        open_run_dir(run)
        if slurm is not None:
            from .slurm import run_on_slurm
            return run_on_slurm(run, slurm)
        return run_series(run)
    finally:
        release_run_dir(lock)


def run_series(run: Run) -> dict:
    """Run the selected notebooks, one after another or (--jobs) several at once; return the
    timings record, saved."""
    from tqdm.auto import tqdm

    record = open_record(run)
    bar = tqdm(run.notebooks, desc=f"pipeline ({run.scale})", unit="notebook")
    if run.jobs > 1:
        try:
            _run_parallel(run, record, bar)
        finally:
            bar.close()  # before the error line, so that it is the last line on the terminal
    else:
        for nb in bar:
            bar.set_postfix_str(nb.name)
            try:
                run_notebook(run, record, nb)
            except KeyboardInterrupt as e:  # outside the worker (hashing inputs, saving): record it
                record_interrupted(run, record, nb)
                raise PipelineError(f"interrupted by the user ({e or 'SIGINT'}) at notebook "
                                    f"{nb.path.name}, outside its cells", EXIT_INTERRUPTED) from None
    save_json(run.timings_path, record, "at the end of the run")
    return record


def _run_parallel(run: Run, record: dict, bar) -> None:
    """Run up to run.jobs notebooks at once (see the module docstring)."""
    state = _Parallel(run, record, bar)
    with futures.ThreadPoolExecutor(max_workers=run.jobs) as pool:
        try:
            while state.pending or state.running:
                if state.failure is None:
                    state.start_ready(pool)
                if not state.running:  # a failure, or nothing can start (cannot happen: deps are earlier)
                    break
                state.collect()
        except KeyboardInterrupt as e:
            raise state.stop(e) from None
    if state.failure is not None:
        raise state.failure


class _Parallel:
    """A --jobs run under way: the notebooks waiting, running (by future) and finished, and the
    first failure."""

    def __init__(self, run: Run, record: dict, bar):
        self.run, self.record, self.bar = run, record, bar
        self.needs = prerequisites(list(run.notebooks), run.manifest)
        self.pending, self.running, self.finished = list(run.notebooks), {}, set()
        self.failure: PipelineError | None = None
        self.share = max(1, (os.cpu_count() or 1) // run.jobs)  # TORCH_THREADS of one sharing the CPU

    def times_code(self, nb: NotebookFile) -> bool:
        return self.run.declared(nb).times_code

    def startable(self, nb: NotebookFile, busy: list[NotebookFile]) -> bool:
        if any(d not in self.finished for d in self.needs[nb.name]):
            return False
        return not busy or (not self.times_code(nb) and not any(self.times_code(r) for r in busy))

    def start_ready(self, pool: futures.Executor) -> None:
        """Start each waiting notebook that can start now, in series order."""
        for nb in list(self.pending):
            busy = list(self.running.values())
            if len(busy) >= self.run.jobs or not self.startable(nb, busy):
                continue
            # alone now and nothing could join it: all threads; else its share
            others = [o for o in self.pending if o is not nb and self.startable(o, busy + [nb])]
            alone = not busy and (self.times_code(nb) or not others)
            self.pending.remove(nb)
            future = pool.submit(run_notebook, self.run, self.record, nb, None if alone else self.share)
            self.running[future] = nb
            self.bar.set_postfix_str(", ".join(n.name for n in self.running.values()))

    def collect(self) -> None:
        """Wait for at least one running notebook to end; keep the first failure."""
        done, _ = futures.wait(self.running, return_when=futures.FIRST_COMPLETED)
        for fut in done:
            nb = self.running.pop(fut)
            try:
                fut.result()
                self.finished.add(nb.name)
                self.bar.update(1)
            except PipelineError as e:
                self.failure = self.failure or e

    def stop(self, e: KeyboardInterrupt) -> PipelineError:
        """Ctrl-C: stop every worker; the error is the first running notebook's own report (the
        cell it was stopped in)."""
        reason = f"interrupted by the user ({e or 'SIGINT'})"
        stop_live_workers(reason)
        stopped = []
        for fut in self.running:
            try:
                fut.result()
            except PipelineError as err:
                stopped.append(err)
        return stopped[0] if stopped else PipelineError(
            f"{reason} while running " + ", ".join(nb.path.name for nb in self.running.values()),
            EXIT_INTERRUPTED)
