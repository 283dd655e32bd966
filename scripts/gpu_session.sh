#!/usr/bin/env bash
# Second half of a GPU session (after scripts/gpu_check.sh built the extension): the
# benchmarks of the ops added since, the photometric scaling table and an ncu profile.
set -uo pipefail
OUT="${OUT:-build/gpu}"
mkdir -p "$OUT/bench"
PY="${PY:-python3}"
export PYTHONUNBUFFERED=1
"$PY" -m benchmarks.run --device cuda --ops "${BENCH_OPS:-geometric_consistency,pointwise}" --out "$OUT/bench" > "$OUT/bench.log" 2>&1
echo "benchmarks: $?" | tee -a "$OUT/summary.txt"
"$PY" -m benchmarks.geometric_consistency --device cuda --out "$OUT/bench" > "$OUT/determinism.log" 2>&1
echo "determinism cost: $?" | tee -a "$OUT/summary.txt"
if command -v ncu > /dev/null; then
  timeout 240 ncu -k regex:photometric --metrics dram__bytes_read.sum,dram__bytes_write.sum,gpu__time_duration.sum,dram__throughput.avg.pct_of_peak_sustained_elapsed,sm__throughput.avg.pct_of_peak_sustained_elapsed \
    --csv "$PY" -m benchmarks.profile_photometric > "$OUT/bench/ncu-photometric.csv" 2> "$OUT/ncu.err"
  echo "ncu: $?" | tee -a "$OUT/summary.txt"
fi
timeout "${SCALING_TIMEOUT:-300}" "$PY" -m benchmarks.photometric_loss --device cuda --out "$OUT/bench" > "$OUT/bench-scaling.log" 2>&1
echo "photometric scaling: $?" | tee -a "$OUT/summary.txt"
