"""The papermill runner on a tiny throwaway series: order, skipping by what was read, faults
(failure, full disk, killed kernel, Ctrl-C) as one line and an exit status, bad input."""
import errno
import fcntl
import hashlib
import json
import os
import signal
import subprocess
import sys
import time

import jupytext
import pytest

from romanflow_lite import series as manifest
from romanflow_lite.series import Notebook
from romanflow_lite.tools import pipeline

GOOD = '''# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"

# %%
import pathlib
out = pathlib.Path(RUN_DIR) / "tables"
out.mkdir(parents=True, exist_ok=True)
(out / "{name}.txt").write_text(f"{{SCALE}} {{SEED}} " + str(pathlib.Path.cwd()))
'''

FAILING = '''# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"

# %%
x = 1

# %%
assert x == 2, "deliberate failure"
'''

NO_PARAMETERS = '''# %%
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
'''


def write_notebook(folder, name, text):
    nb = jupytext.reads(text, fmt="py:percent")
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    jupytext.write(nb, folder / f"{name}.ipynb")


def declare(monkeypatch, outputs: dict, inputs: dict | None = None, times_code=()):
    """Stand in for the series manifest (romanflow_lite.series.SERIES, read when a run starts):
    each notebook number's declared outputs and inputs, and which notebooks time code."""
    inputs = inputs or {}
    monkeypatch.setattr(manifest, "SERIES", tuple(
        Notebook(number, f"{number}_test", outputs=tuple(files), reads_files=tuple(inputs.get(number, ())),
                 times_code=number in times_code) for number, files in outputs.items()))


@pytest.fixture
def series(tmp_path, monkeypatch):
    nbdir = tmp_path / "notebooks"
    nbdir.mkdir()
    write_notebook(nbdir, "00_first", GOOD.format(name="first"))
    write_notebook(nbdir, "01_second", GOOD.format(name="second"))
    declare(monkeypatch, {
        "00": ["{run_dir}/tables/first.txt"],
        "01": ["{run_dir}/tables/second.txt"],
        "02": ["{run_dir}/tables/never.txt"],
    })
    return nbdir


def run(series, tmp_path, **kw):
    kw.setdefault("run_dir", tmp_path / "run")
    return pipeline.run_pipeline(notebooks_dir=series, cwd=tmp_path, **kw)


def test_runs_in_order_passes_parameters_and_records_timings(series, tmp_path):
    record = run(series, tmp_path, scale="smoke", seed=7)
    text = (tmp_path / "run" / "tables" / "first.txt").read_text()
    assert text == f"smoke 7 {tmp_path}"  # parameters injected, cwd = the given root
    assert (tmp_path / "run" / "notebooks" / "01_second.ipynb").exists()
    timings = json.loads((tmp_path / "run" / "timings.json").read_text())
    assert timings == json.loads(json.dumps(record))
    for name in ("00_first", "01_second"):
        entry = timings["notebooks"][name]
        assert entry["ok"] and entry["wall_s"] > 0
        assert 10 < entry["peak_rss_mb"] < 4000  # a real kernel's resident memory, in MB
    assert timings["versions"]["papermill"] != "not installed"
    assert timings["scale"] == "smoke"


def test_skips_done_notebooks_unless_forced(series, tmp_path, capsys):
    run(series, tmp_path, scale="smoke")
    marker = tmp_path / "run" / "tables" / "first.txt"
    before = marker.stat().st_mtime_ns
    run(series, tmp_path, scale="smoke")
    assert marker.stat().st_mtime_ns == before
    assert "skip 00_first" in capsys.readouterr().err
    marker.write_text("edited")  # an output that is not what the notebook wrote is stale
    run(series, tmp_path, scale="smoke", only="00")
    assert marker.read_text().startswith("smoke")
    before = marker.stat().st_mtime_ns
    run(series, tmp_path, scale="smoke", force=True, only="00")
    assert marker.stat().st_mtime_ns != before


def test_a_glob_output_names_the_files_the_notebook_writes(series, tmp_path, monkeypatch):
    """A glob output (notebook 00's robosuite_*.hdf5) matches nothing before the first run: it is
    checked against what the notebook wrote, not against what was there when it started."""
    declare(monkeypatch, {"00": ["{run_dir}/tables/fir*.txt"], "01": ["{run_dir}/tables/second.txt"]})
    run(series, tmp_path, scale="smoke")
    timings = json.loads((tmp_path / "run" / "timings.json").read_text())
    assert timings["notebooks"]["00_first"]["status"] == "ok"


def test_stale_outputs_are_rerun(series, tmp_path):
    run(series, tmp_path, scale="smoke")
    first = tmp_path / "run" / "tables" / "first.txt"
    second = tmp_path / "run" / "tables" / "second.txt"
    run(series, tmp_path, scale="smoke", seed=3)  # another seed: both are stale
    assert first.read_text().startswith("smoke 3") and second.read_text().startswith("smoke 3")
    before = second.stat().st_mtime_ns
    run(series, tmp_path, scale="smoke", seed=3, force=True, only="00")
    run(series, tmp_path, scale="smoke", seed=3)  # 01 reads nothing 00 makes: still done
    assert second.stat().st_mtime_ns == before
    write_notebook(series, "01_second", GOOD.format(name="second") + "\n# edited\n")
    run(series, tmp_path, scale="smoke", seed=3)  # the notebook's source changed
    assert second.stat().st_mtime_ns != before


def test_failed_notebook_is_not_done_even_if_it_wrote_outputs(series, tmp_path, monkeypatch):
    write_notebook(series, "02_broken", GOOD.format(name="never") + "\n# %%\nassert False, 'late'\n")
    with pytest.raises(pipeline.PipelineError, match="late"):
        run(series, tmp_path, scale="smoke")
    assert (tmp_path / "run" / "tables" / "never.txt").exists()
    with pytest.raises(pipeline.PipelineError, match="late"):  # tried again, not skipped
        run(series, tmp_path, scale="smoke")


def test_only_selects_by_number(series, tmp_path):
    run(series, tmp_path, scale="smoke", only="1")
    assert not (tmp_path / "run" / "tables" / "first.txt").exists()
    assert (tmp_path / "run" / "tables" / "second.txt").exists()


def test_failure_names_notebook_and_cell_and_keeps_partial(series, tmp_path):
    write_notebook(series, "02_broken", FAILING)
    with pytest.raises(pipeline.PipelineError) as err:
        run(series, tmp_path, scale="smoke")
    message = str(err.value)
    assert "02_broken.ipynb" in message
    assert "deliberate failure" in message and "assert x == 2" in message
    assert "\n" not in message and "in cell 3" in message
    partial = tmp_path / "run" / "notebooks" / "02_broken.failed.ipynb"
    assert f"partial notebook kept at {partial}" in message
    cells = json.loads(partial.read_text())["cells"]
    assert any(c.get("outputs") for c in cells if c["cell_type"] == "code")
    assert not (tmp_path / "run" / "notebooks" / "02_broken.ipynb").exists()
    assert err.value.code == pipeline.EXIT_NOTEBOOK
    entry = json.loads((tmp_path / "run" / "timings.json").read_text())["notebooks"]["02_broken"]
    assert entry["ok"] is False and entry["status"] == "failed"
    assert entry["cell_index"] == 3 and "deliberate failure" in entry["error"]


def test_unknown_scale(series, tmp_path):
    with pytest.raises(ValueError, match="unknown scale 'huge'.*smoke, lite, full"):
        run(series, tmp_path, scale="huge")


def test_only_naming_no_notebook(series, tmp_path):
    with pytest.raises(pipeline.PipelineError, match=r"'07' names no notebook; available: 00, 01"):
        run(series, tmp_path, scale="smoke", only="00,07")
    with pytest.raises(pipeline.PipelineError, match="names no notebook"):
        run(series, tmp_path, scale="smoke", only=",")


def test_notebook_without_parameters_cell(series, tmp_path):
    write_notebook(series, "02_noparams", NO_PARAMETERS)
    with pytest.raises(pipeline.PipelineError, match=r"02_noparams.ipynb: the first code cell is not tagged 'parameters'"):
        run(series, tmp_path, scale="smoke")
    assert not (tmp_path / "run" / "tables" / "first.txt").exists()  # checked before running any


def test_notebook_without_declared_outputs(series, tmp_path, monkeypatch):
    declare(monkeypatch, {"00": ["{run_dir}/x"]})
    with pytest.raises(pipeline.PipelineError, match="01_second.ipynb: no declared outputs"):
        run(series, tmp_path, scale="smoke")
    assert not (tmp_path / "run" / "tables" / "first.txt").exists()  # checked before running any


def test_run_dir_not_writable(series, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(pipeline.PipelineError, match=f"run folder {blocker}/run is not writable"):
        run(series, tmp_path, scale="smoke", run_dir=blocker / "run")


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write into a read-only folder")
def test_read_only_run_dir(series, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    with pytest.raises(pipeline.PipelineError, match="is not writable"):
        run(series, tmp_path, scale="smoke", run_dir=ro / "run")


def test_cli_reports_errors_without_traceback():
    proc = subprocess.run([sys.executable, "-m", "romanflow_lite.tools.pipeline", "--scale", "medium"],
                          capture_output=True, text=True)
    assert proc.returncode == pipeline.EXIT_REQUEST == 2
    assert "pipeline: error: unknown scale 'medium'" in proc.stderr
    assert "Traceback" not in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "romanflow_lite.tools.pipeline", "--scale", "smoke",
                           "--only", "99"], capture_output=True, text=True)
    assert proc.returncode == 2 and "'99' names no notebook" in proc.stderr


# ------------------------------------------------------------------ provenance: what was read
COPY = '''# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"

# %%
import pathlib
run, data = pathlib.Path(RUN_DIR), pathlib.Path(DATA_DIR)
with open(run / "ran.log", "a") as log:
    log.write("@NAME@\\n")
dst = (@DST@)
dst.parent.mkdir(parents=True, exist_ok=True)
dst.write_bytes((@SRC@).read_bytes())
'''


def copy_notebook(folder, name, src, dst):
    write_notebook(folder, name, COPY.replace("@NAME@", name).replace("@SRC@", src).replace("@DST@", dst))


def write_dataset(path, content: bytes, manifest=True):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content)
    if manifest:  # as datasets.write_dataset does: sha256 and size of the file, written after it
        (path.parent / f"{path.name}.manifest.json").write_text(json.dumps(
            {"file": path.name, "sha256": hashlib.sha256(content).hexdigest(), "bytes": len(content)}))


@pytest.fixture
def chain(tmp_path, monkeypatch):
    """00 reads nothing; 01 trains on a dataset; 02 evaluates 01's checkpoint."""
    nbdir = tmp_path / "notebooks"
    nbdir.mkdir()
    copy_notebook(nbdir, "00_make", 'run / "ran.log"', 'run / "tables" / "made.txt"')
    copy_notebook(nbdir, "01_train", 'data / SCALE / "ds.hdf5"', 'run / "checkpoints" / "01_model.pt"')
    copy_notebook(nbdir, "02_eval", 'run / "checkpoints" / "01_model.pt"', 'run / "tables" / "eval.txt"')
    declare(monkeypatch, {"00": ["{run_dir}/tables/made.txt"], "01": ["{run_dir}/checkpoints/01_model.pt"],
                          "02": ["{run_dir}/tables/eval.txt"]},
            inputs={"01": ["{data_dir}/{scale}/ds.hdf5"], "02": ["{run_dir}/checkpoints/01_*.pt"]})
    write_dataset(tmp_path / "data" / "smoke" / "ds.hdf5", b"nine episodes")
    return nbdir


def ran(tmp_path) -> list[str]:
    log = tmp_path / "run" / "ran.log"
    text = log.read_text().split() if log.exists() else []
    log.unlink(missing_ok=True)
    return text


def run_chain(chain, tmp_path, **kw):
    run(chain, tmp_path, scale="smoke", data_dir=tmp_path / "data", **kw)
    return ran(tmp_path)


def test_changed_data_reruns_what_reads_it_and_nothing_else(chain, tmp_path):
    dataset = tmp_path / "data" / "smoke" / "ds.hdf5"
    assert run_chain(chain, tmp_path) == ["00_make", "01_train", "02_eval"]
    assert run_chain(chain, tmp_path) == []
    stamp = json.loads((tmp_path / "run" / "notebooks" / "01_train.done.json").read_text())
    assert stamp["inputs"] == {str(dataset): hashlib.sha256(b"nine episodes").hexdigest()}
    # `collect ... --force` made new data: the reader reruns, through its new checkpoint the
    # evaluation too; 00 reads nothing and stays skipped
    write_dataset(dataset, b"two episodes")
    assert run_chain(chain, tmp_path) == ["01_train", "02_eval"]
    assert (tmp_path / "run" / "tables" / "eval.txt").read_bytes() == b"two episodes"
    # re-executing 01 writes the same checkpoint: 02's input did not change, so it is skipped
    assert run_chain(chain, tmp_path, force=True, only="01") == ["01_train"]
    assert run_chain(chain, tmp_path) == []


def test_a_dataset_newer_than_its_manifest_is_hashed(tmp_path):
    dataset = tmp_path / "ds.hdf5"
    write_dataset(dataset, b"abc")
    manifest = tmp_path / "ds.hdf5.manifest.json"
    manifest.write_text(json.dumps({"sha256": "from-manifest", "bytes": 3}))
    assert pipeline.file_sha256(dataset) == "from-manifest"  # cheap: the file is not read
    os.utime(manifest, (1, 1))  # the file changed after its manifest was written
    assert pipeline.file_sha256(dataset) == hashlib.sha256(b"abc").hexdigest()
    manifest.write_text(json.dumps({"sha256": "from-manifest", "bytes": 4}))  # another size
    assert pipeline.file_sha256(dataset) == hashlib.sha256(b"abc").hexdigest()
    manifest.unlink()
    assert pipeline.file_sha256(dataset) == hashlib.sha256(b"abc").hexdigest()
    assert pipeline.file_sha256(tmp_path / "missing") is None


def test_fresh_deletes_the_selected_notebooks_checkpoints(chain, tmp_path):
    assert run_chain(chain, tmp_path) == ["00_make", "01_train", "02_eval"]
    ckpts = tmp_path / "run" / "checkpoints"
    (ckpts / "01_other_s1.pt").write_text("old")
    (ckpts / "00_keep.pt").write_text("kept")
    assert run_chain(chain, tmp_path, fresh=True, only="01") == ["01_train"]
    assert not (ckpts / "01_other_s1.pt").exists() and (ckpts / "00_keep.pt").exists()
    assert (ckpts / "01_model.pt").read_bytes() == b"nine episodes"


def test_notebook_without_declared_inputs(series, tmp_path, monkeypatch):
    """What a notebook reads is declared with its entry in the manifest: a notebook without one
    cannot silently skip over changed data either."""
    declare(monkeypatch, {"00": []})
    with pytest.raises(pipeline.PipelineError, match=r"01_second.ipynb: no declared outputs or inputs "
                       r"for notebook 01: it has no entry in romanflow_lite/series.py SERIES.*"
                       r"the datasets and checkpoints it reads \(none if it reads none\)"):
        run(series, tmp_path, scale="smoke")


# ------------------------------------------------------------------ faults: one line, exit status
def test_disk_full_in_the_runners_own_writes(series, tmp_path, monkeypatch):
    real = pipeline.errors.write_json  # the runner's own writes (errors.save_json)

    def full_for(suffix):
        def write_json(path, obj):
            if str(path).endswith(suffix):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
            return real(path, obj)
        return write_json

    monkeypatch.setattr(pipeline.errors, "write_json", full_for("00_first.done.json"))
    with pytest.raises(pipeline.PipelineError) as err:
        run(series, tmp_path, scale="smoke", only="00")
    assert err.value.code == pipeline.EXIT_DISK_FULL
    assert str(err.value) == (f"notebook 00_first.ipynb ran, but disk full: cannot write "
                              f"{tmp_path}/run/notebooks/00_first.done.json (the stamp of "
                              f"00_first.ipynb): No space left on device")
    executed = tmp_path / "run" / "notebooks" / "00_first.ipynb"
    json.loads(executed.read_text())  # renamed into place whole
    assert not list(executed.parent.glob(".*.tmp"))
    monkeypatch.setattr(pipeline.errors, "write_json", full_for("timings.json"))
    with pytest.raises(pipeline.PipelineError, match=r"^disk full: cannot write .*/timings.json "
                       r"\(before running 00_first.ipynb\)") as err:
        run(series, tmp_path, scale="smoke", only="00")
    assert err.value.code == 3


DISK_FULL_CELL = '''# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"

# %%
import errno, os
raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "results/big.hdf5")
'''

KILLED_CELL = '''# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"

# %%
import os
os.kill(os.getpid(), 9)  # as the out-of-memory killer would
'''


def test_disk_full_in_a_cell(series, tmp_path):
    write_notebook(series, "02_full", DISK_FULL_CELL)
    with pytest.raises(pipeline.PipelineError) as err:
        run(series, tmp_path, scale="smoke", only="02")
    assert err.value.code == pipeline.EXIT_DISK_FULL
    assert "notebook 02_full.ipynb hit a full disk in cell 2" in str(err.value)
    assert "No space left on device" in str(err.value)
    entry = json.loads((tmp_path / "run" / "timings.json").read_text())["notebooks"]["02_full"]
    assert entry["status"] == "disk_full" and entry["cell_index"] == 2


def test_killed_kernel_names_signal_and_cell(series, tmp_path):
    run(series, tmp_path, scale="smoke", only="00")
    write_notebook(series, "02_killed", KILLED_CELL)
    with pytest.raises(pipeline.PipelineError) as err:
        run(series, tmp_path, scale="smoke")
    message = str(err.value)
    assert err.value.code == pipeline.EXIT_KERNEL_DIED
    assert message.startswith("notebook 02_killed.ipynb lost its kernel in cell 2")
    assert "'import os'" in message and "kernel killed by SIGKILL (out of memory?)" in message
    notebooks = tmp_path / "run" / "notebooks"
    assert (notebooks / "02_killed.failed.ipynb").exists() and not list(notebooks.glob(".*.tmp"))
    timings = json.loads((tmp_path / "run" / "timings.json").read_text())["notebooks"]
    assert timings["02_killed"]["status"] == "kernel_died" and timings["02_killed"]["cell_index"] == 2
    assert timings["00_first"]["status"] == "ok" and timings["00_first"]["skipped_last_run"]


SLEEPER = '''# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"

# %%
import os, pathlib, time
pathlib.Path(RUN_DIR, "kernel.pid").write_text(str(os.getpid()))
time.sleep(120)
'''

DRIVER = '''import json, sys
from pathlib import Path
from romanflow_lite import series
from romanflow_lite.series import Notebook
from romanflow_lite.tools import pipeline
pipeline.request.NOTEBOOKS_DIR = Path(sys.argv[1])
series.SERIES = (Notebook("00", "00_first", outputs=("{run_dir}/tables/first.txt",)),
                 Notebook("01", "01_second", outputs=("{run_dir}/tables/second.txt",)))
sys.exit(pipeline.main(sys.argv[2:]))
'''


def _alive(pid: int) -> bool:
    try:
        state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")  # a zombie waiting for a parent to reap it is gone


@pytest.mark.parametrize("to,jobs", [("runner", 1), ("process group", 1),  # kill -INT, a terminal's Ctrl-C
                                     ("process group", 2)])                # ... in a --jobs run
def test_ctrl_c_stops_the_kernel_records_and_exits_130(series, tmp_path, to, jobs):
    (tmp_path / "driver.py").write_text(DRIVER)
    args = [sys.executable, str(tmp_path / "driver.py"), str(series), "--scale", "smoke",
            "--run-dir", str(tmp_path / "run"), "--data-dir", str(tmp_path / "data"), "--jobs", str(jobs)]
    assert subprocess.run(args, capture_output=True).returncode == 0
    write_notebook(series, "01_second", SLEEPER)  # the previous run's 01 was ok
    proc = subprocess.Popen(args, stderr=subprocess.PIPE, text=True, start_new_session=True)
    pid_file = tmp_path / "run" / "kernel.pid"
    for _ in range(600):
        if pid_file.exists() and pid_file.read_text():
            break
        time.sleep(0.1)
    kernel = int(pid_file.read_text())
    if to == "runner":
        proc.send_signal(signal.SIGINT)
    else:
        os.killpg(proc.pid, signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == pipeline.EXIT_INTERRUPTED
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("pipeline: error: notebook 01_second.ipynb was interrupted in cell 2")
    assert "time.sleep(120)" not in last and "'import os, pathlib, time'" in last
    assert "interrupted by the user (SIGINT)" in last and "Traceback" not in stderr
    for _ in range(50):
        if not _alive(kernel):
            break
        time.sleep(0.1)
    assert not _alive(kernel)
    entry = json.loads((tmp_path / "run" / "timings.json").read_text())["notebooks"]["01_second"]
    assert entry["status"] == "interrupted" and entry["ok"] is False and entry["cell_index"] == 2


def test_orphaned_temporaries_are_removed_and_the_run_dir_is_locked(series, tmp_path):
    run_dir, data = tmp_path / "run", tmp_path / "data" / "smoke"
    old = time.time() - 3600
    orphans = [run_dir / "checkpoints" / ".02_il_flow.pt.k3j_x9a2.tmp",
               data / ".metaworld_mt50.hdf5.a1b2c3d4.tmp"]
    fresh = run_dir / "tables" / ".x.csv.zzzzzzzz.tmp"  # maybe still being written
    other = run_dir / ".notes.tmp"  # not a name atomic_path makes
    for path in orphans + [fresh, other]:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("partial")
    for path in orphans + [other]:
        os.utime(path, (old, old))
    with open(run_dir / ".pipeline.lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        held.write("4242")
        held.flush()
        with pytest.raises(pipeline.PipelineError, match=r"another pipeline \(pid 4242\) is running in"):
            run(series, tmp_path, scale="smoke", only="00", data_dir=tmp_path / "data")
    assert all(p.exists() for p in orphans)  # not touched while another runner may own them
    run(series, tmp_path, scale="smoke", only="00", data_dir=tmp_path / "data")
    assert not any(p.exists() for p in orphans)
    assert fresh.exists() and other.exists()


WORKER_ON_A_FULL_DISK = '''import errno, os, sys
import papermill.iorw as iorw
from romanflow_lite.tools import pipeline
saves = []
real = iorw.LocalHandler.write
def write(self, buf, path):  # papermill saves after each cell; the third save meets a full disk
    saves.append(path)
    if len(saves) < 3:
        return real(self, buf, path)
    with open(path, "w") as f:
        f.write(buf[: len(buf) // 2])
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)
iorw.LocalHandler.write = write
pipeline.main(["--_worker", sys.argv[1]])
'''


def test_disk_full_while_papermill_saves_the_executed_notebook(series, tmp_path):
    (tmp_path / "driver.py").write_text(WORKER_ON_A_FULL_DISK)
    out = tmp_path / ".00_first.ipynb.abcdefgh.tmp"
    spec = json.dumps({"input": str(series / "00_first.ipynb"), "output": str(out),
                       "parameters": {"RUN_DIR": str(tmp_path / "run")}, "cwd": str(tmp_path)})
    proc = subprocess.run([sys.executable, str(tmp_path / "driver.py"), spec],
                          stdout=subprocess.PIPE, text=True, timeout=300)
    result = json.loads(proc.stdout.split("ROMANFLOW_RESULT ")[-1])
    assert result["status"] == "disk_full"
    assert result["error"] == "cannot write the executed notebook: No space left on device"
    note = pipeline.execute.keep_executed(out, tmp_path / "00_first.ipynb", tmp_path / "00_first.failed.ipynb",
                                          ok=False)
    assert note == "; no partial notebook kept (it could not be written whole)"
    assert not out.exists() and not (tmp_path / "00_first.failed.ipynb").exists()


def test_the_stamp_ignores_outputs_lab_saves_into_the_notebook(tmp_path):
    nb = jupytext.reads(GOOD.format(name="x"), fmt="py:percent")
    path = tmp_path / "00_x.ipynb"
    jupytext.write(nb, path)
    before = pipeline.source_sha256(path)
    data = json.loads(path.read_text())
    data["cells"][1]["outputs"] = [{"output_type": "stream", "name": "stdout", "text": "hi\n"}]
    data["cells"][1]["execution_count"] = 3
    path.write_text(json.dumps(data))
    assert pipeline.source_sha256(path) == before        # autosaved outputs: still done
    data["cells"][0]["source"] = 'SCALE = "smoke"'
    path.write_text(json.dumps(data))
    assert pipeline.source_sha256(path) != before        # an edited cell: stale


# ----------------------------------------------------------------------------- --jobs

TIMED = '''# %% tags=["parameters"]
SCALE = "lite"
SEED = 0
RUN_DIR = "runs/lite"
DATA_DIR = "data"
TORCH_THREADS = 9

# %%
import json, pathlib, time
start = time.time()
time.sleep({sleep})
assert {ok}, "deliberate failure"
out = pathlib.Path(RUN_DIR) / "tables"
out.mkdir(parents=True, exist_ok=True)
(out / "{name}.json").write_text(json.dumps(dict(start=start, end=time.time(), threads=TORCH_THREADS)))
'''


@pytest.fixture
def parallel(tmp_path, monkeypatch):
    """00 and 01 read nothing; 02 reads 00's output; 03 reads nothing but times code."""
    nbdir = tmp_path / "notebooks"
    nbdir.mkdir()
    for name in ("00_a", "01_b", "02_c", "03_d"):
        write_notebook(nbdir, name, TIMED.format(name=name[3:], sleep=3, ok=True))
    declare(monkeypatch, {k: [f"{{run_dir}}/tables/{n}.json"]
                          for k, n in {"00": "a", "01": "b", "02": "c", "03": "d"}.items()},
            inputs={"02": ["{run_dir}/tables/a.json"]}, times_code={"03"})
    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    return nbdir


def spans(tmp_path) -> dict:
    return {p.stem: json.loads(p.read_text()) for p in (tmp_path / "run" / "tables").glob("*.json")}


def test_prerequisites_of_the_series_let_04_and_05_run_together():
    needs = pipeline.prerequisites(pipeline.discover())
    assert "03_nfiql" in needs["04_hubl"] and "03_nfiql" in needs["05_distillation"]
    assert "04_hubl" not in needs["05_distillation"]            # independent: --jobs 2 runs both
    assert "05_distillation" in needs["06_latency"] and needs["01_arnf_likelihood"] == []
    assert set(needs["07_report"]) == {nb.name for nb in pipeline.discover()[:7]} - {"01_arnf_likelihood"}


def test_jobs_run_independent_notebooks_together_and_dependents_after(parallel, tmp_path):
    record = run(parallel, tmp_path, jobs=2)
    s = spans(tmp_path)
    assert s["a"]["start"] < s["b"]["end"] and s["b"]["start"] < s["a"]["end"]  # 00 and 01 overlapped
    assert s["c"]["start"] >= s["a"]["end"]                                     # 02 waited for 00
    others = [s[k] for k in "abc"]
    assert all(o["end"] <= s["d"]["start"] or o["start"] >= s["d"]["end"] for o in others)  # 03 alone
    assert s["a"]["threads"] == s["b"]["threads"] == 2       # shared: cpu_count 4 // 2 jobs
    assert s["d"]["threads"] == 9                             # alone: the notebook's own default
    assert record["jobs"] == 2 and all(e["ok"] for e in record["notebooks"].values())
    assert record["notebooks"]["00_a"]["torch_threads"] == 2
    again = run(parallel, tmp_path, jobs=2)                   # a second run skips them all
    assert all(e["skipped_last_run"] for e in again["notebooks"].values())


def test_a_failure_in_a_parallel_run_stops_what_depends_on_it(parallel, tmp_path):
    write_notebook(parallel, "00_a", TIMED.format(name="a", sleep=1, ok=False))
    with pytest.raises(pipeline.PipelineError, match=r"00_a.*deliberate failure") as err:
        run(parallel, tmp_path, jobs=2)
    assert err.value.code == pipeline.EXIT_NOTEBOOK
    s = spans(tmp_path)
    assert "b" in s and "c" not in s          # 01 ran beside it; 02 (reads 00) never started
    with pytest.raises(pipeline.PipelineError, match="--jobs must be a whole number"):
        run(parallel, tmp_path, jobs=0)
