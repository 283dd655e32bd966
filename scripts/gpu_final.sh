#!/usr/bin/env bash
# One GPU call after scripts/gpu_check.sh's first build: the CUDA tests, the cost of the
# deterministic scatter, and the training step at paper scale (fp32 and bf16 AMP).
# The GPU image has its own torch; nothing is installed. Results under $OUT (flat: the
# device tool returns at most 8 files).
set -uo pipefail
OUT="${OUT:-build/gpu}"
mkdir -p "$OUT"
PY="${PY:-python3}"
export PYTHONUNBUFFERED=1 MAX_JOBS="$(nproc)"
{
  nvidia-smi --query-gpu=name,driver_version,clocks.max.sm,memory.total --format=csv
  git log --oneline -1
  "$PY" setup.py build_ext --inplace > /tmp/build.log 2>&1 && echo "build ok" || { tail -20 /tmp/build.log; exit 1; }
  timeout 200 "$PY" -m pytest -q -p no:cacheprovider ${PYTEST_FILES:-tests} -k cuda 2>&1 | tail -n 15
  timeout 60 "$PY" -m benchmarks.geometric_consistency --device cuda --out "$OUT" | tail -n 6
  timeout 120 "$PY" -m benchmarks.run --device cuda --ops geometric_consistency --out "$OUT" > /tmp/gc.log 2>&1; echo "consistency bench: $?"
  for mode in ${TRAIN_MODES:-fp32 amp}; do
    amp=""; [ "$mode" = amp ] && amp="--amp"
    timeout 150 "$PY" -m train.benchmark --height 384 --width 640 --batches "${TRAIN_BATCHES:-1,2,4}" --steps 5 \
      --warmup 2 $amp --out "$OUT/train${amp:+-amp}" 2>&1 | tail -n 14
  done
} 2>&1 | tee "$OUT/summary.txt"
