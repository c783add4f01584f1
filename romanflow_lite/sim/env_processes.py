"""The evaluation envs in worker processes: the same rollouts, stepped on several cores.

At every chunk boundary `evaluate` (sim/rollout.py) asks its envs two batched things: reset
some envs to given layouts, and play one chunk of actions on the live ones. `LocalEnvs` does
both in this process, env after env (the only place that can render); `EnvProcesses` holds the
envs in W forked worker processes and does both on all workers at once: every worker is sent
its requests before any answer is read. The policy, the episode queue, which env takes which
episode and the order of rows in the policy's batch all stay in the calling process, and each
env gets the same resets and actions in the same order either way. The envs are independent
simulators that draw from no global generator, so every episode ends exactly as in one process
(tests/test_env_processes.py checks it on MetaWorld and robosuite).

An env is addressed by its slot (task, k): the k-th env of that task. A chunk request is
(slot, actions (H, d), limit): the env executes actions until the chunk ends, its first success,
or `limit` steps, and answers `Played(obs, steps, success)`.

Placement. Slot n of the pool (task-major: the first task's envs, then the next task's) lives
in worker n % W. Neighbouring slots play the same task, so round-robin spreads every task, and
the tasks whose queues run out last, over all workers; contiguous blocks would give one worker
all of a slow task's envs and leave the others idle at the end.

Workers are forked, as sim/collect.py's pool: they start with the modules already imported,
build their own envs and never touch torch. They are daemons, ignore Ctrl-C (the caller decides
and closes them), and Linux's PR_SET_PDEATHSIG sends them SIGTERM when the thread that forked
them dies, however it dies, so none outlives its parent. An env that raises comes back as an
`EnvWorkerError` naming the task and the worker.

    envs = rollout.make_env_pool(tasks, episodes, max_envs, workers=eval_workers())
    try:
        run = rollout.evaluate(policy, tasks, episodes, envs=envs)
    finally:
        rollout.close_pool(envs)   # a dict of in-process envs for one worker, else EnvProcesses

`eval_workers` gives the evaluator's worker count: $ROMANFLOW_EVAL_WORKERS, else the CPUs this
process may use, never more than the envs.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import re
import signal
import traceback
from typing import Mapping, NamedTuple, Sequence

import numpy as np

from .benchmarks import of_task

WORKERS_VAR = "ROMANFLOW_EVAL_WORKERS"
CLOSE_TIMEOUT_S = 10.0  # a closing worker may first finish the chunk it is playing
PR_SET_PDEATHSIG = 1    # linux/prctl.h

Slot = tuple  # (task, k): the k-th env of `task`


class Played(NamedTuple):
    """One env's answer to a chunk: its latest obs, the steps it took, whether the last succeeded."""

    obs: np.ndarray
    steps: int
    success: bool


class EnvInfo(NamedTuple):
    horizon: int
    action_dim: int
    render_enabled: bool


class EnvWorkerError(RuntimeError):
    """An env raised inside a worker process (the message names the task and the worker)."""


# Workers per CPU by default. The envs of one round step in lockstep (the policy needs every
# env's observation), and their step costs differ (contacts), so with one worker per core the
# round waits for the slowest worker's envs; more workers than cores let the kernel balance
# them. robosuite Lift at lite (10 envs, 50 episodes of 500 steps, an untrained lite AR-NF), 2
# cores: 1.57x one process's episodes per second with 2 workers, 1.72x with 8, 1.82x with 10
# (README, "Evaluation over worker processes"); so by default one worker per env up to 5 per CPU.
WORKERS_PER_CPU = 5


def eval_workers(n_envs: int | None = None) -> int:
    """Worker processes for an evaluation of `n_envs` envs: $ROMANFLOW_EVAL_WORKERS (a whole
    number >= 1) if set, else WORKERS_PER_CPU per CPU this process may use; never more than
    `n_envs`."""
    text = os.environ.get(WORKERS_VAR)
    if text is None:
        workers = WORKERS_PER_CPU * usable_cpus()
    elif re.fullmatch(r"\s*[0-9]+\s*", text) and int(text) >= 1:
        workers = int(text)
    else:
        raise ValueError(f"{WORKERS_VAR} must be a whole number >= 1, got {text!r}")
    return workers if n_envs is None else max(1, min(workers, int(n_envs)))


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, which a container or taskset narrows)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def play_chunk(env, actions, limit: int, frames: list | None = None) -> Played:
    """Execute the chunk `actions` (H, d) on `env` until it ends, at the first success, or after
    `limit` steps (what is left of the episode); with `frames`, append a frame after each step."""
    steps, obs, success = 0, None, False
    for a in actions:
        obs, _, success = env.step(a)
        steps += 1
        if frames is not None:
            frames.append(env.render())
        if success or steps >= limit:
            break
    return Played(obs, steps, bool(success))


def reset_env(env, goal_id, frames: list | None = None) -> np.ndarray:
    obs = env.reset(goal_id)
    if frames is not None:
        frames.append(env.render())
    return obs


class LocalEnvs:
    """`EnvProcesses`' calls over a {task: [TaskEnv, ...]} pool in this process, env after env.

    frames: {slot: list} of the envs whose frames to record (after a reset, after each step)."""

    def __init__(self, envs: Mapping[str, Sequence]):
        self.envs = envs
        self.sizes = {t: len(es) for t, es in envs.items()}

    def info(self, slot: Slot) -> EnvInfo:
        env = self.envs[slot[0]][slot[1]]
        return EnvInfo(env.horizon, env.action_dim, getattr(env, "render_enabled", True))

    def reset(self, goals: Sequence[tuple], frames: Mapping[Slot, list] | None = None) -> list:
        """[(slot, goal_id), ...] -> their first observations, in that order."""
        frames = frames or {}
        return [reset_env(self.envs[s[0]][s[1]], g, frames.get(s)) for s, g in goals]

    def play(self, chunks: Sequence[tuple], frames: Mapping[Slot, list] | None = None) -> list[Played]:
        """[(slot, actions (H, d), limit), ...] -> a `Played` per chunk, in that order."""
        frames = frames or {}
        return [play_chunk(self.envs[s[0]][s[1]], a, n, frames.get(s)) for s, a, n in chunks]


class EnvProcesses:
    """`sizes[task]` envs of each task, held by min(workers, envs) forked worker processes.

    The same `reset` and `play` as `LocalEnvs` (no frames: rendering stays in-process), each a
    round trip to every worker involved, all of them working at once. Close it with `close()`
    or a `with` block."""

    def __init__(self, sizes: Mapping[str, int], workers: int):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"EnvProcesses: workers must be an integer >= 1, got {workers!r}")
        bad = {t: n for t, n in sizes.items() if isinstance(n, bool) or not isinstance(n, int) or n < 1}
        if not sizes or bad:
            raise ValueError(f"EnvProcesses: sizes must map tasks to env counts >= 1, got {dict(sizes)}")
        self.sizes = {of_task(t).canonical(t): n for t, n in sizes.items()}
        slots = [(t, k) for t, n in self.sizes.items() for k in range(n)]
        self.workers = min(workers, len(slots))
        self._where = {s: (n % self.workers, n // self.workers) for n, s in enumerate(slots)}
        self._held = [slots[w::self.workers] for w in range(self.workers)]
        self._conns: list = []
        self._procs: list = []
        self._closed, self._pending = False, False
        ctx = mp.get_context("fork")  # no re-import per worker, and nothing to pickle but requests
        try:
            for w in range(self.workers):
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_serve, name=f"romanflow-env-worker-{w}", daemon=True,
                                   args=(child, [*self._conns, parent], self._held[w], os.getpid()))
                proc.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(proc)
            built = self._exchange({w: ("build", None) for w in range(self.workers)})
        except BaseException:
            self.close()
            raise
        self._info = {s: EnvInfo(*built[w][j], False) for s, (w, j) in self._where.items()}

    def __repr__(self) -> str:
        state = "closed" if self._closed else f"{self.workers} workers"
        return f"EnvProcesses({self.sizes}, {state})"

    def info(self, slot: Slot) -> EnvInfo:
        return self._info[slot]

    def reset(self, goals: Sequence[tuple], frames: Mapping[Slot, list] | None = None) -> list:
        """[(slot, goal_id), ...] -> their first observations, in that order."""
        self._no_frames(frames)
        return self._call("reset", goals)

    def play(self, chunks: Sequence[tuple], frames: Mapping[Slot, list] | None = None) -> list[Played]:
        """[(slot, actions (H, d), limit), ...] -> a `Played` per chunk, in that order."""
        self._no_frames(frames)
        return self._call("play", chunks)

    def close(self) -> None:
        """Stop the workers (each closes its envs); a worker that does not stop is killed."""
        if self._closed:
            return
        self._closed = True
        for conn in self._conns:
            try:
                conn.send(("close", None))
            except (OSError, ValueError):  # that worker is gone already
                pass
        for proc in self._procs:
            proc.join(CLOSE_TIMEOUT_S)
            if proc.is_alive():
                proc.kill()
                proc.join()
        for conn in self._conns:
            conn.close()

    def __enter__(self) -> "EnvProcesses":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the round trips -----------------------------------------------------------------------
    def _no_frames(self, frames) -> None:
        if frames:
            raise ValueError("EnvProcesses cannot render: frames are recorded in-process only "
                             "(an env pool built with workers=1 and render=True)")

    def _call(self, op: str, requests: Sequence[tuple]) -> list:
        """Send each worker its share of `requests` ((slot, *args) each), then gather the answers
        back into the order of `requests`."""
        jobs: dict[int, list] = {}
        place = []
        for slot, *args in requests:
            if slot not in self._where:
                raise KeyError(f"EnvProcesses: no env {slot!r}; it holds {self.sizes}")
            w, j = self._where[slot]
            place.append((w, len(jobs.setdefault(w, []))))
            jobs[w].append((j, *args))
        answers = self._exchange({w: (op, job) for w, job in jobs.items()})
        return [answers[w][n] for w, n in place]

    def _exchange(self, requests: dict[int, tuple]) -> dict[int, list]:
        if self._closed:
            raise RuntimeError("EnvProcesses: closed")
        if self._pending:
            raise RuntimeError("EnvProcesses: an earlier call did not get all its answers back (it was "
                               "interrupted, or a worker died); close this pool and build a new one")
        self._pending = True  # until every answer is read: requests and answers pair up by order
        for w, request in requests.items():
            try:
                self._conns[w].send(request)
            except OSError:  # a broken pipe: that worker is gone
                raise self._died(w) from None
        answers = {w: self._receive(w) for w in requests}
        self._pending = False
        for w, (status, *rest) in answers.items():
            if status == "error":
                task, message, trace = rest
                raise EnvWorkerError(f"env worker {w} (pid {self._procs[w].pid}), task {task}: {message}\n"
                                     f"--- in the worker:\n{trace}")
        return {w: rest[0] for w, (_, *rest) in answers.items()}

    def _receive(self, w: int):
        try:
            return self._conns[w].recv()
        except EOFError:
            raise self._died(w) from None

    def _died(self, w: int) -> EnvWorkerError:
        self._procs[w].join(1.0)
        tasks = sorted({t for t, _ in self._held[w]})
        return EnvWorkerError(f"env worker {w} (pid {self._procs[w].pid}, tasks {tasks}) died "
                              f"(exit code {self._procs[w].exitcode})")


# ----------------------------------------------------------------------------- the worker's side

def _serve(conn, inherited: list, slots: list, parent_pid: int) -> None:
    """A worker: build the envs of `slots`, then answer requests until "close" or the pipe ends."""
    _die_with_parent(parent_pid)
    for c in inherited:  # the parent's ends of this and earlier workers' pipes
        c.close()
    envs, task = [], None
    ops = {"reset": reset_env, "play": play_chunk}
    while True:
        try:
            op, items = conn.recv()
        except EOFError:
            break
        if op == "close":
            break
        try:
            if op == "build":
                for task, _ in slots:
                    envs.append(of_task(task).make_env(task))
                out = [(int(e.horizon), int(e.action_dim)) for e in envs]
            else:
                out = []
                for j, *args in items:
                    task = slots[j][0]
                    out.append(ops[op](envs[j], *args))
            conn.send(("ok", out))
        except Exception as e:
            conn.send(("error", task, f"{type(e).__name__}: {e}", traceback.format_exc()))
    for env in envs:
        try:
            getattr(env, "close", lambda: None)()
        except Exception:
            pass
    conn.close()


def _die_with_parent(parent_pid: int) -> None:
    """Default SIGTERM (not a handler inherited from the parent), ignore Ctrl-C (the parent's to
    handle), and have the kernel send SIGTERM when the parent dies (Linux); a parent already gone
    ends this worker now."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: daemon workers still end with their parent's exit
        pass
    if os.getppid() != parent_pid:
        os._exit(1)
