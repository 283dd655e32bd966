#!/usr/bin/env bash
# One GPU call: build, the whole test suite, memcheck of the consistency op, the consistency
# and pointwise benchmarks (with the deterministic-scatter cost) and the training step at paper
# scale. Everything lands in one tarball under $OUT (the device tool returns few files).
set -uo pipefail
OUT="${OUT:-build/gpu}"
RES=build/gpu_res
rm -rf "$RES"; mkdir -p "$RES" "$OUT"
PY="${PY:-python3}"
export PYTHONUNBUFFERED=1 MAX_JOBS="$(nproc)" CPATH="$PWD/build/device_include${CPATH:+:$CPATH}"
t() { local s=$SECONDS; "$@"; echo "   ($((SECONDS - s)) s, exit $?)"; }
{
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
  git log --oneline -1
  t bash -c "$PY setup.py build_ext --inplace > $RES/build.log 2>&1" || { tail -30 $RES/build.log; }
  t bash -c "timeout ${PYTEST_TIMEOUT:-300} $PY -m pytest -q -p no:cacheprovider ${PYTEST_FILES:-tests} > $RES/pytest.log 2>&1"
  tail -n 8 $RES/pytest.log
  t bash -c "timeout 120 compute-sanitizer --tool memcheck $PY -m pytest -q -p no:cacheprovider tests/test_geometric_consistency.py -k cuda > $RES/memcheck.log 2>&1"
  grep -E "passed|ERROR SUMMARY" $RES/memcheck.log | tail -n 3
  if [ -n "${BENCH:-1}" ]; then
    t bash -c "timeout 90 $PY -m benchmarks.geometric_consistency --device cuda --out $RES > $RES/determinism.log 2>&1"
    tail -n 8 $RES/determinism.log
    t bash -c "timeout 150 $PY -m benchmarks.run --device cuda --ops ${BENCH_OPS:-geometric_consistency,pointwise} --out $RES > $RES/bench.log 2>&1"
    tail -n 30 $RES/bench.log
  fi
  for mode in ${TRAIN_MODES:-fp32 amp}; do
    amp=""; [ "$mode" = amp ] && amp="--amp"
    t bash -c "timeout 150 $PY -m train.benchmark --height 384 --width 640 --batches ${TRAIN_BATCHES:-1,2,4,8} --steps 5 --warmup 2 $amp --out $RES/train-$mode > $RES/train-$mode.log 2>&1"
    tail -n 10 $RES/train-$mode.log
  done
} 2>&1 | tee "$RES/summary.txt"
cp "$RES/summary.txt" "$OUT/"
tar czf "$OUT/results.tgz" -C build gpu_res
