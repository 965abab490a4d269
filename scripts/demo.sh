#!/usr/bin/env bash
# The README's main command: sets up .venv, renders the demo synthetic world and runs the whole
# pipeline (map -> generate -> train -> finetune -> evaluate) on local Ray, local storage and local MLflow.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/bootstrap.sh
export MLFLOW_DISABLE_TELEMETRY=true RAY_USAGE_STATS_ENABLED=0 RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0
.venv/bin/marepo synth configs/demo.yaml "$@"
exec .venv/bin/marepo run configs/demo.yaml "$@"
