#!/usr/bin/env bash
# romanflow-lite entry point: sets up .venv (once) and then runs one job.
#
#   ./run.sh pipeline [--scale smoke|lite|full] [--only 02,03] [--force] ...   (default scale: lite)
#   ./run.sh test [pytest args]       unit tests + every notebook executed at smoke scale
#   ./run.sh lab                      JupyterLab on your copies of the notebooks (workspace/)
#   ./run.sh setup                    only the set-up step
#
# The set-up step creates .venv with Python 3.11, installs the pinned requirements.txt (torch is
# the CPU build 2.13.0; see environment.md for a GPU machine) and the package in editable mode.
# It records a stamp of requirements.txt + pyproject.toml, so a second run installs nothing.
# `setup` and `test` also install Debian's chromium (as root, when it is missing) for the
# widget's browser test, and Debian's Slurm and munge for the Slurm tests.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"

VENV=${ROMANFLOW_VENV:-.venv}

find_python() {
    for py in python3.11 python3 python; do
        if command -v "$py" >/dev/null 2>&1 &&
            "$py" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' 2>/dev/null; then
            echo "$py"
            return 0
        fi
    done
    echo "run.sh: Python 3.11 is required (metaworld 3.1.1 + robosuite 1.5.2 are tested on it);" \
        "none of python3.11/python3/python is 3.11" >&2
    return 1
}

# Debian packages some tests need: installed when missing and we are root; otherwise the tests
# skip and say how (in CI, ROMANFLOW_CI=1, a missing package fails set-up instead).
#   apt_install NAME LOGNAME "PURPOSE" PACKAGE...
apt_install() {
    local name=$1 logname=$2 purpose=$3
    shift 3
    local how="apt-get install -y $*"
    if [[ $(id -u) -ne 0 ]] || ! command -v apt-get >/dev/null 2>&1; then
        echo "run.sh: $name is missing, so $purpose will skip (install it with: sudo $how)" >&2
        [[ "${ROMANFLOW_CI:-}" != 1 ]] || { echo "run.sh: CI needs $name" >&2; return 1; }
        return 0
    fi
    local log="${TMPDIR:-/tmp}/romanflow-apt-$logname.log" start=$SECONDS
    echo "run.sh: installing Debian's $name for $purpose ($how; log: $log)" >&2
    if ! DEBIAN_FRONTEND=noninteractive apt-get install -y -q "$@" >"$log" 2>&1; then
        # a fresh image has no package lists yet
        apt-get update -q >>"$log" 2>&1 &&
            DEBIAN_FRONTEND=noninteractive apt-get install -y -q "$@" >>"$log" 2>&1 || {
            tail -n 5 "$log" >&2
            echo "run.sh: could not install $name; $purpose will skip" >&2
            [[ "${ROMANFLOW_CI:-}" != 1 ]] || return 1
            return 0
        }
    fi
    echo "run.sh: $name installed in $((SECONDS - start)) s" >&2
}

# The browser test of the widget (tests/test_browser_widget.py) drives Debian's chromium through
# the playwright package (requirements.txt); Playwright's own browser download is not used.
setup_chromium() {
    command -v "${ROMANFLOW_CHROMIUM:-chromium}" >/dev/null 2>&1 && return 0
    apt_install chromium chromium "the widget's browser test" chromium
}

# The Slurm tests (tests/test_slurm_cluster.py, tests/test_slurm_pipeline.py) start a real
# single-node cluster with romanflow_lite.tools.pipeline.slurm_cluster: Debian's Slurm daemons
# and munge, run as root.
setup_slurm() {
    local tool
    for tool in slurmctld slurmd sbatch munged; do
        # the daemons live in /usr/sbin, which a non-root PATH may lack
        PATH="$PATH:/usr/sbin:/sbin" command -v "$tool" >/dev/null 2>&1 ||
            { apt_install Slurm slurm "the Slurm tests" slurmctld slurmd slurm-client munge; return; }
    done
}

setup() {
    local stamp="$VENV/.romanflow-installed"
    local want
    want=$(cat requirements.txt pyproject.toml | sha256sum | cut -d' ' -f1)
    case "$cmd" in setup | test) setup_chromium; setup_slurm ;; esac  # not for the pipeline or Lab
    if [[ -f "$stamp" && "$(cat "$stamp")" == "$want" ]]; then
        return 0
    fi
    if [[ ! -x "$VENV/bin/python" ]]; then
        echo "run.sh: creating $VENV" >&2
        "$(find_python)" -m venv "$VENV"
    fi
    echo "run.sh: installing pinned requirements into $VENV (first run only)" >&2
    "$VENV/bin/python" -m pip install --quiet --upgrade "pip>=24" 2>&1 | grep -v '^WARNING: Location' >&2 || true
    # pip warns once per package about this machine's missing local index folders: noise
    "$VENV/bin/python" -m pip install --quiet -r requirements.txt 2>&1 |
        { grep -v '^WARNING: Location' >&2 || true; }
    "$VENV/bin/python" -m pip install --quiet --no-deps --no-build-isolation -e .
    echo "$want" >"$stamp"
}

cmd=${1:-}
[[ $# -gt 0 ]] && shift
case "$cmd" in
    setup) setup ;;
    pipeline)
        setup
        exec "$VENV/bin/python" -m romanflow_lite.tools.pipeline "$@"
        ;;
    test)
        setup
        exec "$VENV/bin/python" -m pytest "$@"
        ;;
    lab)
        setup
        # Lab autosaves outputs and parameter edits into the notebooks it opens, and the tracked
        # notebooks/ pair must stay as the course ships it (the pipeline runs it, the convention
        # tests check it). So Lab opens a copy in workspace/ (git-ignored by its own .gitignore);
        # a copy that exists is never overwritten: delete it to start that notebook over.
        work=${ROMANFLOW_WORKSPACE:-workspace}
        mkdir -p "$work"
        [[ -f "$work/.gitignore" ]] || echo '*' >"$work/.gitignore"
        for nb in notebooks/[0-9]*.ipynb; do
            name=$(basename "$nb" .ipynb)
            [[ -e "$work/$name.ipynb" || -e "$work/$name.py" ]] && continue
            cp -p "$nb" "notebooks/$name.py" "$work/"
            echo "run.sh: copied $name into $work/" >&2
        done
        # these machines run as root, and Lab refuses root unless told
        root=()
        [[ $(id -u) -eq 0 ]] && root=(--allow-root)
        exec "$VENV/bin/jupyter" lab "$work" "${root[@]}" "$@"
        ;;
    *)
        echo "usage: ./run.sh {pipeline|test|lab|setup} [args]" >&2
        exit 2
        ;;
esac
