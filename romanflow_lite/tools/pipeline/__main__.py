"""`python -m romanflow_lite.tools.pipeline`: the command line (cli.py), or a worker (--_worker).

Ctrl-C before the run has started (the imports, torch's when options are checked) has nothing to
stop: one line and exit 130, not a traceback from inside an import. These handlers are installed
before cli.main imports anything heavy; the package __init__ runs before this file, so the
package's modules import no torch, tqdm or papermill at module level.
"""
import os
import signal
import sys


def _interrupted_early(signum, frame):
    sys.stderr.write(f"pipeline: error: interrupted by the user ({signal.Signals(signum).name}) "
                     "before any notebook started\n")
    sys.stderr.flush()
    os._exit(130)


if __name__ == "__main__":
    if "--_worker" in sys.argv[1:2]:  # worker.WORKER_FLAG: the runner decides about Ctrl-C and reports
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, lambda *_: os._exit(130))
    else:
        for _sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(_sig, _interrupted_early)

    from .cli import main

    sys.exit(main())
