#!/usr/bin/env bash
# GPU measurements of the training driver (issue 7), results under $OUT (default build/gpu_train):
#   1. seconds per step and peak memory at paper scale (10 cameras, 384x640, full objective),
#      batch 1 and up to the largest batch that fits, split into networks vs objective,
#      fp32 and bf16 AMP;
#   2. the ablation table (train.ablations) on a generated synthetic dataset.
# Usage: bash scripts/gpu_train.sh [bench|ablations|all]   (default all)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
. scripts/setup.sh
OUT="${OUT:-$ROOT/build/gpu_train}"
mkdir -p "$OUT"
what="${1:-all}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.txt" 2>&1 || true

if [ "$what" = bench ] || [ "$what" = all ]; then
  "$VENV_PY" -m train.benchmark --height 384 --width 640 --batches 1,2,4,8,12,16 --steps 5 --warmup 2 \
      --out "$OUT/bench_fp32" 2>&1 | tee "$OUT/bench_fp32.log"
  "$VENV_PY" -m train.benchmark --height 384 --width 640 --batches 1,2,4,8,12,16 --steps 5 --warmup 2 --amp \
      --out "$OUT/bench_amp" 2>&1 | tee "$OUT/bench_amp.log"
fi

if [ "$what" = ablations ] || [ "$what" = all ]; then
  # 14 rows x ~60 s: 128x224, 5 sequences x 60 frames (4 train, 1 eval), 300 steps x batch 2, bf16.
  "$VENV_PY" -m train.ablations --out "$OUT/ablations" --data "$OUT/data_ablation" \
      --height 128 --width 224 --sequences 5 --frames 60 --steps 300 --batch-size 2 --max-minutes 1.5 \
      2>&1 | tee "$OUT/ablations.log"
  cp "$OUT/ablations/ablations.md" "$OUT/ablations.md" 2>/dev/null || true
fi
echo "gpu_train: results under $OUT"
