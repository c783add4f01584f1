"""The papermill runner on a tiny throwaway series: order, skipping, failures, bad input."""
import json
import os
import subprocess
import sys

import jupytext
import pytest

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


@pytest.fixture
def series(tmp_path, monkeypatch):
    nbdir = tmp_path / "notebooks"
    nbdir.mkdir()
    write_notebook(nbdir, "00_first", GOOD.format(name="first"))
    write_notebook(nbdir, "01_second", GOOD.format(name="second"))
    monkeypatch.setattr(pipeline, "OUTPUTS", {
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
    marker.write_text("kept")
    run(series, tmp_path, scale="smoke")
    assert marker.read_text() == "kept"
    assert "skip 00_first" in capsys.readouterr().err
    run(series, tmp_path, scale="smoke", force=True, only="00")
    assert marker.read_text().startswith("smoke")


def test_stale_outputs_are_rerun(series, tmp_path):
    run(series, tmp_path, scale="smoke")
    first = tmp_path / "run" / "tables" / "first.txt"
    second = tmp_path / "run" / "tables" / "second.txt"
    first.write_text("old")
    second.write_text("old")
    run(series, tmp_path, scale="smoke", seed=3)  # another seed: both are stale
    assert first.read_text().startswith("smoke 3") and second.read_text().startswith("smoke 3")
    second.write_text("old")
    run(series, tmp_path, scale="smoke", seed=3, force=True, only="00")
    run(series, tmp_path, scale="smoke", seed=3)  # 00 unchanged, 01 still done: both skipped
    assert second.read_text() == "old"
    run(series, tmp_path, scale="smoke", seed=3, force=True)  # upstream rerun: downstream too
    assert second.read_text().startswith("smoke 3")
    second.write_text("old")
    write_notebook(series, "01_second", GOOD.format(name="second") + "\n# edited\n")
    run(series, tmp_path, scale="smoke", seed=3)  # the notebook's source changed
    assert second.read_text().startswith("smoke 3")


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
    partial = tmp_path / "run" / "notebooks" / "02_broken.ipynb"
    assert partial.exists()
    cells = json.loads(partial.read_text())["cells"]
    assert any(c.get("outputs") for c in cells if c["cell_type"] == "code")
    assert json.loads((tmp_path / "run" / "timings.json").read_text())[
        "notebooks"]["02_broken"]["ok"] is False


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
    monkeypatch.setattr(pipeline, "OUTPUTS", {"00": ["{run_dir}/x"]})
    with pytest.raises(pipeline.PipelineError, match="01_second.ipynb: no declared outputs"):
        run(series, tmp_path, scale="smoke")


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
    assert proc.returncode == 1
    assert "pipeline: error: unknown scale 'medium'" in proc.stderr
    assert "Traceback" not in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "romanflow_lite.tools.pipeline", "--scale", "smoke",
                           "--only", "99"], capture_output=True, text=True)
    assert proc.returncode == 1 and "'99' names no notebook" in proc.stderr
