#!/usr/bin/env bash
# romanflow-lite entry point: sets up .venv (once) and then runs one job.
#
#   ./run.sh pipeline [--scale smoke|lite|full] [--only 02,03] [--force] ...   (default scale: lite)
#   ./run.sh test [pytest args]       unit tests + every notebook executed at smoke scale
#   ./run.sh lab                      JupyterLab on notebooks/ (widgets work out of the box)
#   ./run.sh setup                    only the set-up step
#
# The set-up step creates .venv with Python 3.11, installs the pinned requirements.txt (torch is
# the CPU build 2.13.0; see environment.md for a GPU machine) and the package in editable mode.
# It records a stamp of requirements.txt + pyproject.toml, so a second run installs nothing.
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

setup() {
    local stamp="$VENV/.romanflow-installed"
    local want
    want=$(cat requirements.txt pyproject.toml | sha256sum | cut -d' ' -f1)
    if [[ -f "$stamp" && "$(cat "$stamp")" == "$want" ]]; then
        return 0
    fi
    if [[ ! -x "$VENV/bin/python" ]]; then
        echo "run.sh: creating $VENV" >&2
        "$(find_python)" -m venv "$VENV"
    fi
    echo "run.sh: installing pinned requirements into $VENV (first run only)" >&2
    "$VENV/bin/python" -m pip install --quiet --upgrade "pip>=24" 2>&1 | grep -v '^WARNING: Location' >&2 || true
    "$VENV/bin/python" -m pip install --quiet -r requirements.txt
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
        # these machines run as root, and Lab refuses root unless told
        root=()
        [[ $(id -u) -eq 0 ]] && root=(--allow-root)
        exec "$VENV/bin/jupyter" lab notebooks "${root[@]}" "$@"
        ;;
    *)
        echo "usage: ./run.sh {pipeline|test|lab|setup} [args]" >&2
        exit 2
        ;;
esac
