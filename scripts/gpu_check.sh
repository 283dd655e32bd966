#!/usr/bin/env bash
# The GPU machine's run, in one call: build, all tests (CUDA ones included),
# compute-sanitizer memcheck and racecheck on the CUDA tests, the CUDA
# benchmarks, and the C++ tests. Logs and results go under $OUT.
set -uo pipefail
OUT="${OUT:-build/gpu}"
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST="${TORCH_CUDA_ARCH_LIST:-9.0}" MAX_JOBS="$(nproc)"
PY="${PY:-python3}"
# Steps to run (all by default): pytest sanitizer bench ctest.
STEPS="${GPU_STEPS:-pytest sanitizer bench ctest}"
want() { case " $STEPS " in *" $1 "*) return 0 ;; *) return 1 ;; esac; }
status=0
step() { echo "== $1 (exit $2)" | tee -a "$OUT/summary.txt"; [ "$2" -eq 0 ] || status=1; }

nvidia-smi --query-gpu=name,driver_version,clocks.sm,clocks.max.sm,memory.total --format=csv | tee "$OUT/nvidia-smi.csv"
"$PY" -c "import torch; print(torch.__version__, torch.version.cuda, torch.cuda.get_device_name())" | tee -a "$OUT/summary.txt"

start=$(date +%s)
"$PY" setup.py build_ext --inplace > "$OUT/build.log" 2>&1
rc=$?; step "build ($(( $(date +%s) - start ))s)" $rc
[ $rc -eq 0 ] || { tail -n 40 "$OUT/build.log"; exit 1; }

if want pytest; then
  "$PY" -m pytest -q -p no:cacheprovider tests > "$OUT/pytest.log" 2>&1
  step "pytest: $(tail -n 1 "$OUT/pytest.log")" $?
fi

if want sanitizer; then
  for tool in ${SANITIZERS:-memcheck racecheck}; do
    compute-sanitizer --tool "$tool" --error-exitcode 3 "$PY" -m pytest -q -p no:cacheprovider tests \
      -k "cuda and (matches_cpu or deterministic or degenerate or empty or behind or bitwise)" > "$OUT/$tool.log" 2>&1
    step "compute-sanitizer $tool: $(grep -E 'ERROR SUMMARY|passed|failed' "$OUT/$tool.log" | tail -n 2 | tr '\n' ' ')" $?
  done
fi

if want ctest; then
  JOBS="$(nproc)" ARTICU_PYTHON="$PY" bash scripts/cpp_tests.sh > "$OUT/ctest.log" 2>&1
  step "ctest: $(grep -E 'tests passed|tests failed' "$OUT/ctest.log" | tail -n 1)" $?
fi

if want bench; then
  "$PY" -m benchmarks.run --device cuda --out "$OUT/bench" > "$OUT/bench.log" 2>&1
  step "benchmarks" $?
  "$PY" -m benchmarks.photometric_loss --device cuda --out "$OUT/bench" > "$OUT/bench-scaling.log" 2>&1
  step "photometric scaling + bandwidth" $?
fi

cat "$OUT/summary.txt"
exit $status
