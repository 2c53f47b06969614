#!/usr/bin/env bash
# One entry point for people and CI:
#   bash run.sh demo   set up .venv (first time only) and run the main job
#   bash run.sh test   set up .venv (first time only) and run the whole test suite
# Needs only Python >= 3.10 with pip. PYTHON picks the interpreter (default python3).
set -euo pipefail
cd "$(dirname "$0")"
VENV="${PSMNET_VENV:-.venv}"
PY="${PYTHON:-python3}"

setup() {
  local stamp="$VENV/.psmnet-installed"
  local want
  want=$(cat requirements.txt requirements-test.txt setup.py | sha256sum | cut -d' ' -f1)
  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
    return
  fi
  echo "[run.sh] setting up $VENV (pinned requirements, editable install) ..."
  [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
  "$VENV/bin/python" -m pip install -q -r requirements-test.txt
  "$VENV/bin/python" -m pip install -q --no-deps --no-build-isolation -e .
  echo "$want" > "$stamp"
}

case "${1:-}" in
  demo)
    setup
    shift
    exec "$VENV/bin/psmnet-demo" "$@"
    ;;
  test)
    setup
    shift
    set +e
    "$VENV/bin/python" -m pytest -q tests "$@"
    rc=$?
    set -e
    # pytest exits 5 when it collected nothing: that is a failure of the suite, not a pass
    exit $rc
    ;;
  *)
    echo "usage: bash run.sh demo | test [pytest args]" >&2
    exit 2
    ;;
esac
