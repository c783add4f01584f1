"""Episode by episode: a run's evaluations against the committed reference's evaluation logs.

Every evaluation log entry records each episode's outcome (`outcomes`: per task, one "1" or "0"
per episode in episode order) and episodes draw their noise from their own keys
(`noise.EpisodeNoise`), so replaying the first episodes of a committed evaluation with the same
checkpoint, temperature and seed gives the same outcomes unless the arithmetic differs (the
sample's smaller batch rounds a matrix product differently, by 1e-7 at most where measured;
another thread count, torch or MuJoCo version or CPU can change a float too; and a float can
change a contact). A reference-mode notebook replays a sample and reports the count here;
`python -m romanflow_lite.tools.report compare --run-dir RUN` does it for a whole run.

    check = episode_identity(run_log, reference_log)   # {"compared", "equal", "differ", ...}
    print(identity_line(check))
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Mapping

from ...base.files import read_json, write_json


def latest_with_outcomes(log: Iterable[Mapping]) -> dict[tuple, Mapping]:
    """{(dataset, method, seed): the log's last entry for it that records outcomes}. A reused
    evaluation records none (its counts came from another file, which holds them)."""
    out: dict[tuple, Mapping] = {}
    for entry in log:
        if entry.get("outcomes"):
            out[(entry["dataset"], entry["method"], int(entry["seed"]))] = entry
    return out


def episode_identity(run_log: Iterable[Mapping], reference_log: Iterable[Mapping]) -> dict:
    """Compare each run evaluation that records outcomes with the reference's evaluation of the
    same dataset, method and seed: the run's episodes of a task are the first ones of the
    reference's (a sample replays a prefix). Returns compared and equal episode counts, the
    differing episodes, and the run's evaluations the reference has no outcomes for."""
    ref = latest_with_outcomes(reference_log)
    compared = equal = 0
    differ, unmatched, rows = [], [], []
    for key, entry in sorted(latest_with_outcomes(run_log).items()):
        if key not in ref:
            unmatched.append(key)
            continue
        theirs = ref[key]["outcomes"]
        row_equal = row_n = 0
        for task, mine in sorted(entry["outcomes"].items()):
            other = theirs.get(task, "")
            for k, outcome in enumerate(mine):
                row_n += 1
                if k < len(other) and other[k] == outcome:
                    row_equal += 1
                else:
                    differ.append(dict(dataset=key[0], method=key[1], seed=key[2], task=task, episode=k,
                                       run=outcome, reference=other[k] if k < len(other) else None))
        compared, equal = compared + row_n, equal + row_equal
        rows.append(dict(dataset=key[0], method=key[1], seed=key[2], compared=row_n, equal=row_equal))
    return dict(compared=compared, equal=equal, differ=differ, unmatched=unmatched, rows=rows)


def setting_differences(reference: Mapping, run: Mapping) -> list[str]:
    """What differs between the reference's recorded settings and the run's that can change a
    float: torch threads and the versions both record (each a {"torch_threads", "versions"})."""
    notes = []
    if reference.get("torch_threads") not in (None, run.get("torch_threads")):
        notes.append(f"torch threads {run.get('torch_threads')} here, {reference['torch_threads']} in the reference")
    theirs, mine = reference.get("versions") or {}, run.get("versions") or {}
    for name in sorted(set(theirs) & set(mine)):
        if theirs[name] != mine[name]:
            notes.append(f"{name} {mine[name]} here, {theirs[name]} in the reference")
    return notes


def identity_line(check: Mapping, notes: Iterable[str] = ()) -> str:
    """One sentence: how many replayed episodes equal the reference's, which differ and the
    settings that differ (the likely why)."""
    n, k = check["compared"], check["equal"]
    if n == 0:
        return "no replayed episode has a reference evaluation to compare with"
    text = f"{k} of {n} replayed episodes have the committed evaluation log's outcome"
    if check["differ"]:
        shown = ", ".join(f"{d['method']} seed {d['seed']} {d['task']} episode {d['episode']}"
                          for d in check["differ"][:5])
        more = len(check["differ"]) - 5
        text += f"; differ: {shown}" + (f" and {more} more" if more > 0 else "")
        notes = list(notes)
        text += (f" (settings that differ: {'; '.join(notes)}; and the replay's smaller batch "
                 "rounds matrix products differently)" if notes else
                 " (no recorded setting differs: the replay's smaller batch rounds matrix products "
                 "differently, and a float can change a contact; or the CPU differs)")
    return text


def reference_eval_log(parts: Iterable[Path], results_key: str) -> list[dict]:
    """The evaluation log `results/<results_key>_eval_log.json` of each reference part, joined."""
    log: list[dict] = []
    for part in parts:
        path = Path(part) / "results" / f"{results_key}_eval_log.json"
        if path.exists():
            log += read_json(path)
    return log


def check_run_folder(folder) -> dict:
    """A reference-mode notebook's check: its run folder's evaluation log against the committed
    reference's (`folder` a RunFolder), printed in one line, written to
    results/<key>_replay.json and returned with the notes."""
    import torch

    from ... import shipped
    from ..pipeline.stamps import package_versions
    from .reference import reference_parts

    parts = reference_parts(folder.scale, shipped.reference_root())
    log_path = folder.paths.results / folder.notebook.results_file("eval_log")
    run_log = read_json(log_path) if log_path.exists() else []
    check = episode_identity(run_log, reference_eval_log(parts, folder.notebook.results))
    recorded = [read_json(Path(p) / "provenance.json") for p in parts]
    reference = {"torch_threads": next((r.get("torch_threads") for r in recorded if r.get("torch_threads")), None),
                 "versions": {k: v for r in recorded for k, v in (r.get("versions") or {}).items()}}
    notes = setting_differences(reference, {"torch_threads": torch.get_num_threads(),
                                            "versions": package_versions()})
    line = identity_line(check, notes)
    print(line)
    out = {**check, "notes": notes, "line": line}
    write_json(folder.paths.results / f"{folder.notebook.results}_replay.json", out)
    return out
