#!/usr/bin/env bash
# The README's test command: sets up .venv (scripts/bootstrap.sh) and runs the whole suite.
# Tests start their own services (SeaweedFS, mlflow server, Ray heads) on 127.0.0.1 and stop them.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/bootstrap.sh
export MLFLOW_DISABLE_TELEMETRY=true RAY_USAGE_STATS_ENABLED=0 RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0
exec .venv/bin/python -m pytest -q -p no:cacheprovider --durations=25 "$@"
