#!/usr/bin/env bash
# The README's test command: sets up .venv (scripts/bootstrap.sh) and runs the whole suite.
# Tests start their own services (SeaweedFS, mlflow server, Ray heads) on 127.0.0.1 and stop them.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/bootstrap.sh
# Headless Chromium (Debian's package) for the MLflow UI test in a real browser; installed once, as root
# (here, not in bootstrap.sh: `./scripts/demo.sh` does not need a browser).
if ! command -v chromium >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    DEBIAN_FRONTEND=noninteractive apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
  else
    echo "test.sh: chromium is missing and cannot be installed by this user (apt-get install chromium," \
         "as root); the browser test will fail" >&2
  fi
fi
export MLFLOW_DISABLE_TELEMETRY=true RAY_USAGE_STATS_ENABLED=0 RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0
# --fast: the inner-loop tier, every test not marked slow (end-to-end runs, clusters, services).
if [ "${1:-}" = "--fast" ]; then
  shift
  set -- -m "not slow" "$@"
fi
# One process by default: from a fresh clone on a 2-core AMD EPYC (AVX2 only) two pytest-xdist workers took
# 31.5 min against 28.9 min serial, with a start timeout under the load: the tests' own Ray, SeaweedFS and
# MLflow processes already use both cores. MAREPO_TEST_WORKERS=N runs N xdist workers (a machine with more
# cores); --dist loadgroup then keeps each file's tests, and the loopback clusters at fixed 127.0.0.x
# addresses (one xdist_group), on one worker.
workers=${MAREPO_TEST_WORKERS:-0}
exec .venv/bin/python -m pytest -q -p no:cacheprovider --durations=25 -n "$workers" --dist loadgroup "$@"
