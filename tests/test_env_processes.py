"""Envs in worker processes (sim/env_processes.py): the same episodes as in one process.

The reference of every comparison is the in-process pool (`make_env_pool(..., workers=1)`, the
harness's own loop, pinned by tests/test_rollout.py); each run also logs what the policy saw, so
equal observations bit for bit, not only equal success counts, are compared.
"""
import os
import signal
import subprocess
import sys
import textwrap
import time
from argparse import Namespace

import numpy as np
import pytest
import torch

import romanflow_lite  # noqa: F401
from romanflow_lite.config import EvalConfig
from romanflow_lite.sim import mt50
from romanflow_lite.sim import robosuite_tasks as rt
from romanflow_lite.sim import rollout as ev
from romanflow_lite.sim.env_processes import (EnvProcesses, EnvWorkerError, WORKERS_PER_CPU, WORKERS_VAR,
                                             eval_workers)
from romanflow_lite.tools import bench

pytestmark = pytest.mark.usefixtures("one_thread")

TASKS = ["reach", "button-press", "drawer-close", "pick-place"]
EPISODES, MAX_ENVS, MAX_STEPS, H = 3, 8, 60, 5  # 2 envs per task: each plays episodes in turn
LIFT_OBS_DIM = sum(rt.obs_shapes("lift").values())


# ----------------------------------------------------------------------------- policies

def logged(policy, log: list):
    """`policy`, keeping a copy of every batch it is given."""
    def call(obs, task_ids):
        log.append((obs.copy(), task_ids.copy()))
        return policy(obs, task_ids)
    return call


def torch_policy(obs_dim: int, action_dim: int, chunk: int, noise: float = 0.5):
    """A small torch module plus noise from torch's global generator (seeded by evaluate)."""
    torch.manual_seed(123)
    net = torch.nn.Linear(obs_dim, chunk * action_dim)

    def policy(obs, task_ids):
        with torch.no_grad():
            out = net(torch.as_tensor(obs)) + noise * torch.randn(len(obs), chunk * action_dim)
        return torch.tanh(out).reshape(len(obs), chunk, action_dim).numpy()
    return policy


def noisy_expert(tasks, chunk: int, noise: float = 0.3):
    """MetaWorld's experts, each action held for the chunk, plus torch noise: episodes that
    succeed at different steps, so a wrong step count or success would show."""
    expert = mt50.expert_policy(tasks)

    def policy(obs, task_ids):
        a = np.repeat(expert(obs, task_ids), chunk, axis=1)
        return np.clip(a + noise * torch.randn(a.shape).numpy(), -1, 1)
    return policy


POLICIES = {"numpy_seeded": lambda: ev.random_policy(4, H, seed=7),
            "torch_global": lambda: torch_policy(mt50.OBS_DIM, 4, H),
            "expert_torch_noise": lambda: noisy_expert(TASKS, H)}


def play(make_policy, envs, seed=0, tasks=TASKS, **kw):
    log = []
    run = ev.evaluate(logged(make_policy(), log), tasks, EPISODES, seed=seed, chunk=H, max_envs=MAX_ENVS,
                      envs=envs, max_steps=MAX_STEPS, progress=False, **kw)
    return run, log


def assert_same(a, b):
    (run_a, log_a), (run_b, log_b) = a, b
    assert run_a.episodes == run_b.episodes
    for key in ("counts", "env_steps", "policy_calls"):
        assert getattr(run_a, key) == getattr(run_b, key), key
    assert len(log_a) == len(log_b)
    for (obs_a, ids_a), (obs_b, ids_b) in zip(log_a, log_b):
        assert obs_a.tobytes() == obs_b.tobytes() and np.array_equal(ids_a, ids_b)


# ----------------------------------------------------------------------------- pools

@pytest.fixture(scope="module")
def local():
    envs = ev.make_env_pool(TASKS, EPISODES, MAX_ENVS)
    yield envs
    ev.close_pool(envs)


@pytest.fixture(scope="module")
def procs():
    pools = {w: ev.make_env_pool(TASKS, EPISODES, MAX_ENVS, workers=w) for w in (2, 3)}
    yield pools
    for p in pools.values():
        p.close()


def test_make_env_pool_kinds(local, procs):
    assert isinstance(local, dict)
    assert isinstance(ev.make_env_pool(["reach"], 1, 1, workers=4), dict)  # one env: no process
    for w, p in procs.items():
        assert isinstance(p, EnvProcesses) and p.workers == w
        assert p.sizes == {t: len(es) for t, es in local.items()} == {t: 2 for t in TASKS}
        assert all(proc.daemon and proc.is_alive() for proc in p._procs)


@pytest.mark.parametrize("kind", sorted(POLICIES))
def test_metaworld_same_episodes_with_workers(kind, local, procs):
    ref = play(POLICIES[kind], local, seed=3)
    for p in procs.values():
        assert_same(ref, play(POLICIES[kind], p, seed=3))
    if kind == "expert_torch_noise":  # the comparison has teeth: successes at varied steps, failures
        steps = {r["first_success_step"] for r in ref[0].episodes if r["success"]}
        assert len(steps) >= 3 and not all(r["success"] for r in ref[0].episodes)


def test_reused_pool_matches_fresh_in_process_pools(procs):
    pool = procs[3]
    for seed in (0, 1):  # the pool's second evaluation starts from envs the first one left
        fresh = ev.make_env_pool(TASKS, EPISODES, MAX_ENVS)
        try:
            expert = POLICIES["expert_torch_noise"]
            assert_same(play(expert, fresh, seed), play(expert, pool, seed))
        finally:
            ev.close_pool(fresh)


def test_evaluate_builds_and_closes_its_own_processes():
    ref = play(POLICIES["torch_global"], None, seed=5, tasks=["reach"])  # 3 envs of reach, in-process
    assert_same(ref, play(POLICIES["torch_global"], None, seed=5, tasks=["reach"], workers=2))


def test_robosuite_lift_same_episodes_with_workers():
    cfg = dict(chunk=10, max_envs=2, max_steps=40, progress=False)
    runs = []
    for w in (1, 2):
        envs = ev.make_env_pool(["lift"], 3, 2, workers=w)  # 2 envs, 3 episodes
        log = []
        try:
            run = ev.evaluate(logged(torch_policy(LIFT_OBS_DIM, 7, 10, noise=1.0), log), ["lift"], 3, seed=2,
                              envs=envs, **cfg)
        finally:
            ev.close_pool(envs)
        runs.append((run, log))
    assert_same(*runs)
    assert runs[0][0].env_steps == 3 * 40 and len(runs[0][1]) == 4 + 4  # 2 envs for 4 chunks, then 1


# ----------------------------------------------------------------------------- failures

def test_worker_error_names_task_and_worker_and_pool_survives(local, procs):
    pool = procs[3]
    slot_index = [(t, k) for t in TASKS for k in range(2)].index(("pick-place", 0))
    with pytest.raises(EnvWorkerError, match=rf"env worker {slot_index % 3} \(pid \d+\), task pick-place: "
                                             r"ValueError: pick-place: goal_id must be a non-negative"):
        play(POLICIES["numpy_seeded"], pool, tasks=["pick-place"], goal_ids=[-1])
    # every answer was read: the pool is still in step and plays as before
    assert_same(play(POLICIES["numpy_seeded"], local), play(POLICIES["numpy_seeded"], pool))


def test_dead_worker_is_reported_and_the_pool_refuses_more():
    with EnvProcesses({"reach": 2}, 2) as pool:
        os.kill(pool._procs[1].pid, signal.SIGKILL)
        pool._procs[1].join(5)
        with pytest.raises(EnvWorkerError, match=r"env worker 1 .*tasks \['reach'\]\) died \(exit code -9\)"):
            pool.reset([(("reach", 0), 40), (("reach", 1), 41)])
        with pytest.raises(RuntimeError, match="did not get all its answers back"):
            pool.reset([(("reach", 0), 40)])
    assert not any(p.is_alive() for p in pool._procs)
    with pytest.raises(RuntimeError, match="closed"):
        pool.reset([(("reach", 0), 40)])
    pool.close()  # twice is fine


def test_rendering_stays_in_process(procs):
    with pytest.raises(ValueError, match="render=True renders in this process only"):
        ev.evaluate(POLICIES["numpy_seeded"](), TASKS, 1, envs=procs[2], render=True, progress=False)
    with pytest.raises(ValueError, match="render=True needs in-process envs"):
        ev.make_env_pool(TASKS, 1, 8, render=True, workers=2)


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"  # dead, not yet reaped
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_workers_die_with_a_killed_parent():
    script = textwrap.dedent("""
        import os, signal
        import romanflow_lite
        from romanflow_lite.sim.env_processes import EnvProcesses
        pool = EnvProcesses({"reach": 2}, 2)
        print(" ".join(str(p.pid) for p in pool._procs), flush=True)
        os.kill(os.getpid(), signal.SIGKILL)  # no atexit, no close: only the kernel can stop them
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    pids = [int(p) for p in out.stdout.split()]
    assert len(pids) == 2 and out.returncode == -signal.SIGKILL
    deadline = time.time() + 10
    while not all(map(_gone, pids)) and time.time() < deadline:
        time.sleep(0.1)
    assert all(map(_gone, pids))


# ----------------------------------------------------------------------------- worker count

def test_eval_workers_from_the_environment(monkeypatch):
    monkeypatch.delenv(WORKERS_VAR, raising=False)
    cpus = len(os.sched_getaffinity(0))
    per = WORKERS_PER_CPU * cpus  # more workers than cores: the kernel balances lockstep envs
    assert eval_workers() == per and eval_workers(1) == 1 and eval_workers(1000) == per and eval_workers(3) == min(3, per)
    for text, want, n_envs in (("3", 3, None), (" 4 ", 4, 10), ("3", 2, 2), ("1", 1, 50)):
        monkeypatch.setenv(WORKERS_VAR, text)
        assert eval_workers(n_envs) == want
    for bad in ("0", "-2", "two", "2.5", "", "1e3"):
        monkeypatch.setenv(WORKERS_VAR, bad)
        with pytest.raises(ValueError, match=rf"{WORKERS_VAR} must be a whole number >= 1, got {bad!r}"):
            eval_workers(10)


# ----------------------------------------------------------------------------- bench eval

def test_bench_compare_workers_report():
    cfg = EvalConfig.at("smoke", max_envs=4, max_steps=15)
    tasks = ["reach", "button-press"]
    report, runs = bench.compare_workers(lambda: torch_policy(mt50.OBS_DIM, 4, H), tasks, 2, cfg, H, [1, 2],
                                         seed=1, progress=False)
    assert report["outcomes_identical"] and report["first_difference"] == ""
    for w in (1, 2):
        run = runs[w]
        assert report[f"w{w}_processes"] == w and report[f"w{w}_episodes"] == len(run.episodes) == 4
        assert report[f"w{w}_env_steps"] == run.env_steps == sum(r["steps"] for r in run.episodes)
        assert report[f"w{w}_env_steps_per_s"] == pytest.approx(run.env_steps / run.wall_s)
        assert report[f"w{w}_episodes_per_s"] == pytest.approx(4 / run.wall_s)
    assert report["w2_speedup_over_w1"] == pytest.approx(runs[1].wall_s / runs[2].wall_s)
    assert report["w1_speedup_over_w1"] == 1.0
    runs[2].episodes[1] = {**runs[2].episodes[1], "steps": -1}  # a changed outcome is found
    assert "workers 1 and 2: episode" in bench.first_difference(runs)


def test_bench_eval_refuses_missing_data(tmp_path):
    args = Namespace(benchmark="metaworld", scale="smoke", data_dir=str(tmp_path), checkpoint=None, seed=0,
                     episodes_per_task=1, workers=[1, 2], chunk=None, action_dim=None)
    with pytest.raises(FileNotFoundError, match="run notebook 00 first"):
        bench.bench_eval(args)
    assert bench.eval_dataset("robosuite", "smoke") == "robosuite/lift"
    assert bench.eval_dataset("robosuite/can", "lite") == "robosuite/can"
