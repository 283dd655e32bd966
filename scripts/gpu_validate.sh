#!/usr/bin/env bash
# One GPU call: build, the CUDA tests, sanitizers on the newest kernels, the consistency /
# smoothness / normal-terms / pointwise benchmarks and the training step at paper scale.
# Everything lands in one tarball under $OUT (the device tool returns few files).
set -uo pipefail
. scripts/gpu_lib.sh
gpu_begin build/gpu_res
# Custom-op schemas are not part of inductor's cache key: a fresh cache per run.
export TORCHINDUCTOR_CACHE_DIR="$(mktemp -d)"
{
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
  git log --oneline -1
  step 200 $RES/build.log $PY setup.py build_ext --inplace
  step 240 $RES/pytest.log $PY -m pytest -q -p no:cacheprovider ${PYTEST_FILES:-tests} -k "${PYTEST_K:-cuda}"
  tail -n 6 $RES/pytest.log
  if [ -n "${SANITIZE-1}" ]; then   # empty: no sanitizers
    SAN="tests/test_geometric_consistency.py tests/test_smoothness.py tests/test_normal_terms.py"
    # gradcheck under memcheck is slow and adds no coverage of new code paths: left out.
    step ${MEMCHECK_TIMEOUT:-150} $RES/memcheck.log compute-sanitizer --tool memcheck $PY -m pytest -q -p no:cacheprovider $SAN \
        -k "cuda and not gradcheck"
    grep -E "passed|failed|ERROR SUMMARY" $RES/memcheck.log | tail -n 3
    step 60 $RES/racecheck.log compute-sanitizer --tool racecheck $PY -m pytest -q -p no:cacheprovider \
        tests/test_smoothness.py tests/test_normal_terms.py -k "cuda and (matches_cpu or deterministic)"
    grep -E "passed|failed|ERROR SUMMARY|hazard" $RES/racecheck.log | tail -n 3
  fi
  if [ -n "${PROFILE_OPS:-}" ]; then   # kernel time vs wall time per case
    step 120 $RES/profile.log $PY -m benchmarks.profile_cases --ops "$PROFILE_OPS"
    cat $RES/profile.log
  fi
  BENCH_OPS="${BENCH_OPS-geometric_consistency,smoothness,normal_terms,pointwise}"   # empty: no benchmarks
  if [ -n "$BENCH_OPS" ]; then
    step 150 $RES/bench.log $PY -m benchmarks.run --device cuda --ops $BENCH_OPS --out $RES
    grep -h "| articu |" $RES/*.md | sed 's/| 10cam-384x640[^|]*//; s/| B10x384x640 //' | cut -c1-170 | tail -n 40
  fi
  for mode in ${TRAIN_MODES-fp32 amp}; do
    amp=""; [ "$mode" = amp ] && amp="--amp"
    step 150 $RES/train-$mode.log $PY -m train.experiments.benchmark --height 384 --width 640 --batches ${TRAIN_BATCHES:-1,2,4,8,12,16} \
        --steps 5 --warmup 2 $amp --out $RES/train-$mode
    tail -n 7 $RES/train-$mode.log
  done
  if [ -n "${DETERMINISM:-}" ]; then
    step 90 $RES/determinism.log $PY -m benchmarks.geometric_consistency --device cuda --out $RES
    tail -n 8 $RES/determinism.log
  fi
} 2>&1 | tee "$RES/summary.txt"
cp "$RES/summary.txt" "$OUT/"
tar czf "$OUT/results.tgz" -C build gpu_res
