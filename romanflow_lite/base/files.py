"""Files that are never half-written: atomic writes, JSON, checkpoints, run-folder layout.

Every artifact goes to a temporary file in the same folder and is renamed into place, so a
crash or Ctrl-C leaves either the old file or the new one, never a truncated mix.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import re
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

# torch is imported where a checkpoint is saved or loaded: the pipeline's command line imports
# this module before it can handle Ctrl-C, and importing torch takes seconds


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success rename it over `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        # mkstemp makes the file owner-only (0600); give it the mode a plain open() would
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextmanager
def locked(path: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive lock for `path` (on `.<name>.lock` beside it) while the body runs, so
    read-merge-write updates of one file by several processes (cluster jobs of one notebook
    finishing together) happen one after another and none loses the others' rows. The lock is
    advisory (fcntl.flock): every writer of the file must take it."""
    import fcntl

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.parent / f".{path.name}.lock", "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


# The names atomic_path's temporaries get from mkstemp: ".<target name>.<8 random chars>.tmp".
_TEMP_NAME = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp$")


def remove_orphaned_temporaries(folder: str | os.PathLike, older_than: float) -> list[Path]:
    """Delete the temporaries atomic_path left under `folder` that were last modified before
    `older_than` (seconds since the epoch); return them.

    A process killed outright (SIGKILL, the out-of-memory killer) never runs atomic_path's
    cleanup, so its temporary (for a lite HDF5 dataset, a large one) stays. Only the caller can
    know that no live process still writes one: the pipeline calls this holding its run-folder
    lock, with an age margin, since a file being written keeps a fresh modification time."""
    removed = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    for path in folder.rglob(".*.tmp"):
        if not _TEMP_NAME.match(path.name) or path.is_symlink() or not path.is_file():
            continue
        try:
            if path.stat().st_mtime < older_than:
                path.unlink()
                removed.append(path)
        except FileNotFoundError:  # its owner renamed or removed it meanwhile
            continue
    return removed


def sha256_file(path: str | os.PathLike) -> str:
    """The SHA-256 (hex) of a file's bytes, read in 1 MiB blocks: how datasets (their manifest)
    and checkpoints (a stage's recorded inputs) are identified."""
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None
    return digest.hexdigest()


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` atomically with one plain write.

    Serialising in memory first and writing here means that a full disk is an OSError(ENOSPC)
    naming `path`, raised by this write (not a crash inside a library's own writer), and the
    temporary is removed at once."""
    path = Path(path)
    with atomic_path(path) as tmp:
        try:
            with open(tmp, "wb") as f:
                f.write(data)
        except OSError as e:
            raise OSError(e.errno, e.strerror or str(e), str(path)) from None
    return path


def write_text(path: str | os.PathLike, text: str) -> Path:
    return write_bytes(path, text.encode())


def write_csv(path: str | os.PathLike, rows: list[dict]) -> Path:
    """Write dict rows as CSV atomically (columns from the first row)."""
    import csv
    if not rows:
        raise ValueError(f"{path}: no rows to write")
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return write_text(path, buf.getvalue())


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    return write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_jsonable) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None


def _jsonable(x):
    if hasattr(x, "tolist"):  # numpy arrays and scalars, torch tensors
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"cannot write {type(x).__name__} to JSON")


# The checkpoint format: every checkpoint records it as "format" at the top level of its dict,
# and load_checkpoint reads only this one. Raise it when what the loaders may rely on changes
# (2: every checkpoint of trainer.fit records its settings with the precision and, for NF-IQL,
# hubl_alpha, its model_config and its inputs), so no loader needs a branch for older files.
CHECKPOINT_FORMAT = 2


def checkpoint_bytes(obj: dict) -> bytes:
    """`obj` as torch.save writes it, with "format": CHECKPOINT_FORMAT added, serialised in
    memory. torch.save names the zip members after the file it writes to; into a buffer they
    are always "archive/...", so identical weights give identical bytes (and one sha256)
    whatever the temporary file was called."""
    import torch

    if not isinstance(obj, dict):
        raise TypeError(f"a checkpoint is a dict, got {type(obj).__name__}")
    if obj.get("format", CHECKPOINT_FORMAT) != CHECKPOINT_FORMAT:
        raise ValueError(f"a checkpoint's 'format' key is the file format ({CHECKPOINT_FORMAT}), "
                         f"got {obj['format']!r}")
    buf = io.BytesIO()
    torch.save({**obj, "format": CHECKPOINT_FORMAT}, buf)
    return buf.getvalue()


def save_checkpoint(obj: dict, path: str | os.PathLike) -> Path:
    """Save a dict of state dicts, tensors and plain values (loadable with weights_only=True),
    recording the checkpoint format ("format": CHECKPOINT_FORMAT)."""
    return write_bytes(path, checkpoint_bytes(obj))


def regenerate_hint(path: str | os.PathLike) -> str:
    """How to make checkpoint `path` again: rerun the notebook that writes it with --fresh
    (checkpoint names begin with that notebook's number, e.g. 03_nfiql_metaworld_s0.pt)."""
    number = re.match(r"(\d\d)_", Path(path).name)
    if number:
        nn = number.group(1)
        return (f"regenerate it: rerun notebook {nn}, which makes it, with --fresh: "
                f"./run.sh pipeline --only {nn} --fresh (with the run's --scale)")
    return ("regenerate it: rerun the notebook that makes it with --fresh, e.g. "
            "./run.sh pipeline --only 02 --fresh for notebook 02's (with the run's --scale)")


def load_checkpoint(path: str | os.PathLike, map_location: str = "cpu") -> dict:
    """Load a checkpoint without unpickling arbitrary objects (weights_only=True); refuse one
    whose format is not CHECKPOINT_FORMAT (none recorded: written before formats existed)."""
    import torch

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # truncated zip, foreign pickle, ...
        raise ValueError(f"{path}: not a loadable checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict):
        raise ValueError(f"{path}: not a checkpoint of this kit (holds a {type(state).__name__}, "
                         "not a dict)")
    found = state.get("format")
    if found != CHECKPOINT_FORMAT:
        if found is None:
            what = "records no checkpoint format (written by an older version of the kit)"
        elif isinstance(found, int) and found < CHECKPOINT_FORMAT:
            what = f"has checkpoint format {found}, older than this version's {CHECKPOINT_FORMAT}"
        else:
            what = f"has checkpoint format {found!r}; this version reads format {CHECKPOINT_FORMAT}"
        raise ValueError(f"{path}: {what}; {regenerate_hint(path)}")
    # a shipped checkpoint (shipped.weights_only) left out training state that deployment never
    # reads: the key reads its stand-in's weights (the online critics the target's, ...)
    swaps = state.get("stand_ins") or {}
    if not isinstance(swaps, dict):
        raise ValueError(f"{path}: its 'stand_ins' is a {type(swaps).__name__}, not a dict of key -> stand-in")
    for key, kept in swaps.items():
        if kept not in state:
            raise ValueError(f"{path}: reads {key!r} from {kept!r} (its stand_ins), which it does not hold")
        state.setdefault(key, state[kept])
    return state


@dataclass(frozen=True)
class RunPaths:
    """The layout of a run folder `runs/<scale>/` that every notebook writes into."""

    root: Path

    @property
    def figures(self) -> Path:
        return self.root / "figures"

    @property
    def tables(self) -> Path:
        return self.root / "tables"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def results(self) -> Path:
        return self.root / "results"

    @property
    def videos(self) -> Path:
        return self.root / "videos"

    @property
    def notebooks(self) -> Path:
        return self.root / "notebooks"


PROJECT_ROOT = Path(__file__).resolve().parents[2]


def project_path(path: str | os.PathLike) -> Path:
    """`path` as the pipeline means it: a relative path is taken from the project root (the
    folder holding notebooks/ and romanflow_lite/), not from the current folder. JupyterLab runs
    a notebook's kernel in notebooks/ and the pipeline runs in the root, so "runs/lite" in a
    parameters cell must not name two different folders. (An installed copy of the package,
    with no notebooks/ beside it, keeps the current folder.)"""
    p = Path(path).expanduser()
    if p.is_absolute():
        return p
    root = PROJECT_ROOT if (PROJECT_ROOT / "notebooks").is_dir() else Path.cwd()
    return root / p


def run_paths(run_dir: str | os.PathLike, create: bool = True) -> RunPaths:
    """Return the run folder layout (a relative `run_dir` from the project root: see
    `project_path`), creating its sub-folders (figures, tables, ...)."""
    paths = RunPaths(project_path(run_dir))
    if create:
        for sub in ("figures", "tables", "checkpoints", "results", "videos", "notebooks"):
            getattr(paths, sub).mkdir(parents=True, exist_ok=True)
    return paths
