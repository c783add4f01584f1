"""What waits for what: a notebook depends on an earlier one when it reads what that one makes,
as the series manifest (romanflow_lite/series.py) declares. The local runner's --jobs and the
Slurm executor's job dependencies both come from here."""
from __future__ import annotations

from collections.abc import Mapping
from fnmatch import fnmatch

from ... import series
from .request import NotebookFile, manifest_of


def depends_on(later: NotebookFile, earlier: NotebookFile, manifest: Mapping[str, series.Notebook]) -> bool:
    """`later` reads what `earlier` makes: a checkpoint named by `earlier`'s number
    (checkpoints/NN_*), or a file one of `earlier`'s declared outputs names."""
    reads, makes = manifest.get(later.number), manifest.get(earlier.number)
    made = makes.declared_outputs if makes else []
    for wanted in (reads.declared_inputs if reads else []):
        if f"/checkpoints/{earlier.number}_" in wanted:
            return True
        if any(fnmatch(m, wanted) or fnmatch(wanted, m) for m in made):
            return True
    return False


def prerequisites(notebooks: list[NotebookFile], manifest=None) -> dict[str, list[str]]:
    """For each selected notebook, the earlier selected notebooks it must wait for (one not
    selected is taken as done, as in a sequential run). manifest: as run_pipeline's."""
    manifest = manifest if isinstance(manifest, Mapping) else manifest_of(manifest)
    return {b.name: [a.name for a in notebooks if a.number < b.number and depends_on(b, a, manifest)]
            for b in notebooks}
