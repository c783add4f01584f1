"""The worker: one notebook executed by papermill in a subprocess of the runner, and its signals.

Each notebook runs in a worker process of its own (`python -m romanflow_lite.tools.pipeline
--_worker SPEC`), so that the peak resident memory of its kernel (a grandchild) can be read exactly
from getrusage(RUSAGE_CHILDREN) once the kernel is reaped, instead of being sampled; the worker
also learns how the kernel ended (its exit signal) and reports one line `ROMANFLOW_RESULT {json}`:
ok, failed, interrupted, kernel_died or disk_full, with the cell at fault.

Signals. The runner decides about Ctrl-C: the terminal's SIGINT reaches the worker too, but only
the runner's SIGTERM (`stop_live_workers`, or run_one's own Ctrl-C) stops it: the worker interrupts
the running cell (SIGINT to the kernel, as JupyterLab's interrupt button) and kills the kernel
KILL_AFTER_S later. A worker stops when its runner dies, however it dies (PR_SET_PDEATHSIG), and
holds the run folder's lock, inherited with pass_fds, until it has.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from .errors import EXIT_INTERRUPTED, NO_SPACE
from .request import HELD_LOCKS

# An interrupted kernel gets SIGINT (the cell raises KeyboardInterrupt, as with JupyterLab's
# interrupt button); one still running this much later is killed.
KILL_AFTER_S = 10
# How long an interrupted worker may take to stop its kernel and report before it is killed.
STOP_TIMEOUT_S = 30.0
RESULT_PREFIX = "ROMANFLOW_RESULT "
WORKER_FLAG = "--_worker"  # argv[1] of a worker: `python -m romanflow_lite.tools.pipeline --_worker SPEC`

# ----------------------------------------------------------------------------- the runner's side

# Worker processes now running (a --jobs run has several), each mapped to the reason it was told
# to stop (None while it runs normally).
_LIVE: dict = {}
_LIVE_LOCK = threading.Lock()


def stop_live_workers(reason: str) -> None:
    """SIGTERM every running worker (each stops its kernel and reports the cell it was in)."""
    with _LIVE_LOCK:
        for proc in _LIVE:
            _LIVE[proc] = reason
            if proc.poll() is None:
                proc.terminate()


def signal_name(returncode: int | None) -> str:
    """How a process ended, from its Popen returncode (negative: killed by that signal)."""
    if returncode is None:
        return "killed (signal unknown)"
    if returncode >= 0:
        return f"exited with code {returncode}"
    try:
        name = signal.Signals(-returncode).name
    except ValueError:
        name = f"signal {-returncode}"
    return f"killed by {name}" + (" (out of memory?)" if -returncode == signal.SIGKILL else "")


def run_one(nb_path: Path, out_path: Path, parameters: dict, cwd: Path, options: dict | None = None) -> dict:
    """Execute one notebook in a worker process; return its status, wall time, peak memory and
    any error with the cell at fault.

    `options` (run_options.RunOptions) reach the kernel, which inherits the worker's environment,
    as the JSON of $ROMANFLOW_OPTIONS. On Ctrl-C (KeyboardInterrupt here) the worker is told to
    stop its kernel with SIGTERM and still reports the cell it was in."""
    spec = json.dumps({"input": str(nb_path), "output": str(out_path),
                       "parameters": parameters, "cwd": str(cwd), "runner_pid": os.getpid()})
    env = {**os.environ, "ROMANFLOW_OPTIONS": json.dumps(options or {})}
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "romanflow_lite.tools.pipeline", WORKER_FLAG, spec],
                            stdout=subprocess.PIPE, text=True, env=env,  # stderr: papermill's cell bar
                            pass_fds=tuple(sorted(HELD_LOCKS)))
    stdout, interrupted = _wait(proc)
    result = _result_of(proc, stdout)
    if interrupted:  # whatever the worker saw, the user stopped it
        result["status"] = "interrupted"
        result["error"] = f"interrupted by the user ({interrupted})"
    result["wall_s"] = round(time.perf_counter() - start, 2)
    return result


def _wait(proc: subprocess.Popen) -> tuple[str, str | None]:
    """The worker's stdout once it has ended, and why the user stopped it (None: not stopped)."""
    interrupted = None
    with _LIVE_LOCK:
        _LIVE[proc] = None
    try:
        stdout, _ = proc.communicate()
        interrupted = _LIVE.get(proc)  # set by stop_live_workers (a parallel run's Ctrl-C)
    except KeyboardInterrupt as e:
        interrupted = str(e) or "SIGINT"
        proc.terminate()
        try:
            stdout, _ = proc.communicate(timeout=STOP_TIMEOUT_S)
        except (KeyboardInterrupt, subprocess.TimeoutExpired):  # a second Ctrl-C, or a stuck worker
            proc.kill()  # its kernel follows: ipykernel exits when its parent is gone
            stdout, _ = proc.communicate()
    finally:
        with _LIVE_LOCK:
            _LIVE.pop(proc, None)
    return stdout or "", interrupted


def _result_of(proc: subprocess.Popen, stdout: str) -> dict:
    """The worker's report, or what its exit says when it died before reporting."""
    for line in reversed(stdout.splitlines()):
        if line.startswith(RESULT_PREFIX):
            return json.loads(line[len(RESULT_PREFIX):])
    # the worker itself died (import error, killed for memory, ...)
    if proc.returncode is not None and proc.returncode > 0:
        return {"status": "failed", "error": f"the runner's worker process exited with code "
                f"{proc.returncode} (see its messages above)"}
    return {"status": "kernel_died", "error": f"the runner's worker process {signal_name(proc.returncode)}"}


# ----------------------------------------------------------------------------- inside the worker

# Popen objects of the kernels this worker started: after the kernel dies, its returncode says
# by which signal (jupyter_client forgets the process once it has reaped it).
_KERNELS: list = []
_STOPPING = False  # the runner asked this worker to stop (SIGTERM)


def _signal_kernels(sig: int) -> None:
    """Send `sig` to each live kernel's process group (a kernel leads its own, with whatever
    subprocesses it started)."""
    for process in _KERNELS:
        if process.poll() is None:
            try:
                os.killpg(process.pid, sig)
            except ProcessLookupError:
                pass


def _on_stop(signum, frame) -> None:
    """SIGTERM from the runner: interrupt the running cell, so papermill reports it and shuts the
    kernel down as after any error; kill the kernel if it has not stopped KILL_AFTER_S later (an
    interrupt between cells is lost). With no kernel yet there is nothing to wait for."""
    global _STOPPING
    _STOPPING = True
    if not any(p.poll() is None for p in _KERNELS):
        raise KeyboardInterrupt
    _signal_kernels(signal.SIGINT)
    signal.signal(signal.SIGALRM, lambda *_: _signal_kernels(signal.SIGKILL))
    signal.alarm(KILL_AFTER_S)


def _kernel_manager_class():
    from jupyter_client.manager import AsyncKernelManager

    class RecordingKernelManager(AsyncKernelManager):
        """nbclient's default kernel manager, remembering the kernel's process."""

        async def start_kernel(self, **kw):
            await super().start_kernel(**kw)
            process = getattr(self.provisioner, "process", None)
            if process is not None:
                _KERNELS.append(process)

    return RecordingKernelManager


def _stop_kernels() -> None:
    """Kill what is left of the kernels, when papermill's own shutdown did not get to them."""
    _signal_kernels(signal.SIGKILL)
    for process in _KERNELS:
        process.wait()


def _stop_with_runner(runner_pid: int | None) -> None:
    """Have the kernel send this worker SIGTERM (the runner's own stop, `_on_stop`) when the
    runner dies, however it dies: Linux's PR_SET_PDEATHSIG. A runner already gone stops it now."""
    try:
        import ctypes
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the lock still passes to this worker
        pass
    if runner_pid is not None and os.getppid() != runner_pid:
        os._exit(EXIT_INTERRUPTED)


def _cell_at(notebook_path: str) -> dict:
    """The cell that was running, from the partial notebook papermill wrote: the last cell it
    started (papermill sets start_time when a cell starts). {} if it cannot be read."""
    try:
        cells = json.loads(Path(notebook_path).read_text()).get("cells", [])
    except (OSError, ValueError):
        return {}
    started = [i for i, c in enumerate(cells) if c.get("metadata", {}).get("papermill", {}).get("start_time")]
    if not started:
        return {}
    cell = cells[started[-1]]
    source = "".join(cell.get("source", ""))
    return {"cell_index": started[-1], "exec_count": cell.get("execution_count"),
            "cell_first_line": next((l for l in source.splitlines() if l.strip()), "")}


def is_no_space(text: str) -> bool:
    return "No space left on device" in text or "[Errno 28]" in text or "Disk quota exceeded" in text


def worker_main(spec_json: str) -> None:
    """Inside the worker: run papermill, then report the outcome and the kernel's peak RSS."""
    import resource
    import warnings

    # papermill's imports take a while: until they are done, __main__.py's SIGTERM handler
    # ends the worker (exit 130); _execute finds them loaded
    import nbclient.exceptions  # noqa: F401
    import papermill  # noqa: F401
    import papermill.exceptions  # noqa: F401

    # The runner decides about Ctrl-C: the terminal's SIGINT reaches this process too, but only
    # the runner's SIGTERM stops it, so the stop happens once, here (_on_stop).
    signal.signal(signal.SIGINT, lambda *_: None)
    signal.signal(signal.SIGTERM, _on_stop)
    spec = json.loads(spec_json)
    _stop_with_runner(spec.get("runner_pid"))
    # The output is a temporary `.<name>.*.tmp` (renamed by the runner); papermill would warn.
    warnings.filterwarnings("ignore", message=r"The specified file .* does not end in one of")
    result = _execute(spec)
    if _STOPPING:  # however the notebook ended meanwhile, the user stopped it
        result.update(status="interrupted", error="interrupted by the user")
    # ru_maxrss is in KiB on Linux; children = the kernel, reaped by papermill at shutdown.
    result["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1)
    print(RESULT_PREFIX + json.dumps(result), flush=True)


def _execute(spec: dict) -> dict:
    """papermill's run of the notebook, its outcome classified: ok, failed, interrupted,
    kernel_died (with the kernel's exit signal) or disk_full, and the cell at fault."""
    import papermill as pm  # already imported by worker_main
    from nbclient.exceptions import DeadKernelError
    from papermill.exceptions import PapermillExecutionError

    try:
        pm.execute_notebook(spec["input"], spec["output"], parameters=spec["parameters"],
                            cwd=spec["cwd"], kernel_name="python3", progress_bar=True,
                            log_output=False, kernel_manager_class=_kernel_manager_class())
        return {"status": "ok"}
    except PapermillExecutionError as e:
        first_line = next((l for l in e.source.splitlines() if l.strip()), "")
        error = f"{e.ename}: {e.evalue}"
        status = ("disk_full" if is_no_space(error) else
                  "interrupted" if e.ename == "KeyboardInterrupt" else "failed")
        return {"status": status, "cell_index": e.cell_index, "exec_count": e.exec_count,
                "cell_first_line": first_line, "error": error}
    except DeadKernelError:
        process = _KERNELS[-1] if _KERNELS else None
        how = signal_name(process.poll()) if process is not None else "killed (signal unknown)"
        return {"status": "kernel_died", "error": f"kernel {how}", **_cell_at(spec["output"])}
    except KeyboardInterrupt:  # the runner's SIGTERM before a kernel ran; `finally` stops it
        return {"status": "interrupted", **_cell_at(spec["output"])}
    except OSError as e:  # papermill could not save the executed notebook
        status = "disk_full" if e.errno in NO_SPACE else "failed"
        return {"status": status, "error": f"cannot write the executed notebook: {e.strerror or e}",
                **_cell_at(spec["output"])}
    except Exception as e:  # bad notebook JSON, a kernel that did not start, ...
        status = "kernel_died" if "Kernel died" in str(e) else "failed"
        return {"status": status, "error": f"{type(e).__name__}: {e}", **_cell_at(spec["output"])}
    finally:
        signal.alarm(0)
        _stop_kernels()
