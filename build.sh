#!/usr/bin/env bash
# Build what the project needs, then optionally run the main job or the tests.
#
#   ./build.sh          set up .venv, generate code, compile the native binaries, pack dist/*.fmu
#   ./build.sh dist     ... the same with the binaries of all five platforms in every archive
#                       (aarch64-linux, Windows and macOS cross-compiled with zig cc: minutes)
#   ./build.sh run      build, then run the main job (the paper's scenario, with its report)
#   ./build.sh test     build, then run the test suite (what CI runs, after ./build.sh dist)
#
# Every step is incremental: with nothing changed, a second ./build.sh does nothing (pip runs only
# when requirements.txt changed; an FMU is rebuilt only when one of its inputs did).
# Extra arguments after run/test go to the harness or to pytest.
set -euo pipefail
cd "$(dirname "$0")"

cmd="${1:-build}"
[ $# -gt 0 ] && shift

die() { echo "build.sh: $*" >&2; exit 2; }

command -v gcc >/dev/null || die "gcc not found: install it (Debian: apt-get install gcc)"
PY="${PYTHON:-python3}"
command -v "$PY" >/dev/null || die "$PY not found"

VENV=.venv
if [ ! -x "$VENV/bin/python" ] || ! cmp -s requirements.txt "$VENV/.requirements.installed"; then
  echo "build.sh: installing pinned requirements into $VENV/"
  if [ ! -x "$VENV/bin/python" ]; then
    "$PY" -m venv "$VENV" || die "could not create a virtual environment (Debian: apt-get install python3-venv)"
  fi
  "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check -r requirements.txt
  cp requirements.txt "$VENV/.requirements.installed"
fi
# the harness as an editable package (pyproject.toml): .venv/bin/rled-harness, and `harness`
# importable from any folder (a dask worker started from the venv too)
if ! cmp -s pyproject.toml "$VENV/.pyproject.installed"; then
  "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
  cp pyproject.toml "$VENV/.pyproject.installed"
fi

# the venv's tools (cmake from PyPI for `fmpy compile`, fmutool, fmucontainer) come first
export PATH="$PWD/$VENV/bin:$PATH"

case "$cmd" in
  dist) "$VENV/bin/python" -m fmu_src.tools.build_fmus ;;
  build | run | test) "$VENV/bin/python" -m fmu_src.tools.build_fmus --native-only ;;
  *) die "unknown command '$cmd' (build, dist, run or test)" ;;
esac
"$VENV/bin/python" -m harness.coupling.kernels   # the coupling schemes' C kernels -> build/kernel/, when stale
# byte-code ahead of time: under PYTHONDONTWRITEBYTECODE=1 every run would compile the harness's
# modules again (0.1-0.2 s before a run's first case)
"$VENV/bin/python" -m compileall -q harness fmu_src >/dev/null

case "$cmd" in
  run) exec "$VENV/bin/python" -m harness main "$@" ;;
  test) exec "$VENV/bin/python" -m pytest tests "$@" ;;
esac
