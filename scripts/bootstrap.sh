#!/usr/bin/env bash
# Creates (or reuses) the project's virtual environment in .venv and installs the package with its
# test tools, every package at the version constraints.txt pins (the image installs the same). Idempotent:
# a second run only checks. CUDA users: see README "Installing torch for CUDA".
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV=${MAREPO_VENV:-.venv}
TORCH_SPEC=${MAREPO_TORCH_SPEC:-torch==2.13.0}
stamp="$VENV/.marepo-installed"
want="$(sha256sum pyproject.toml constraints.txt scripts/bootstrap.sh | sha256sum | cut -c1-16) $TORCH_SPEC"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip 2>&1 | grep -v 'is ignored' || true
# torch first and pinned: an unpinned torch would pull a multi-GB CUDA build on a CPU machine.
"$VENV/bin/python" -m pip install -q -c constraints.txt "$TORCH_SPEC" 2>&1 | grep -v 'is ignored' || true
"$VENV/bin/python" -m pip install -q -c constraints.txt -e ".[dev]" "$TORCH_SPEC" 2>&1 | grep -vE "is ignored|BuildBackendWarning|^ *(!!|\*+|$)" || true
"$VENV/bin/python" -c "import torch, ray, mlflow, pyarrow, cv2, boto3, xdist, marepo, pipelines, orchestration"
echo "$want" > "$stamp"
