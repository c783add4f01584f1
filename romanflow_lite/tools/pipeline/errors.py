"""Exit statuses and the one-line errors: `PipelineError`, and the runner's own writes (timings,
stamps, the executed copy) failing as one line that says whether the disk is full."""
from __future__ import annotations

import errno
from pathlib import Path

from ...base.files import write_json

# Exit statuses of the command line (documented in --help and the README).
EXIT_OK = 0
EXIT_NOTEBOOK = 1      # a cell raised, or a notebook did not write its declared outputs
EXIT_REQUEST = 2       # a bad request: unknown scale or option, --only naming nothing, ... (as argparse)
EXIT_DISK_FULL = 3     # no space left (ENOSPC/EDQUOT), in a cell or in the runner's own writes
EXIT_KERNEL_DIED = 4   # the kernel died, e.g. killed by SIGKILL (the out-of-memory killer)
EXIT_INTERRUPTED = 130  # Ctrl-C (SIGINT) or SIGTERM: the kernel was stopped
STATUS_EXIT = {"failed": EXIT_NOTEBOOK, "disk_full": EXIT_DISK_FULL,
               "kernel_died": EXIT_KERNEL_DIED, "interrupted": EXIT_INTERRUPTED}

NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


class PipelineError(Exception):
    """A problem with the request or a notebook; the message says what and where, `code` is
    the exit status (EXIT_*)."""

    def __init__(self, message: str, code: int = EXIT_REQUEST):
        super().__init__(message)
        self.code = code


def write_failure(path: Path, e: OSError, context: str = "") -> PipelineError:
    """The one-line error for a failed write of the runner's own files (timings, stamps, ...)."""
    where = f" ({context})" if context else ""
    if e.errno in NO_SPACE:
        return PipelineError(f"disk full: cannot write {path}{where}: {e.strerror}", EXIT_DISK_FULL)
    return PipelineError(f"cannot write {path}{where}: {e.strerror or e}", EXIT_NOTEBOOK)


def save_json(path: Path, obj, context: str = "") -> None:
    """write_json (atomic), a failure as PipelineError (tests replace `write_json` here)."""
    try:
        write_json(path, obj)
    except OSError as e:
        raise write_failure(path, e, context) from None
