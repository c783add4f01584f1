"""Each notebook's wall time, on its first page and in the README's series table, generated from
recorded runs so that what a notebook says about its time stays true.

    lite             the committed lite reference (`data/reference/lite/*/`): per notebook, the
                     wall time its timings.json records, or, for a run made as cluster jobs, the
                     sum of its jobs' wall times (what one machine running them in turn needs),
                     summed over the reference's parts;
    smoke, reference mode
                     `data/reference/times.json`, recorded from a smoke run and from a
                     reference-mode run (`pipeline --reference`) by
                     `python -m romanflow_lite.tools.report times --record smoke|reference --run-dir RUN`.

`python -m romanflow_lite.tools.report times` rewrites the notebooks' `**Time:**` lines and the
README's column from these; `--check` only says whether they are current (tests/test_times.py).
"""
from __future__ import annotations

import re
import time
from pathlib import Path

from ...base.files import PROJECT_ROOT, read_json, write_json, write_text
from .reference import REFERENCE_ROOT, reference_parts

TIMES_FILE = "times.json"
MODES = ("smoke", "lite", "reference")
LINE = re.compile(r"^# \*\*Time:\*\*.*$", re.M)
MACHINE = "the 2-core CPU"


def times_path(root=None) -> Path:
    return Path(REFERENCE_ROOT if root is None else root) / TIMES_FILE


def part_times(part: Path) -> dict[str, float]:
    """{notebook name: wall s} of one reference part (cluster job records summed when present)."""
    timings = read_json(part / "timings.json") if (part / "timings.json").exists() else {}
    out = {name: float(e["wall_s"]) for name, e in (timings.get("notebooks") or {}).items()
           if e.get("ok") and e.get("wall_s") is not None}
    jobs = sorted((part / "notebooks" / "jobs").glob("*.json")) if (part / "notebooks" / "jobs").is_dir() else []
    by_number: dict[str, float] = {}
    for path in jobs:
        if path.name.endswith(".timings.json"):
            continue
        record = read_json(path)
        if record.get("status") == "ok" and record.get("wall_s") is not None:
            number = path.stem[:2]
            by_number[number] = by_number.get(number, 0.0) + float(record["wall_s"])
    for name in list(out):
        if name[:2] in by_number:
            out[name] = by_number[name[:2]]
    return out


def _per_benchmark(name: str) -> bool:
    """Whether a notebook does a part of its work per benchmark (it has a BENCHMARKS parameter):
    in a reference of one run per benchmark its times add up; one without (00, 01) repeated the
    same work in each run, so its time is the longest run's."""
    from ..pipeline.request import declares
    path = PROJECT_ROOT / "notebooks" / f"{name}.ipynb"
    return not path.exists() or declares(path, "BENCHMARKS")


def recorded_times(root=None) -> dict[str, dict[str, float]]:
    """{mode: {notebook name: wall s}} for smoke, lite and reference mode (a mode or notebook
    without a record is missing)."""
    lite: dict[str, float] = {}
    for part in reference_parts("lite", REFERENCE_ROOT if root is None else root):
        for name, s in part_times(part).items():
            lite[name] = lite.get(name, 0.0) + s if _per_benchmark(name) else max(lite.get(name, 0.0), s)
    recorded = read_json(times_path(root)) if times_path(root).exists() else {}
    return {"smoke": dict(recorded.get("smoke", {}).get("notebooks", {})), "lite": lite,
            "reference": dict(recorded.get("reference", {}).get("notebooks", {}))}


def record(mode: str, run_dir: str | Path, root=None) -> dict:
    """Store a smoke or reference-mode run's wall time per notebook (its timings.json) in
    times.json; the notebooks' lines are then regenerated from it."""
    if mode not in ("smoke", "reference"):
        raise ValueError(f"times --record: mode must be smoke or reference, got {mode!r} (lite comes from the reference)")
    path = Path(run_dir) / "timings.json"
    if not path.exists():
        raise FileNotFoundError(f"{path}: not found; is {run_dir} a pipeline run folder?")
    timings = read_json(path)
    want = "smoke" if mode == "smoke" else "lite"
    if timings.get("scale") != want:
        raise ValueError(f"{path}: scale {timings.get('scale')!r}; a {mode} record needs a {want} run")
    if mode == "reference":  # the pipeline's stamps say whether its notebooks ran in reference mode
        stamps = sorted((Path(run_dir) / "notebooks").glob("*.done.json"))
        if not stamps or not all(read_json(s).get("reference") for s in stamps):
            raise ValueError(f"{run_dir}: not a reference-mode run (its notebooks' stamps lack "
                             "reference: true); make one with pipeline --reference")
    notebooks = {n: round(float(e["wall_s"]), 1) for n, e in (timings.get("notebooks") or {}).items()
                 if e.get("ok") and not e.get("skipped_last_run") and e.get("wall_s") is not None}
    if not notebooks:
        raise ValueError(f"{path}: no notebook ran to the end in its last run; nothing to record")
    everything = read_json(times_path(root)) if times_path(root).exists() else {}
    everything[mode] = {"notebooks": notebooks, "recorded": time.strftime("%Y-%m-%d"),
                        "run_dir": Path(run_dir).name, "cpu_count": timings.get("cpu_count"),
                        "torch_threads": timings.get("torch_threads")}
    write_json(times_path(root), everything)
    return everything[mode]


def minutes(seconds: float | None) -> str:
    if seconds is None:
        return "not measured yet"
    if seconds < 45:
        return "under 1 min"
    m = seconds / 60
    return f"about {m:.0f} min" if m >= 9.5 else f"about {m:.1f} min".replace(".0 min", " min")


def time_line(name: str, times: dict) -> str:
    """The notebook's `**Time:**` line (a markdown comment line of its .py file)."""
    smoke, lite, ref = (times[m].get(name) for m in MODES)
    text = f"# **Time:** smoke {minutes(smoke)}, lite {minutes(lite)}"
    if not name.startswith("00"):  # notebook 00 makes data: there is nothing to ship for it
        text += f", reference mode {minutes(ref)}"
    return text + f" on {MACHINE}"


def readme_cell(name: str, times: dict) -> str:
    smoke, lite, ref = (times[m].get(name) for m in MODES)
    short = [minutes(smoke), minutes(lite)] + ([] if name.startswith("00") else [minutes(ref)])
    return " / ".join(s.replace("about ", "").replace("not measured yet", "not measured") for s in short)


def notebook_files(folder: Path | None = None) -> list[Path]:
    return sorted((folder or PROJECT_ROOT / "notebooks").glob("[0-9][0-9]_*.py"))


def stale_notebooks(times: dict, folder: Path | None = None) -> list[str]:
    """The notebooks whose `**Time:**` line is not the generated one (or that have none)."""
    stale = []
    for py in notebook_files(folder):
        lines = LINE.findall(py.read_text())
        if lines != [time_line(py.stem, times)]:
            stale.append(py.stem)
    return stale


def update_notebooks(times: dict, folder: Path | None = None) -> list[str]:
    """Rewrite the `**Time:**` line of every notebook (its .py, then `jupytext --sync` carries it
    to the paired .ipynb). Returns the notebooks changed."""
    import subprocess
    import sys

    changed = []
    for py in notebook_files(folder):
        text = py.read_text()
        if len(LINE.findall(text)) != 1:
            raise ValueError(f"{py}: needs exactly one '# **Time:**' line in its first markdown cell")
        # a wrapped continuation of the old line (a comment line that is not blank) goes with it
        new = re.sub(r"^# \*\*Time:\*\*.*\n(?:# (?!\*\*)\S.*\n)*", time_line(py.stem, times) + "\n", text,
                     count=1, flags=re.M)
        if new != text:
            write_text(py, new)
            subprocess.run([sys.executable, "-m", "jupytext", "--sync", "--quiet", str(py)], check=True)
            changed.append(py.stem)
    return changed


README_HEADER = "| notebook | teaches | writes (in `runs/<scale>/`) |"
TIME_COLUMN = "time: smoke / lite / reference mode"


def readme_table(text: str, times: dict) -> str:
    """The README with its series table's time column (added or replaced) from `times`."""
    lines = text.split("\n")
    try:
        start = next(i for i, line in enumerate(lines) if line.startswith(README_HEADER))
    except StopIteration:
        raise ValueError(f"README.md: no series table (a line starting {README_HEADER!r})") from None
    header = "| notebook | teaches | writes (in `runs/<scale>/`) | " + TIME_COLUMN + " |"
    lines[start], lines[start + 1] = header, "|---|---|---|---|"
    i = start + 2
    while i < len(lines) and lines[i].startswith("| `"):
        cells = [c.strip() for c in lines[i].strip().strip("|").split(" | ")]
        name = cells[0].strip().strip("`")
        lines[i] = "| " + " | ".join(cells[:3] + [readme_cell(name, times)]) + " |"
        i += 1
    return "\n".join(lines)
