"""Every notebook of the series, executed top to bottom by the pipeline at smoke scale.

The series runs once, in order (later notebooks read what earlier ones wrote), into a temporary
run folder and data folder; each notebook then gets its own test result. The executed notebooks
and timings.json are copied to $ROMANFLOW_SMOKE_ARTIFACTS when that is set (CI keeps them).
After the series, each worked-solutions notebook (notebooks/solutions/NN_solutions.ipynb) runs
at smoke on the same run and data folders, so an exercise whose solution no longer works fails
here; its executed copy goes to $ROMANFLOW_SMOKE_ARTIFACTS/solutions/.
"""
import json
import os
import shutil
import time
import warnings

import pytest

from romanflow_lite.tools import pipeline

NOTEBOOKS = [nb.name for nb in pipeline.discover()]
# The series' convention: each notebook runs in at most 3 minutes at smoke. Wall time on a shared
# 2-core machine is noise, not a property of the code, so an overrun is reported (a warning in the
# test summary, and timings.json among the smoke artifacts), never a failure: speed targets are
# measured by benchmark commands (`python -m romanflow_lite.tools.bench`), not by timed tests.
SMOKE_BUDGET_S = 180
SOLUTIONS = sorted((pipeline.NOTEBOOKS_DIR / "solutions").glob("[0-9][0-9]_solutions.ipynb"))
# a solution reads its notebook's outputs and recomputes at small size: about 2 minutes at smoke
SOLUTION_BUDGET_S = 120


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("smoke")
    error = None
    try:
        pipeline.run_pipeline(scale="smoke", run_dir=root / "run", data_dir=root / "data")
    except pipeline.PipelineError as e:
        error = str(e)
    timings_path = root / "run" / "timings.json"
    if not timings_path.exists():  # the runner refused before running anything
        pytest.fail(f"the pipeline did not start: {error}")
    timings = json.loads(timings_path.read_text())
    keep = os.environ.get("ROMANFLOW_SMOKE_ARTIFACTS")
    if keep:
        shutil.copytree(root / "run", keep, dirs_exist_ok=True)
    return timings, error, root / "run"


@pytest.mark.notebook
@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs_at_smoke_scale(smoke_run, name):
    timings, error, _ = smoke_run
    entry = timings["notebooks"].get(name)
    if entry is None:
        pytest.fail(f"{name} did not run; the series stopped earlier: {error}")
    assert entry["ok"], error
    if entry["wall_s"] > SMOKE_BUDGET_S:
        warnings.warn(f"{name} took {entry['wall_s']:.0f} s at smoke scale, over the series' "
                      f"{SMOKE_BUDGET_S} s convention (a loaded machine?)")


@pytest.mark.notebook
@pytest.mark.parametrize("solution", SOLUTIONS, ids=lambda p: p.stem)
def test_solutions_run_at_smoke_scale(smoke_run, solution, tmp_path):
    """A solutions notebook on the smoke series' run and data folders, its self-checks included:
    any error in a cell fails. The papermill parameters are the pipeline's (TORCH_THREADS 1 where
    the notebook has it: the series is over, and the tiny smoke models gain nothing from two)."""
    import papermill

    timings, error, run_dir = smoke_run
    stage = next(nb.name for nb in pipeline.discover() if nb.number == solution.name[:2])
    if not timings["notebooks"].get(stage, {}).get("ok"):
        pytest.fail(f"{stage} did not finish at smoke, so its solutions cannot run: {error}")
    parameters = {"SCALE": "smoke", "SEED": 0, "RUN_DIR": str(run_dir), "DATA_DIR": str(run_dir.parent / "data")}
    if pipeline.request.declares(solution, "TORCH_THREADS"):
        parameters["TORCH_THREADS"] = 1
    executed = tmp_path / solution.name
    start = time.perf_counter()
    try:
        papermill.execute_notebook(str(solution), str(executed), parameters=parameters, kernel_name="python3",
                                   cwd=str(pipeline.REPO_ROOT), progress_bar=False)
    finally:
        keep = os.environ.get("ROMANFLOW_SMOKE_ARTIFACTS")
        if keep and executed.exists():
            os.makedirs(os.path.join(keep, "solutions"), exist_ok=True)
            shutil.copy(executed, os.path.join(keep, "solutions", solution.name))
    wall_s = time.perf_counter() - start
    if wall_s > SOLUTION_BUDGET_S:
        warnings.warn(f"{solution.name} took {wall_s:.0f} s at smoke scale, over its {SOLUTION_BUDGET_S} s "
                      "convention (a loaded machine?)")


@pytest.mark.notebook
def test_report_notebook_films_every_stage_and_writes_its_report(smoke_run):
    """Notebook 07 at smoke: each video decodes to the frame count and size it recorded, with
    the four stages side by side; the report holds the Table 1 shape and the paired claims."""
    from romanflow_lite.tools import video

    timings, error, run_dir = smoke_run
    if not timings["notebooks"].get("07_report", {}).get("ok"):
        pytest.fail(f"07_report did not finish: {error}")
    index = json.loads((run_dir / "videos" / "07_videos.json").read_text())
    assert index["videos"], "no video written"
    for v in index["videos"]:
        back = video.read_video(v["path"])
        assert back.shape == (v["frames"], v["height"], v["width"], 3), v["path"]
        assert set(v["success"]) == {"scripted expert", "IL", "NF-IQL", "One-Step"}, v["path"]
    text = (run_dir / "tables" / "07_report.md").read_text()
    assert "shaped like the paper's Table 1" in text and "NF-IQL - IL" in text


@pytest.mark.notebook
def test_reference_mode_replays_the_shipped_models_episode_by_episode(smoke_run, tmp_path, monkeypatch):
    """The smoke series made a reference (in a folder of its own, with its stage-seed-0 models
    shipped weights only); notebooks 02-07 in reference mode then train nothing, start from
    the shipped files byte for byte, and replay the first episodes of each evaluation with the
    outcomes the reference's evaluation log recorded."""
    from romanflow_lite import series, shipped
    from romanflow_lite.base.files import load_checkpoint, read_json, sha256_file
    from romanflow_lite.tools.report import replay
    from romanflow_lite.tools.report.reference import save_reference

    timings, error, run_dir = smoke_run
    if not all(e.get("ok") for e in timings["notebooks"].values()):
        pytest.fail(f"the smoke series did not finish, so it cannot be a reference: {error}")
    root = tmp_path / "reference"
    part = save_reference(run_dir, root)
    ship = sorted(p.name for p in (part / "checkpoints").glob("*.pt"))
    assert ship == sorted(f for _, f in shipped.shipped_files(list(shipped.SHIPPED)))
    provenance = read_json(part / "provenance.json")
    assert all(provenance["files"][f"checkpoints/{f}"] == sha256_file(part / "checkpoints" / f) for f in ship)

    monkeypatch.setenv("ROMANFLOW_REFERENCE_ROOT", str(root))
    ref_run = tmp_path / "run"
    pipeline.run_pipeline(scale="smoke", only="02,03,05,06,07", run_dir=ref_run,
                          data_dir=run_dir.parent / "data", reference=True)
    done = json.loads((ref_run / "timings.json").read_text())["notebooks"]
    assert all(e["ok"] for e in done.values()), done
    for f in ship:  # unpacked as shipped, never retrained or rewritten
        assert sha256_file(ref_run / "checkpoints" / f) == load_checkpoint(part / "checkpoints" / f)[
            "installed_sha256"], f
    trained = {p.name for p in (ref_run / "checkpoints").glob("0[2-5]_*.pt")} - set(ship)
    assert not trained, f"reference mode trained {sorted(trained)}"
    for key in ("il", "nfiql", "distill"):
        check = read_json(ref_run / "results" / f"{key}_replay.json")
        assert check["compared"] > 0 and check["equal"] == check["compared"], (key, check["line"])
        again = replay.episode_identity(read_json(ref_run / "results" / f"{key}_eval_log.json"),
                                        read_json(part / "results" / f"{key}_eval_log.json"))
        assert (again["compared"], again["equal"]) == (check["compared"], check["equal"])
    assert series.STUDENT in " ".join(ship)
    # over the budget, a new reference is refused and the old one stays whole
    before = {f.name: sha256_file(f) for f in (part / "checkpoints").iterdir()}
    monkeypatch.setattr(shipped, "BUDGET_BYTES", shipped.folder_bytes(part) // 2)
    with pytest.raises(ValueError, match="over the .* MB budget"):
        save_reference(run_dir, root)
    assert {f.name: sha256_file(f) for f in (part / "checkpoints").iterdir()} == before
    assert not list(root.rglob(".shipping-*"))
