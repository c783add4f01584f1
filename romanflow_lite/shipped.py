"""Shipped checkpoints: the committed reference's stage-seed-0 models, weights only, so that a
notebook can start from the models behind the committed numbers instead of hours of training.

    data/reference/<scale>/<part>/checkpoints/<file>.pt   weights only (no optimiser state)

`ship` writes them when a run becomes the reference (`python -m romanflow_lite.tools.report
reference`); a run folder in reference mode (`RunFolder(..., reference=True)`, a notebook's
REFERENCE parameter) `install`s one into its checkpoints/ folder the first time it asks for it,
byte for byte, and `trainer.fit` finds the run finished there and trains nothing.

What is shipped (`SHIPPED`): per dataset, the models notebooks 02-07 read, less the training
state that deployment never reads: the optimiser (`optimizer_keys`), and the online critics of
NF-IQL and the online student of distillation, whose places the target critics and the EMA student
take (`stand_ins`: an NF-IQL file read back has critics equal to its target critics). A shipped checkpoint
records the sha256 of the shipped upstream files it was trained from (its `inputs` are
rewritten from the run's full checkpoints to the shipped copies), so the staleness check of
`trainer.fit` passes exactly when the dataset and the upstream files are the reference's.
"""
from __future__ import annotations

import lzma
import os
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from . import series
from .base.files import PROJECT_ROOT, load_checkpoint, read_json, save_checkpoint, sha256_file

# the committed reference (tools/report/reference.py); another folder for a test's own reference
# (the kernels of a pipeline run read the variable too)
REFERENCE_ROOT = Path(os.environ.get("ROMANFLOW_REFERENCE_ROOT") or PROJECT_ROOT / "data" / "reference")
SEED = 0  # the stage seed whose models are shipped
BUDGET_BYTES = 40_000_000  # the whole reference folder of a scale (tests/test_shipped.py)

# per dataset, the stems shipped at stage seed 0, in the order they are trained (an upstream
# file before what it fed)
SHIPPED: dict[str, tuple[str, ...]] = {
    "metaworld": (series.IL_FLOW, series.IL_BC, series.NFIQL, series.STUDENT),
    "robosuite/lift": (series.IL_FLOW, series.IL_BC, series.NFIQL, series.STUDENT),
}


def learner_of(stem: str) -> type:
    """The trainer.Learner class that writes checkpoints named `stem`."""
    from . import distill, il, offline_rl
    if stem in (series.NFIQL, series.NFIQL_HUBL, series.CONTROL):  # the control: NFIQL at beta 0
        return offline_rl.NFIQL
    if stem in (series.STUDENT, series.STUDENT_NO_STATE, series.STUDENT_NO_PRIOR, series.STUDENT_NO_DENOISE):
        return distill.Distiller
    if stem in (series.IL_FLOW, series.IL_BC, series.FILTERED_BC, series.FILTERED_FLOW):
        return il.NLLLearner
    raise ValueError(f"no learner writes checkpoints named {stem!r}")


def optimizer_keys(stem: str) -> tuple[str, ...]:
    """The learner state that only resuming needs, of checkpoints named `stem` (trainer.Learner's
    `optimizer_keys` of the learner that wrote them)."""
    return learner_of(stem).optimizer_keys


def stand_ins(stem: str) -> dict[str, str]:
    """{key: stand-in} of checkpoints named `stem`: training state a shipped copy leaves out,
    read back as the stand-in's weights (trainer.Learner's `stand_ins`)."""
    return dict(learner_of(stem).stand_ins)


def weights_only(state: dict, stem: str, renamed_inputs: dict[str, str] | None = None) -> dict:
    """A finished trainer.fit checkpoint less its optimiser state and the training state that
    deployment never reads (`stand_ins`, recorded so that load_checkpoint reads the stand-in in its
    place), marked `weights_only`, its recorded inputs' sha256 mapped through `renamed_inputs`
    (full file's sha -> shipped copy's)."""
    swaps = stand_ins(stem)
    missing = sorted(set(swaps.values()) - set(state))
    if missing:
        raise KeyError(f"weights_only: a {stem} checkpoint without {missing}; it holds {sorted(state)}")
    drop = set(optimizer_keys(stem)) | set(swaps)
    out = {k: v for k, v in state.items() if k not in drop}
    out["weights_only"] = True
    if swaps:
        out["stand_ins"] = swaps
    inputs = state.get("inputs")
    if isinstance(inputs, dict) and renamed_inputs:
        out["inputs"] = {k: renamed_inputs.get(v, v) if isinstance(v, str) else v for k, v in inputs.items()}
    return out


# ----------------------------------------------------------------------------- the packed format

def _split(value, tensors: list):
    """`value` with every tensor replaced by {"__tensor__": index into `tensors`}."""
    if isinstance(value, torch.Tensor):
        tensors.append(value.detach().cpu().contiguous())
        return {"__tensor__": len(tensors) - 1}
    if isinstance(value, dict):
        return {k: _split(v, tensors) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_split(v, tensors) for v in value)
    return value


def _join(value, tensors: list):
    if isinstance(value, dict):
        if set(value) == {"__tensor__"}:
            return tensors[value["__tensor__"]]
        return {k: _join(v, tensors) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_join(v, tensors) for v in value)
    return value


def pack(state: dict) -> dict:
    """A checkpoint's state as one compressed byte string: each tensor's bytes are regrouped by
    position within its elements (all first bytes, then all second bytes, ...), which puts the
    float32 signs and exponents, far more alike than the mantissas, side by side for lzma (about
    0.84 of the raw size for trained lite weights, against 0.91 for lzma alone). Lossless:
    `unpack` returns the same tensors bit for bit."""
    tensors: list[torch.Tensor] = []
    structure = _split(state, tensors)
    planes = []
    for t in tensors:
        raw = t.reshape(-1).view(torch.uint8).numpy()  # any dtype's bytes, bf16 included
        planes.append(raw.reshape(-1, t.element_size()).T.tobytes())
    blob = lzma.compress(b"".join(planes), preset=9)
    return {"packed": 1, "structure": structure,
            "tensors": [{"dtype": str(t.dtype).removeprefix("torch."), "shape": list(t.shape)} for t in tensors],
            "blob": torch.frombuffer(bytearray(blob), dtype=torch.uint8)}


def unpack(packed: dict) -> dict:
    raw = lzma.decompress(packed["blob"].numpy().tobytes())
    tensors, at = [], 0
    for spec in packed["tensors"]:
        dtype = getattr(torch, spec["dtype"])
        size = torch.empty((), dtype=dtype).element_size()
        n = int(np.prod(spec["shape"], dtype=np.int64)) * size
        plane = np.frombuffer(raw[at:at + n], dtype=np.uint8).reshape(size, -1).T.copy()
        at += n
        flat = torch.from_numpy(plane.reshape(-1)).view(dtype) if n else torch.empty(0, dtype=dtype)
        tensors.append(flat.reshape(spec["shape"]).clone())
    if at != len(raw):
        raise ValueError(f"a packed checkpoint's tensors take {at} bytes of its {len(raw)}")
    return _join(packed["structure"], tensors)


def shipped_files(names: Sequence[str]) -> list[tuple[str, str]]:
    """(stem, file name) of every shipped checkpoint of datasets `names` (those SHIPPED has)."""
    return [(stem, series.checkpoint_name(stem, name, SEED)) for name in names if name in SHIPPED
            for stem in SHIPPED[name]]


def ship(checkpoints: Path, dest: Path, names: Sequence[str]) -> dict[str, str]:
    """Write the weights-only copies of run folder `checkpoints`' shipped files of datasets
    `names` into `dest`; returns {file name: sha256}. Every input a shipped file records besides
    its dataset must itself be shipped: a copy naming an unshipped upstream could never be
    installed without it."""
    dest.mkdir(parents=True, exist_ok=True)
    renamed: dict[str, str] = {}  # full checkpoint's sha256 -> its shipped copy's
    written: dict[str, str] = {}
    for stem, file in shipped_files(names):
        src = checkpoints / file
        if not src.exists():
            raise FileNotFoundError(f"{src}: a shipped checkpoint is missing from the run "
                                    f"(shipped.SHIPPED lists {stem} for its dataset)")
        state = load_checkpoint(src)
        unshipped = [k for k, v in (state.get("inputs") or {}).items()
                     if k != "dataset" and isinstance(v, str) and v not in renamed]
        if unshipped:
            raise ValueError(f"{src}: trained from {unshipped}, which are not shipped before it; "
                             "add their stems to shipped.SHIPPED ahead of it")
        packed = pack(weights_only(state, stem, renamed))
        installed = _installed_sha256(unpack(packed))  # the round trip: what install will write
        save_checkpoint({**packed, "installed_sha256": installed}, dest / file)
        renamed[sha256_file(src)] = installed  # what a notebook's staleness check will see
        written[file] = sha256_file(dest / file)
    return written


def _installed_sha256(state: dict) -> str:
    """sha256 of the checkpoint file `install` writes for `state` (torch.save is deterministic)."""
    with tempfile.TemporaryDirectory() as tmp:
        save_checkpoint(state, Path(tmp) / "c.pt")
        return sha256_file(Path(tmp) / "c.pt")


def reference_root(root=None) -> Path:
    """`root`, else REFERENCE_ROOT as it is now (a test may point it elsewhere)."""
    return Path(REFERENCE_ROOT if root is None else root)


def reference_parts(scale: str, root=None) -> list[Path]:
    """The parts of a scale's reference: its subfolders holding provenance.json, by name."""
    folder = reference_root(root) / scale
    return sorted(p.parent for p in folder.glob("*/provenance.json")) if folder.is_dir() else []


def available(scale: str, root=None) -> bool:
    """Whether the scale's reference ships any checkpoint."""
    return any(any((part / "checkpoints").glob("*.pt")) for part in reference_parts(scale, root))


def find(scale: str, file: str, root=None) -> Path | None:
    """The shipped copy of checkpoint `file` in the scale's reference, or None."""
    for part in reference_parts(scale, root):
        path = part / "checkpoints" / file
        if path.exists():
            return path
    return None


def install(scale: str, file: str, target: Path, root=None) -> bool:
    """Unpack the shipped `file` to `target` (a run folder's checkpoint path) if it is shipped and
    `target` does not exist; True if `target` now holds it. The shipped file is checked against
    the sha256 its part's provenance recorded, the written one against the sha256 the shipped
    file records for it (its `installed_sha256`)."""
    if target.exists():
        return False
    src = find(scale, file, root)
    if src is None:
        return False
    recorded = read_json(src.parent.parent / "provenance.json").get("files", {}).get(f"checkpoints/{file}")
    sha = sha256_file(src)
    if recorded is None:
        raise ValueError(f"{src}: not recorded in its part's provenance.json: not shipped by `report reference`")
    if recorded != sha:
        raise ValueError(f"{src}: sha256 {sha[:12]}... is not the {recorded[:12]}... its provenance.json "
                         "records: the shipped file is damaged or was replaced by hand")
    packed = load_checkpoint(src)
    if not {"blob", "installed_sha256"} <= set(packed):
        raise ValueError(f"{src}: not a packed shipped checkpoint (shipped.pack); it holds {sorted(packed)}")
    save_checkpoint(unpack(packed), target)  # atomic (base.files): a half copy never looks like a checkpoint
    if sha256_file(target) != packed["installed_sha256"]:
        print(f"{target.name}: the installed file's bytes differ from the reference's (another torch "
              "version?); the weights are the same, but notebooks that check their inputs will retrain "
              "what was trained from it")
    return True


def folder_bytes(folder: Path) -> int:
    """Bytes of every file under `folder` (the reference budget counts them all)."""
    return sum(p.stat().st_size for p in Path(folder).rglob("*") if p.is_file())
