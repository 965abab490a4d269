#!/usr/bin/env bash
# Encoder pretraining on a lent CUDA machine, sized to its 15-minute lease: renders the synth-bench
# preset's pretraining world (pretrain.synth: 100 scenes at 180x240, on every core) and pretrains for
# pretrain.time_budget_s (360 s; the one-cycle schedule is sized to the measured step rate), then puts
# the encoder into $OUT (else bench_out/) in parts under the device's 16 MiB file limit, with its sha256.
#   benchmarks/gpu_pretrain.sh [--set pretrain.time_budget_s=300 ...]
# Back here: cat <files_at>/ace_encoder_gpu.pt.part* > weights/ace_encoder_gpu.pt; check the sha256;
# then the benchmark with it (own run folder: the stages fingerprint the encoder):
#   benchmarks/accuracy.py synth-bench --set encoder.path=weights/ace_encoder_gpu.pt --set run.name=synth-bench-gpu
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-.venv/bin/python}"
[ -x "$PYTHON" ] || PYTHON=python3
OUT_DIR="${OUT:-bench_out}"
mkdir -p "$OUT_DIR"
ENCODER="$OUT_DIR/ace_encoder_gpu.pt"
PYTHONUNBUFFERED=1 timeout 540 "$PYTHON" -m orchestration.cli pretrain-encoder synth-bench --device cuda \
    --set pretrain.synth_workers="$(nproc)" "$@" --out "$ENCODER"
sha256sum "$ENCODER" | cut -d' ' -f1 > "$ENCODER.sha256"
split -b 15M -d "$ENCODER" "$ENCODER.part"
rm "$ENCODER"
ls -l "$OUT_DIR"
