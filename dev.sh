#!/usr/bin/env bash
# One entry point for a fresh machine: makes .venv, installs vsgate with its extras, runs a job.
#   ./dev.sh demo    gateway + simulated drives on a virtual CAN bus + loopback Zenoh client
#   ./dev.sh console the operator console beside a simulated cell (bus, sim drives, gateway); prints the URL
#   ./dev.sh test    the whole test suite
#   ./dev.sh bench   the benchmarks under tools/ (planner, streamer, gateway, program)
set -euo pipefail
cd "$(dirname "$0")"
VENV=${VSGATE_VENV:-.venv}
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
stamp="$VENV/.installed-$(cat pyproject.toml setup.py vsgate/planner/native/_vskernel.c vsgate/planner/native/_vsrows.c drivers/sim/_twinstep.c | sha1sum | cut -c1-12)"
if [ ! -f "$stamp" ]; then
  echo "dev.sh: installing vsgate and its dependencies into $VENV (log: $VENV/install.log)" >&2
  if ! { "$VENV/bin/python" -m pip install --upgrade pip && "$VENV/bin/python" -m pip install -e ".[test,bench,console]"; } \
      >"$VENV/install.log" 2>&1; then
    tail -n 40 "$VENV/install.log" >&2
    echo "dev.sh: install failed (full log: $VENV/install.log)" >&2
    exit 1
  fi
  touch "$stamp"
fi
job=${1:-help}
shift || true
case "$job" in
  demo)  exec "$VENV/bin/vsgate" demo "$@" ;;
  console)  exec "$VENV/bin/vsgate" console --sim-cell "${VSGATE_CONSOLE_PROFILE:-paper-arm}" "$@" ;;  # prints the URL
  test)  tools/install_browser.sh || true; exec "$VENV/bin/python" -m pytest -q "$@" ;;  # chromium for the console tests
  bench)  # ./dev.sh bench [planner|streamer|gateway|program] [args]: one benchmark, or all in turn
    which=${1:-all}
    case "$which" in planner|streamer|gateway|program) shift ;; *) which=all ;; esac
    for b in planner streamer gateway program; do
      if [ "$which" = all ] || [ "$which" = "$b" ]; then
        echo "== tools/bench_$b.py" >&2
        "$VENV/bin/python" "tools/bench_$b.py" "$@"
      fi
    done ;;
  *) echo "usage: ./dev.sh demo|console|test|bench [planner|streamer|gateway|program] [args]" >&2; exit 2 ;;
esac
