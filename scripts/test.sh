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
# Two pytest-xdist workers (one on a 1-core machine; MAREPO_TEST_WORKERS overrides, 0 runs in this
# process): the suite mostly waits on services it starts, so two halve the wall time. Each worker starts
# its own session services on free ports in its own temp folder; --dist loadgroup keeps the tests of one
# xdist_group (the loopback clusters at fixed 127.0.0.x addresses) on one worker, one after the other.
workers=${MAREPO_TEST_WORKERS:-$(( $(nproc) < 2 ? $(nproc) : 2 ))}
exec .venv/bin/python -m pytest -q -p no:cacheprovider --durations=25 -n "$workers" --dist loadgroup "$@"
