"""Faults a careful user meets, each ending in a clear line and nothing lost: mistyped run
options, a full disk under a dataset or a checkpoint write, checkpoint bytes that must not depend
on a temporary file's name, preset edits the runner must see, a data folder that is a file,
non-finite HUBL input, and a runner killed outright or interrupted while it imports."""
import errno
import fcntl
import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import torch

from conftest import make_episode
from romanflow_lite import chunks, config, datasets, hubl
from romanflow_lite.config import NFIQLConfig
from romanflow_lite.base import files
from romanflow_lite.tools import pipeline
from test_pipeline import DRIVER, SLEEPER, _alive, run, series, write_notebook  # noqa: F401


# ----------------------------------------------------------------------------- typed options

@pytest.mark.parametrize("item,named", [
    ("skip_evaluated=no", 'skip_evaluated="no": expected a JSON boolean (true or false), '
                          "e.g. --option skip_evaluated=true"),
    ("baselines=1", "baselines=1: expected a JSON boolean"),
    ("benchmarks=metaworld", 'benchmarks="metaworld": expected a JSON list of strings, '
                             'e.g. --option benchmarks=["robosuite"]'),
    ('benchmarks=["metaworl"]', "expected one of ['metaworld', 'robosuite']"),
    ("tasks=lift", 'tasks="lift": expected a JSON list of strings'),
    ('tasks=["lifft"]', "unknown task 'lifft'"),
    ("seeds=1", "seeds=1: expected a JSON list of whole numbers >= 0, e.g. --option seeds=[0,1,2]"),
    ('seeds=["0"]', "expected a JSON list of whole numbers"),
])
def test_a_mistyped_option_is_refused_at_request_time(item, named):
    with pytest.raises(pipeline.PipelineError) as err:
        pipeline.parse_options([item])
    assert err.value.code == pipeline.EXIT_REQUEST and named in str(err.value)
    assert "\n" not in str(err.value)


def test_well_typed_options_pass():
    options = pipeline.parse_options(["skip_evaluated=true", 'tasks=["lift","can"]', "seeds=[0,2]",
                                      'benchmarks=["robosuite"]', "control_seeds=null"])
    assert options == {"skip_evaluated": True, "tasks": ["lift", "can"], "seeds": [0, 2],
                       "benchmarks": ["robosuite"], "control_seeds": None}


def test_a_bad_option_exits_2_and_keeps_the_done_stamp(series, tmp_path, capsys, monkeypatch):
    run(series, tmp_path, scale="smoke", only="00")
    stamp = tmp_path / "run" / "notebooks" / "00_first.done.json"
    assert stamp.exists()
    capsys.readouterr()
    monkeypatch.setattr(pipeline.request, "NOTEBOOKS_DIR", series)
    code = pipeline.main(["--scale", "smoke", "--only", "00", "--run-dir", str(tmp_path / "run"),
                          "--option", "skip_evaluated=no"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("pipeline: error: --option: run option")
    assert stamp.exists()
    with pytest.raises(pipeline.PipelineError, match="expected a JSON boolean"):  # the API too
        run(series, tmp_path, scale="smoke", only="00", options={"baselines": "no"})
    assert stamp.exists()


# ----------------------------------------------------------------------------- a full disk

@pytest.fixture
def tiny_disk(tmp_path):
    """A 2 MB tmpfs (root only: CI runs as root), so a real write meets a real ENOSPC."""
    mount = tmp_path / "tiny"
    mount.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount)],
                                           capture_output=True).returncode != 0:
        pytest.skip("needs root to mount a 2 MB tmpfs")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


WRITE_ON_A_FULL_DISK = textwrap.dedent('''
    import errno, sys
    import numpy as np
    sys.path.insert(0, sys.argv[1])
    from conftest import make_episode
    from romanflow_lite import datasets
    rng = np.random.default_rng(0)
    episodes = [make_episode(rng, 200, obs_dim=300, goal_id=i) for i in range(20)]  # about 10 MB
    try:
        datasets.write_dataset(sys.argv[2], episodes, {"env": "metaworld"}, progress=False)
    except OSError as e:
        print("ERRNO", e.errno, str(e))
''')


def test_a_dataset_on_a_full_disk_is_an_enospc_and_leaves_no_temporary(tiny_disk, tmp_path):
    script = tmp_path / "write.py"
    script.write_text(WRITE_ON_A_FULL_DISK)
    target = tiny_disk / "metaworld_mt50.hdf5"
    # in a subprocess: h5py writing into the file itself crashed the process (SIGSEGV)
    proc = subprocess.run([sys.executable, str(script), os.path.dirname(__file__), str(target)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    line = proc.stdout.strip().splitlines()[-1]
    assert line.startswith(f"ERRNO {errno.ENOSPC} ") and str(target) in line, line
    assert "No space left on device" in line
    assert list(tiny_disk.iterdir()) == []  # neither the file nor a temporary, nor a manifest


def test_a_checkpoint_on_a_full_disk_is_an_enospc_and_leaves_no_temporary(tiny_disk):
    target = tiny_disk / "02_il_flow_metaworld_s0.pt"
    with pytest.raises(OSError) as err:
        files.save_checkpoint({"w": torch.zeros(1 << 20)}, target)  # 4 MB
    assert err.value.errno == errno.ENOSPC and str(target) in str(err.value)
    assert list(tiny_disk.iterdir()) == []
    # the pipeline reads a cell's error text: this one counts as a full disk (exit 3)
    assert pipeline.worker.is_no_space(f"OSError: {err.value}")


def test_the_collect_command_says_disk_full(monkeypatch, capsys):
    from romanflow_lite.sim import collect

    def full(*a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "data/lite/metaworld_mt50.hdf5")
    monkeypatch.setattr(collect, "collect_benchmark", full)
    with pytest.raises(SystemExit) as exit_:
        collect.main(["metaworld", "--scale", "smoke"])
    assert exit_.value.code == collect.EXIT_DISK_FULL
    assert "collect: error: disk full: cannot write data/lite/metaworld_mt50.hdf5" in capsys.readouterr().err


def test_identical_weights_give_identical_checkpoint_bytes(tmp_path):
    torch.manual_seed(0)
    obj = {"model": torch.nn.Linear(4, 3).state_dict(), "config": {"steps": 3}}
    a = files.save_checkpoint(obj, tmp_path / "a" / "02_il_flow_s0.pt")
    b = files.save_checkpoint(obj, tmp_path / "b" / "other_name.pt")
    digest = lambda p: hashlib.sha256(p.read_bytes()).hexdigest()  # noqa: E731
    assert digest(a) == digest(b)
    assert torch.equal(files.load_checkpoint(a)["model"]["weight"], obj["model"]["weight"])


# ----------------------------------------------------------------------------- the stamp

def test_a_preset_edit_reruns_the_notebooks(series, tmp_path, monkeypatch):
    run(series, tmp_path, scale="smoke", only="00")
    stamp = json.loads((tmp_path / "run" / "notebooks" / "00_first.done.json").read_text())
    assert stamp["configs"]["metaworld"]["NFIQLConfig"]["beta"] == NFIQLConfig.at("smoke").beta
    record = run(series, tmp_path, scale="smoke", only="00")
    assert record["notebooks"]["00_first"]["skipped_last_run"]
    monkeypatch.setitem(NFIQLConfig.PRESETS, "smoke", {**NFIQLConfig.PRESETS["smoke"], "beta": 0.25})
    pipeline.stamps._preset_configs_json.cache_clear()
    try:
        record = run(series, tmp_path, scale="smoke", only="00")
    finally:
        pipeline.stamps._preset_configs_json.cache_clear()
    assert not record["notebooks"]["00_first"]["skipped_last_run"]


# ----------------------------------------------------------------------------- the data folder

def test_a_data_folder_that_is_a_file_is_one_line(series, tmp_path, monkeypatch, capsys):
    (tmp_path / "data").write_text("not a folder")
    with pytest.raises(pipeline.PipelineError, match=r"data folder .*data: .*data is a file, not a folder"):
        run(series, tmp_path, scale="smoke", data_dir=tmp_path / "data")
    monkeypatch.setattr(pipeline.request, "NOTEBOOKS_DIR", series)
    code = pipeline.main(["--scale", "smoke", "--run-dir", str(tmp_path / "run"),
                          "--data-dir", str(tmp_path / "data" / "inner")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "is a file, not a folder" in err[0]


# ----------------------------------------------------------------------------- HUBL input

def test_mc_returns_refuses_a_nan_reward():
    with pytest.raises(ValueError, match=r"mc_returns: rewards or dones are not finite at step\(s\) \[2\]"):
        hubl.mc_returns([0.0, 0.0, float("nan"), 1.0], [0, 0, 0, 1], 0.9)


def test_rank_lambdas_refuses_a_nan_score():
    with pytest.raises(ValueError, match=r"scores of trajectories \[1\] are not finite"):
        hubl.rank_lambdas([0.1, float("nan"), 0.3], 0.5)


def test_a_chunk_dataset_refuses_an_episode_with_a_nan_reward():
    rng = np.random.default_rng(0)
    eps = [make_episode(rng, 10, success_at=9) for _ in range(3)]
    eps[1].rewards[4] = np.nan
    with pytest.raises(datasets.DataError, match=r"ChunkDataset episode 1 .*rewards: contains NaN .*step 4"):
        chunks.ChunkDataset(eps, 3, ["state"], {"reach": 0})


@pytest.mark.parametrize("alpha", [1.5, -0.1, float("nan"), float("inf")])
def test_nfiql_config_refuses_an_alpha_outside_0_1(alpha):
    with pytest.raises(ValueError, match="NFIQLConfig.hubl_alpha must"):
        NFIQLConfig(hubl_alpha=alpha)


@pytest.mark.parametrize("field,value", [("beta", float("nan")), ("gamma", 1.5), ("tau", 1.0),
                                         ("clip", 0.0), ("critic_lr", float("inf"))])
def test_nfiql_config_refuses_non_finite_and_out_of_range_values(field, value):
    with pytest.raises(ValueError, match=f"NFIQLConfig.{field} must"):
        NFIQLConfig(**{field: value})


def test_every_nfiql_preset_passes_the_checks():
    from romanflow_lite.sim.benchmarks import BENCHMARKS
    for scale in config.SCALES:
        for record in BENCHMARKS.values():
            for task in (record.tasks if record.per_task else [None]):
                assert 0 <= record.config(NFIQLConfig, scale, task=task).hubl_alpha <= 1


# ----------------------------------------------------------------------------- signals

def _children(pid: int) -> list[int]:
    kids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()
            except (FileNotFoundError, ProcessLookupError):
                continue
            if int(stat[1]) == pid:
                kids.append(int(entry))
    return kids


def test_a_runner_killed_outright_takes_its_worker_and_kernel_with_it(series, tmp_path):
    write_notebook(series, "01_second", SLEEPER)
    (tmp_path / "driver.py").write_text(DRIVER)
    run_dir = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, str(tmp_path / "driver.py"), str(series), "--scale", "smoke",
                             "--run-dir", str(run_dir), "--data-dir", str(tmp_path / "data")],
                            stderr=subprocess.DEVNULL, start_new_session=True)
    pid_file = run_dir / "kernel.pid"
    for _ in range(600):
        if pid_file.exists() and pid_file.read_text():
            break
        time.sleep(0.1)
    kernel = int(pid_file.read_text())
    workers = _children(proc.pid)
    assert workers and _alive(kernel)
    proc.kill()
    proc.wait()
    # while the worker is stopping it holds the folder's lock: no runner works beside it
    with open(run_dir / ".pipeline.lock", "a+") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            held = False
        except BlockingIOError:
            held = True
    assert held or not any(_alive(w) for w in workers)
    for _ in range(300):
        if not _alive(kernel) and not any(_alive(w) for w in workers):
            break
        time.sleep(0.1)
    assert not _alive(kernel) and not any(_alive(w) for w in workers)
    run(series, tmp_path, scale="smoke", only="00", data_dir=tmp_path / "data")  # the folder is free


def test_ctrl_c_while_the_runner_imports_is_one_line(tmp_path):
    """SIGINT 0.5 s after start lands in the imports (checking an option imports torch)."""
    proc = subprocess.Popen([sys.executable, "-m", "romanflow_lite.tools.pipeline", "--scale", "smoke",
                             "--run-dir", str(tmp_path / "run"), "--only", "99",
                             "--option", "skip_evaluated=true"],
                            stderr=subprocess.PIPE, text=True)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == pipeline.EXIT_INTERRUPTED, stderr
    assert stderr.strip().splitlines() == [
        "pipeline: error: interrupted by the user (SIGINT) before any notebook started"]
