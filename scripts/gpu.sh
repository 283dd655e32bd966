#!/usr/bin/env bash
# GPU work of this project, one device call at a time:
#
#   bash scripts/gpu.sh STEP...        run the steps in order (each one starts a bare machine:
#                                      setup and an incremental build come first where needed)
#   bash scripts/gpu.sh list           the steps, one line each
#   bash scripts/gpu.sh pack           here, before the call: copy the nanoflann header the GPU
#                                      image lacks into build/device_include (carry that folder)
#   GPU_DRY_RUN=1 bash scripts/gpu.sh STEP...   print what each step would run, run nothing
#
# Examples (from the repository root of the device machine's copy):
#   bash scripts/gpu.sh test sanitize bench                  # CUDA tests, sanitizers, op benchmarks
#   SANITIZE=memcheck PYTEST_K="cuda and smoothness" bash scripts/gpu.sh test sanitize
#   BUDGET=215 ABL_JOBS=5 bash scripts/gpu.sh ablations      # the ablation table, main job's schedule
#   TRAIN_MODES=amp TRAIN_BATCHES=1,4 bash scripts/gpu.sh train-bench
#   PROCS=1,2,4,8 bash scripts/gpu.sh scaling                # on a several-GPU kind
#
# What comes back under $OUT (default build/gpu-out; at most 8 files, none in subfolders):
# summary.txt (everything this call printed), gpu-logs.tgz (build/gpu: every log and output of
# the call, without checkpoints, TensorBoard folders or images) and up to GPU_KEEP (6) key
# .md/.json/.csv files, named as benchmarks/results/ names them (its README: the naming scheme
# and the index, where a kept file goes once committed).
#
# The call's time: BUDGET seconds (default 560; one device command may run 600). Each command
# gets min(its own limit, the time left) and is skipped with under 20 s left; ablations and
# train size their training to the time left, so put them last.
#
# Knobs (environment; step-specific ones are listed with the steps):
#   OUT, PY (python3), BUDGET, GPU_KEEP, GPU_DRY_RUN, GPU_STEPS (the steps when none are given),
#   GPU_RES (build/gpu: the call's working folder, emptied first),
#   TORCH_CUDA_ARCH_LIST (9.0), MAX_JOBS (all cores).
# A new step: a function step_NAME (dashes in NAME become underscores) that starts with
# `ensure_built || return 1`, runs its commands through `run MAX_S LOG CMD...`, hands key
# files to `keep FILE NAME TOPIC`, and a `#:` line above it for `list`.
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.." || exit 1

OUT="${OUT:-build/gpu-out}"
RES="${GPU_RES:-build/gpu}"          # this call's logs and outputs; emptied at the start of a call
PY="${PY:-python3}"
BUDGET="${BUDGET:-560}"
DRY="${GPU_DRY_RUN:-}"
GPU_KEEP="${GPU_KEEP:-6}"
STAMP=build/.gpu-built              # build key of the extension in place (kept between calls)

export PYTHONUNBUFFERED=1 MAX_JOBS="${MAX_JOBS:-$(nproc)}" TORCH_CUDA_ARCH_LIST="${TORCH_CUDA_ARCH_LIST:-9.0}"
export CPATH="$PWD/build/device_include${CPATH:+:$CPATH}"
# NVLink multicast stays off: a program that uses it can put a host's shared GPUs out of service.
export NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1 NVSHMEM_DISABLE_NVLS=1

# ------------------------------------------------------------------------------ helpers

run() {   # run MAX_SECONDS LOG COMMAND...: COMMAND > LOG (stdout and stderr) within the budget
  local max=$1 log=$2; shift 2
  if [ -n "$DRY" ]; then echo "   would run (<= ${max} s, > $log): $(quote "$@")"; return 0; fi
  local left=$((BUDGET - SECONDS))
  if [ "$left" -lt 20 ]; then echo "   SKIPPED (budget: ${left} s left): $*"; return 124; fi
  [ "$max" -gt "$left" ] && max=$left
  mkdir -p "$(dirname "$log")"
  local s=$SECONDS rc
  timeout -k 10 "$max" "$@" > "$log" 2>&1
  rc=$?
  echo "   [$((SECONDS - s)) s, exit $rc$([ $rc -eq 124 ] && echo ', timed out')] ${log#"$RES"/}"
  return $rc
}

quote() {   # the arguments as one shell line: plain words as they are, the rest in single quotes
  local a q=()
  for a in "$@"; do
    if [[ $a =~ ^[A-Za-z0-9_./=:,+@%-]+$ ]]; then q+=("$a"); else q+=("'${a//\'/\'\\\'\'}'"); fi
  done
  echo "${q[*]}"
}

show() {   # show FILE [LINES]: the end of a log (nothing in a dry run)
  [ -z "$DRY" ] && [ -f "$1" ] && tail -n "${2:-6}" "$1"
  return 0
}

keep() {   # keep FILE NAME TOPIC: FILE comes back as $OUT/NAME; its place: benchmarks/results/TOPIC/NAME
  if [ -n "$DRY" ]; then echo "   would keep $1 as $2 (benchmarks/results/$3/)"; return 0; fi
  if [ -s "$1" ]; then printf '%s\t%s\t%s\n' "$1" "$2" "$3" >> "$RES/.keep"; else echo "   missing or empty: $1"; fi
}

keep_dir() {   # keep_dir DIR TOPIC: every .md/.json/.csv in DIR, under its own (harness-made) name
  if [ -n "$DRY" ]; then echo "   would keep $1/*.{md,json,csv} (benchmarks/results/$2/)"; return 0; fi
  local f
  for f in "$1"/*.md "$1"/*.json "$1"/*.csv; do [ -f "$f" ] && keep "$f" "$(basename "$f")" "$2"; done
  return 0
}

slug() { echo "${SLUG:-gpu}"; }   # the device part of result names, set by ensure_built

set_slug() {   # benchmarks.harness.device_slug, once per call
  if [ -n "$DRY" ]; then SLUG=DEVICE; return; fi
  [ -n "${SLUG:-}" ] || SLUG=$("$PY" -c "from benchmarks.harness import device_slug; print(device_slug('cuda'))" 2>/dev/null)
  [ -n "$SLUG" ] || { SLUG=gpu; echo "   no CUDA device name: results named '-gpu-'"; }
}

minutes_left() {   # minutes_left RESERVE_S DIVISOR: (time left - reserve) / divisor, as "M.T" minutes
  local tenths=$(( (BUDGET - SECONDS - $1) * 10 / 60 / $2 ))
  [ "$tenths" -gt 0 ] || tenths=0
  echo "$((tenths / 10)).$((tenths % 10))"
}

build_key() {   # what the built extension depends on: its sources, the build script, interpreter, flags
  { find csrc setup.py -type f -print0 | sort -z | xargs -0 sha1sum
    echo "$PY ${TORCH_CUDA_ARCH_LIST} ${NVCC_FLAGS:-} ${ARTICU_DEBUG:-} ${ARTICU_WITH_CUDA:-}"; } | sha1sum | cut -c1-16
}

ensure_setup() {
  [ -n "${SETUP_FAILED:-}" ] && { echo "   setup failed earlier in this call"; return 1; }
  [ -n "${SETUP_DONE:-}" ] || step_setup
}

ensure_built() {   # cheap when the extension in place matches the sources (build/.gpu-built)
  ensure_setup || return 1
  [ -n "${BUILT:-}" ] && return 0
  [ -n "${BUILD_FAILED:-}" ] && { echo "   build failed earlier in this call"; return 1; }
  if [ -z "$DRY" ] && [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$(build_key)" ] && compgen -G "articu_ops/_C*.so" > /dev/null; then
    echo "   extension up to date ($STAMP)"; BUILT=1; set_slug; return 0
  fi
  step_build
}

# ------------------------------------------------------------------------------ steps

#: setup           machine, GPU, torch, nvcc and header check (runs first in every call by itself)
step_setup() {
  SETUP_DONE=1
  if [ -n "$DRY" ]; then echo "   would check: nvidia-smi, $PY (torch, CUDA device), nvcc, Eigen and nanoflann headers"; return 0; fi
  # Custom-op schemas are not part of inductor's cache key: a fresh cache per call.
  TORCHINDUCTOR_CACHE_DIR="${TORCHINDUCTOR_CACHE_DIR:-$(realpath -m "$RES")/inductor-cache}"
  export TORCHINDUCTOR_CACHE_DIR
  echo "   $(hostname), $(nproc) CPUs; commit $(git log -1 --format='%h %s' 2>/dev/null | cut -c1-90 || echo '(no git history in this copy)')"
  command -v nvidia-smi > /dev/null || { echo "   no nvidia-smi: not a GPU machine"; SETUP_FAILED=1; return 1; }
  nvidia-smi --query-gpu=index,name,driver_version,memory.total --format=csv,noheader | sed 's/^/   /' \
    || { echo "   nvidia-smi failed: no usable GPU"; SETUP_FAILED=1; return 1; }
  "$PY" -c "import torch; print('   torch', torch.__version__, 'CUDA', torch.version.cuda, torch.cuda.device_count(), 'device(s)')" \
    || { echo "   $PY has no torch (PY= names the interpreter)"; SETUP_FAILED=1; return 1; }
  command -v nvcc > /dev/null || [ -x "${CUDA_HOME:-/usr/local/cuda}/bin/nvcc" ] || echo "   no nvcc: the build will lack CUDA kernels"
  local d nano=""
  for d in ${CPATH//:/ } /usr/include /usr/local/include; do [ -f "$d/nanoflann.hpp" ] && { nano=$d; break; }; done
  if [ -z "$nano" ]; then
    echo "   nanoflann.hpp not found: run 'bash scripts/gpu.sh pack' where it is installed and carry build/device_include"
    SETUP_FAILED=1; return 1
  fi
  if [ -z "${EIGEN3_INCLUDE_DIR:-}" ] && [ ! -f /usr/include/eigen3/Eigen/Dense ] && [ -f build/device_include/eigen3/Eigen/Dense ]; then
    export EIGEN3_INCLUDE_DIR="$PWD/build/device_include/eigen3"
  fi
  echo "   nanoflann: $nano; Eigen: ${EIGEN3_INCLUDE_DIR:-/usr/include/eigen3}"
  # Python packages the GPU image lacks (kornia for the benchmark), as wheels brought by pack.
  if compgen -G "build/device_include/wheels/*.whl" > /dev/null; then
    "$PY" -m pip install -q --no-index --no-deps --target build/pydeps build/device_include/wheels/*.whl > /dev/null 2>&1 \
      && export PYTHONPATH="$PWD/build/pydeps${PYTHONPATH:+:$PYTHONPATH}" && echo "   wheels: $(cd build/device_include/wheels && ls *.whl | tr '\n' ' ')" \
      || echo "   wheels in build/device_include/wheels did not install (the kornia benchmark variant will be skipped)"
  fi
}

#: build           the extension in place (incremental; every step that needs it builds it when stale)
step_build() {
  ensure_setup || return 1
  if ! run "${BUILD_TIMEOUT:-300}" "$RES/build.log" "$PY" setup.py build_ext --inplace; then
    show "$RES/build.log" 30; BUILD_FAILED=1; return 1
  fi
  [ -n "$DRY" ] && { BUILT=1; set_slug; return 0; }
  # ARTICU_WITH_CUDA=0 (setup.py's switch) builds without kernels on purpose; otherwise they must be there.
  "$PY" -c "import articu_ops as a; assert a.cuda_built() or '${ARTICU_WITH_CUDA:-}' == '0', 'the extension has no CUDA kernels'
print('   articu_ops', a.build_info())" || { BUILD_FAILED=1; return 1; }
  build_key > "$STAMP"
  BUILT=1; set_slug
}

#: test            pytest on PYTEST_FILES (tests) -k PYTEST_K (cuda; empty: every test); TEST_TIMEOUT=300
step_test() {
  ensure_built || return 1
  local k=(); [ -n "${PYTEST_K-cuda}" ] && k=(-k "${PYTEST_K-cuda}")
  # shellcheck disable=SC2086  # PYTEST_FILES is a list
  run "${TEST_TIMEOUT:-300}" "$RES/pytest.log" "$PY" -m pytest -q -p no:cacheprovider ${PYTEST_FILES:-tests} ${k[@]+"${k[@]}"}
  local rc=$?; show "$RES/pytest.log" 4; return $rc
}

SAN_FILES_DEFAULT="tests/test_depth_to_normals.py tests/test_reproject.py tests/test_photometric_loss.py
  tests/test_geometric_consistency.py tests/test_smoothness.py tests/test_normal_terms.py"
#: sanitize        compute-sanitizer SANITIZE ("memcheck racecheck"; empty: none) on SAN_FILES (the CUDA ops' tests);
#:                 MEMCHECK_K / RACECHECK_K select the tests, MEMCHECK_TIMEOUT=150, RACECHECK_TIMEOUT=120
step_sanitize() {
  local tools="${SANITIZE-${SANITIZERS:-memcheck racecheck}}" tool k t rc=0
  [ -n "$tools" ] || { echo "   SANITIZE is empty: no sanitizer"; return 0; }
  ensure_built || return 1
  for tool in $tools; do
    case $tool in   # gradcheck under memcheck is slow and reaches no other kernel paths
      memcheck) k="${MEMCHECK_K:-cuda and not gradcheck and (matches_cpu or deterministic or degenerate or empty or behind or bitwise)}"
                t=${MEMCHECK_TIMEOUT:-150} ;;
      *) k="${RACECHECK_K:-cuda and (matches_cpu or deterministic)}"; t=${RACECHECK_TIMEOUT:-120} ;;
    esac
    # shellcheck disable=SC2086
    run "$t" "$RES/$tool.log" compute-sanitizer --tool "$tool" --error-exitcode 3 \
      "$PY" -m pytest -q -p no:cacheprovider ${SAN_FILES:-$SAN_FILES_DEFAULT} -k "$k" || rc=1
    [ -z "$DRY" ] && grep -E "ERROR SUMMARY|RACECHECK SUMMARY|passed|failed" "$RES/$tool.log" | tail -n 3
  done
  return $rc
}

#: ctest           the C++ GoogleTest suite (scripts/cpp_tests.sh; needs GoogleTest on the machine); CTEST_TIMEOUT=300
step_ctest() {
  ensure_built || return 1
  run "${CTEST_TIMEOUT:-300}" "$RES/ctest.log" env JOBS="$(nproc)" ARTICU_PYTHON="$PY" bash scripts/cpp_tests.sh
  local rc=$?; [ -z "$DRY" ] && grep -E "tests passed|tests failed" "$RES/ctest.log" | tail -n 1; return $rc
}

#: bench           op benchmarks: python -m benchmarks.run --device cuda [--ops BENCH_OPS] (default every op); BENCH_TIMEOUT=400
step_bench() {
  ensure_built || return 1
  local ops=(); [ -n "${BENCH_OPS:-}" ] && ops=(--ops "$BENCH_OPS")
  run "${BENCH_TIMEOUT:-400}" "$RES/bench.log" "$PY" -m benchmarks.run --device cuda ${ops[@]+"${ops[@]}"} --out "$RES/ops"
  local rc=$?
  [ -z "$DRY" ] && grep -h "| articu |" "$RES"/ops/*.md 2>/dev/null | cut -c1-170 | tail -n 40
  keep_dir "$RES/ops" ops; return $rc
}

#: bench-scaling   photometric_loss vs resolution and context set, bandwidth model (benchmarks.photometric_loss); BENCH_SCALING_TIMEOUT=300
step_bench_scaling() {
  ensure_built || return 1
  run "${BENCH_SCALING_TIMEOUT:-300}" "$RES/bench_scaling.log" "$PY" -m benchmarks.photometric_loss --device cuda --out "$RES/ops_scaling"
  local rc=$?; keep_dir "$RES/ops_scaling" ops; return $rc
}

#: determinism     cost of the consistency ops' deterministic scatter vs float atomics (benchmarks.geometric_consistency)
step_determinism() {
  ensure_built || return 1
  run 90 "$RES/determinism.log" "$PY" -m benchmarks.geometric_consistency --device cuda --out "$RES/ops_determinism"
  local rc=$?; show "$RES/determinism.log" 8; keep_dir "$RES/ops_determinism" ops; return $rc
}

#: ncu             Nsight Compute counters of the photometric kernels (benchmarks.profile_photometric); then what limits
#:                 the photometric and PNC backward kernels (sections, stall reasons: benchmarks.ncu_limits);
#:                 NCU_TIMEOUT=240, NCU_LIMITS_TIMEOUT=300
step_ncu() {
  ensure_built || return 1
  [ -n "$DRY" ] || command -v ncu > /dev/null || { echo "   no ncu on this machine"; return 1; }
  run "${NCU_TIMEOUT:-240}" "$RES/ncu.log" ncu -k regex:photometric --csv --metrics \
    dram__bytes_read.sum,dram__bytes_write.sum,gpu__time_duration.sum,dram__throughput.avg.pct_of_peak_sustained_elapsed,sm__throughput.avg.pct_of_peak_sustained_elapsed \
    "$PY" -m benchmarks.profile_photometric
  local rc=$? csv; csv="$RES/photometric_loss-$(slug)-ncu.csv"
  [ -z "$DRY" ] && grep '^"' "$RES/ncu.log" > "$csv"
  keep "$csv" "$(basename "$csv")" ops
  local sections=() s
  for s in SpeedOfLight Occupancy LaunchStats WarpStateStats SchedulerStats; do sections+=(--section "$s"); done
  run "${NCU_LIMITS_TIMEOUT:-300}" "$RES/ncu-limits.log" ncu -k 'regex:photometric_backward|consistency_backward' \
    --csv --page details "${sections[@]}" --metrics "$("$PY" -m benchmarks.ncu_limits --metrics)" \
    "$PY" -m benchmarks.profile_photometric --pnc
  local rc2=$? md; md="$RES/photometric_loss-$(slug)-ncu-limits.md"
  if [ -z "$DRY" ]; then
    { echo "# What limits the photometric and PNC backward kernels, $(slug) (ncu sections, stall reasons)"; echo
      "$PY" -m benchmarks.ncu_limits "$RES/ncu-limits.log"; } > "$md" && cat "$md"
  fi
  keep "$md" "$(basename "$md")" ops
  [ $rc -eq 0 ] && return $rc2; return $rc
}

#: ab              ops in two builds (benchmarks.ab_builds --device cuda, alternating processes), AB_OPS
#:                 ("photometric pnc"): the base is AB_SRC (build/ab_src.tgz, made here by `git archive -o
#:                 build/ab_src.tgz REV csrc setup.py articu_ops` and carried), built in build/ab_base (kept between
#:                 calls on one machine); AB_SIZES (384x640), AB_LABEL (ab); AB_BUILD_TIMEOUT=300, AB_TIMEOUT=240 an op
step_ab() {
  ensure_built || return 1
  local src="${AB_SRC:-build/ab_src.tgz}" base=build/ab_base sizes=() s
  if [ -z "$DRY" ] && [ ! -f "$src" ]; then
    echo "   no $src: make it before the call (git archive -o $src REV csrc setup.py articu_ops) and carry it"; return 1
  fi
  if [ -n "$DRY" ] || ! compgen -G "$base/articu_ops/_C*.so" > /dev/null; then
    [ -n "$DRY" ] || { rm -rf "$base" && mkdir -p "$base" && tar xzf "$src" -C "$base"; } || return 1
    run "${AB_BUILD_TIMEOUT:-300}" "$RES/ab-build.log" bash -c "cd $base && $PY setup.py build_ext --inplace" \
      || { show "$RES/ab-build.log" 20; return 1; }
  fi
  for s in ${AB_SIZES:-384x640}; do sizes+=(--size "$s"); done
  local op rc=0
  for op in ${AB_OPS:-photometric pnc}; do
    run "${AB_TIMEOUT:-240}" "$RES/ab-$op.log" "$PY" -m benchmarks.ab_builds --a "$base" --device cuda --op "$op" \
      --label "${AB_LABEL:-ab}" "${sizes[@]}" --out "$RES/ab" || rc=1
    show "$RES/ab-$op.log" 14
  done
  keep_dir "$RES/ab" ops; return $rc
}

#: profile         kernel time vs wall time per case (benchmarks.profile_cases --ops PROFILE_OPS, default smoothness,normal_terms)
step_profile() {
  ensure_built || return 1
  local names="${PROFILE_OPS:-smoothness,normal_terms}"
  run 120 "$RES/profile.log" "$PY" -m benchmarks.profile_cases --ops "$names"
  local rc=$?; keep "$RES/profile.log" "${names//,/-}-$(slug)-profile.txt" ops; return $rc
}

#: autograd-floor  the host-side floor of one forward+backward call (benchmarks.autograd_floor)
step_autograd_floor() {
  ensure_built || return 1
  run 60 "$RES/autograd_floor.log" "$PY" -m benchmarks.autograd_floor --device cuda
  local rc=$? md; md="$RES/autograd_floor-$(slug).md"
  [ -z "$DRY" ] && sed -n '/^# autograd floor/,$p' "$RES/autograd_floor.log" > "$md" && cat "$md"
  keep "$md" "$(basename "$md")" ops; return $rc
}

#: train-bench     the training step at 384x640 (python -m train.experiments.benchmark) for TRAIN_MODES ("fp32 amp amp-cl";
#:                 -cl: channels-last networks; amp-fit1: amp with the prior fit on every pixel) at TRAIN_BATCHES
#:                 (1,2,4,8,12,16) with the objective TRAIN_OBJECTIVES (articu,graphed,eager,compiled,kornia);
#:                 TRAIN_BENCH_TIMEOUT=300
step_train_bench() {
  ensure_built || return 1
  local mode amp rc=0
  for mode in ${TRAIN_MODES-fp32 amp amp-cl}; do
    amp=()
    case "$mode" in   # amp: bf16 networks; -cl: channels-last networks; -fit1: the prior fit on every pixel
      amp) amp=(--amp) ;;
      amp-fit1) amp=(--amp --set objective.prior_fit_stride=1) ;;
      amp-cl) amp=(--amp --set train.channels_last=true) ;;
      fp32-cl) amp=(--set train.channels_last=true) ;;
    esac
    run "${TRAIN_BENCH_TIMEOUT:-300}" "$RES/train_step-$mode.log" "$PY" -m train.experiments.benchmark --height 384 --width 640 \
      --batches "${TRAIN_BATCHES:-1,2,4,8,12,16}" --steps 5 --warmup 2 ${amp[@]+"${amp[@]}"} \
      --objectives "${TRAIN_OBJECTIVES:-articu,graphed,eager,compiled,kornia}" --out "$RES/train_step-$mode" || rc=1
    show "$RES/train_step-$mode.log" 7
    keep "$RES/train_step-$mode/benchmark.md" "train_step-$(slug)-$mode.md" training
    keep "$RES/train_step-$mode/benchmark.json" "train_step-$(slug)-$mode.json" training
  done
  return $rc
}

#: tune            the main job's schedule check (python -m train.experiments.tune) on variants TUNE; TUNE_TIMEOUT=200
step_tune() {
  ensure_built || return 1
  run "${TUNE_TIMEOUT:-200}" "$RES/tune.log" "$PY" -m train.experiments.tune --out "$RES/tune" --data build/data_main --max-minutes 0.5 \
    --variants "${TUNE:-base,chp,chp_x3,chp_x10,chp_x3_spatial_x3,ch_x10}"
  local rc=$?; show "$RES/tune.log" 9
  keep "$RES/tune/tune.md" "tune-$(slug).md" training; keep "$RES/tune/tune.json" "tune-$(slug).json" training
  return $rc
}

# The main job's settings (train/README.md), fp32 so the numbers compare with the CPU table.
MAIN_JOB_SET=(--set objective.ch_normals=prior --set objective.w_ch=0.03 --set train.lr=3e-4 --set model.pose_scale=0.5)
#: ablations       the ablation table at the main job's schedule (64x112, 150 steps), ABL_JOBS (4) rows at once,
#:                 trained within the time left (ABL_WORKERS=2, ABL_SET, ABL_TIMEOUT=600)
step_ablations() {
  ensure_built || return 1
  # shellcheck disable=SC2086  # ABL_SET: more --set arguments
  run "${ABL_TIMEOUT:-600}" "$RES/ablations.log" "$PY" -m train.experiments.ablations --out "$RES/ablations" --data build/data_main \
    --height 64 --width 112 --sequences 3 --frames 36 --steps 150 --batch-size 1 --max-minutes 4 \
    --budget-minutes "$(minutes_left 25 1)" --jobs "${ABL_JOBS:-4}" "${MAIN_JOB_SET[@]}" \
    --set train.amp=false --set data.num_workers="${ABL_WORKERS:-2}" ${ABL_SET:-}
  local rc=$?; [ -z "$DRY" ] && head -n 24 "$RES/ablations/ablations.md" 2>/dev/null
  keep "$RES/ablations/ablations.md" "ablations-$(slug).md" training
  keep "$RES/ablations/ablations.json" "ablations-$(slug).json" training
  return $rc
}

#: ablations-large the ablation table at 128x224 (5 sequences x 60 frames, 300 steps x batch 2), ABL_JOBS (3) rows
#:                 at once, within the time left (ABL_WORKERS=4, ABL_SET, ABL_TIMEOUT=400)
step_ablations_large() {
  ensure_built || return 1
  # shellcheck disable=SC2086
  run "${ABL_TIMEOUT:-400}" "$RES/ablations_large.log" "$PY" -m train.experiments.ablations --out "$RES/ablations_large" \
    --data build/data_ablation --height 128 --width 224 --sequences 5 --frames 60 --steps 300 --batch-size 2 \
    --budget-minutes "$(minutes_left 60 1)" --jobs "${ABL_JOBS:-3}" --set data.num_workers="${ABL_WORKERS:-4}" ${ABL_SET:-}
  local rc=$?; [ -z "$DRY" ] && head -n 24 "$RES/ablations_large/ablations.md" 2>/dev/null
  keep "$RES/ablations_large/ablations.md" "ablations-$(slug)-128x224.md" training
  keep "$RES/ablations_large/ablations.json" "ablations-$(slug)-128x224.json" training
  return $rc
}

#: scaling         data-parallel throughput at PROCS (1,2,4,8) GPUs, 384x640, NCCL (python -m train.experiments.scaling); SCALING_STEPS=30,
#:                 SCALING_BATCH=1 per GPU, SCALING_WORKERS=4, SCALING_SET, SCALING_TIMEOUT=500
step_scaling() {
  ensure_built || return 1
  # shellcheck disable=SC2086
  run "${SCALING_TIMEOUT:-500}" "$RES/scaling.log" "$PY" -m train.experiments.scaling --out "$RES/scaling" --data build/data_scaling \
    --procs "${PROCS:-1,2,4,8}" --height 384 --width 640 --steps "${SCALING_STEPS:-${STEPS:-30}}" --warmup 5 \
    --batch-size "${SCALING_BATCH:-${BATCH:-1}}" --set data.num_workers="${SCALING_WORKERS:-${WORKERS:-4}}" ${SCALING_SET:-}
  local rc=$?; [ -z "$DRY" ] && cat "$RES/scaling/scaling.md" 2>/dev/null
  keep "$RES/scaling/scaling.md" "scaling-$(slug)-nccl.md" training
  keep "$RES/scaling/scaling.json" "scaling-$(slug)-nccl.json" training
  return $rc
}

#: main            the main job (python -m train.main: two trainings, evaluation, table) on the GPU; MAIN_ARGS
step_main() {
  ensure_built || return 1
  # shellcheck disable=SC2086  # MAIN_ARGS: more arguments of train.main
  run "${MAIN_TIMEOUT:-600}" "$RES/main.log" "$PY" -m train.main --out "$RES/main" --data build/data_main \
    --max-minutes "$(minutes_left 90 2)" ${MAIN_ARGS:-}
  local rc=$?; show "$RES/main.log" 12
  keep "$RES/main/results.md" "main_job-$(slug).md" training
  keep "$RES/main/results.json" "main_job-$(slug).json" training
  return $rc
}

#: train           one training run (python -m train.train --eval) on a generated dataset (TRAIN_DATA, TRAIN_HEIGHT=192,
#:                 TRAIN_WIDTH=320, TRAIN_SEQUENCES=4, TRAIN_FRAMES=60), capped at the time left; TRAIN_SET: more --set
step_train() {
  ensure_built || return 1
  local data="${TRAIN_DATA:-build/data_train_${TRAIN_HEIGHT:-192}x${TRAIN_WIDTH:-320}}" size rc
  size=(--set data.height="${TRAIN_HEIGHT:-192}" --set data.width="${TRAIN_WIDTH:-320}")
  if [ -n "$DRY" ] || [ ! -f "$data/dataset.json" ]; then
    run 300 "$RES/train_data.log" "$PY" -m train.data.generate --out "$data" --sequences "${TRAIN_SEQUENCES:-4}" \
      --frames "${TRAIN_FRAMES:-60}" --height "${TRAIN_HEIGHT:-192}" --width "${TRAIN_WIDTH:-320}" --quiet || return 1
  fi
  # shellcheck disable=SC2086  # TRAIN_SET: more --set arguments
  run "${TRAIN_TIMEOUT:-600}" "$RES/train.log" "$PY" -m train.train --out "$RES/train" --eval --set data.root="$data" \
    "${size[@]}" --set train.max_minutes="$(minutes_left 60 1)" ${TRAIN_SET:-}
  rc=$?; show "$RES/train.log" 12
  keep "$RES/train/eval/metrics.md" "train-$(slug).md" training
  keep "$RES/train/eval/metrics.json" "train-$(slug).json" training
  return $rc
}

#: sweep           variants x seeds trained at once (python -m train.experiments.sweep SWEEP_ARGS), resumable:
#:                 the runs live in SWEEP_OUT (build/sweep, kept between calls on one machine), so the same call
#:                 again continues them; trained within the time left; SWEEP_TIMEOUT=600
step_sweep() {
  ensure_built || return 1
  local out="${SWEEP_OUT:-build/sweep}" rc
  # shellcheck disable=SC2086  # SWEEP_ARGS: the sweep's own arguments (no spaces inside one)
  run "${SWEEP_TIMEOUT:-600}" "$RES/sweep.log" "$PY" -m train.experiments.sweep --out "$out" \
    --budget-minutes "$(minutes_left 40 1)" ${SWEEP_ARGS:-}
  rc=$?; show "$RES/sweep.log" 30
  keep_sweep "$out"; return $rc
}

keep_sweep() {   # keep_sweep OUT: a sweep's table, JSON and (as a .tgz) configs, logs, curves, metrics, a few PNGs
  keep "$1/sweep.json" "sweep-$(basename "$1")-$(slug).json" training
  keep "$1/sweep.md" "sweep-$(basename "$1")-$(slug).md" training
  if [ -z "$DRY" ] && [ -d "$1" ]; then
    tar czf "$RES/sweep-runs-$(basename "$1").tgz" --exclude='*.pt' --exclude='tb' -C "$(dirname "$1")" "$(basename "$1")"
    keep "$RES/sweep-runs-$(basename "$1").tgz" "sweep-runs-$(basename "$1")-$(slug).tgz" training
  fi
}

#: data-bench      the data pipeline at paper scale (python -m train.experiments.data_bench): generate DATA_BENCH_DATA
#:                 (build/data_paper: 2 sequences x 10 frames at 384x640 on all cores), then per-sample parts and DataLoader
#:                 samples/s with DATA_WORKERS (0,4,8,14) at batch 8, against the step time of train-bench's amp run if present
step_data_bench() {
  ensure_built || return 1
  local data="${DATA_BENCH_DATA:-build/data_paper}" rc=0 step_json=()
  if [ ! -f "$data/dataset.json" ]; then
    run 300 "$RES/data_paper.log" "$PY" -m train.data.generate --out "$data" --sequences 2 --frames 10 \
      --height 384 --width 640 --quiet || return 1
  fi
  [ -f "$RES/train_step-amp/benchmark.json" ] && step_json=(--step-json "$RES/train_step-amp/benchmark.json")
  run "${DATA_BENCH_TIMEOUT:-300}" "$RES/data_bench.log" "$PY" -m train.experiments.data_bench --data "$data" \
    --batch 8 --workers "${DATA_WORKERS:-0,4,8,14}" --batches 6 ${step_json[@]+"${step_json[@]}"} \
    --out "$RES/data_bench" || rc=1
  show "$RES/data_bench.log" 24
  keep "$RES/data_bench/data_bench.md" "data_pipeline-$(slug).md" training
  keep "$RES/data_bench/data_bench.json" "data_pipeline-$(slug).json" training
  return $rc
}

#: recipe          the GPU training recipe: generate RECIPE_DATA (RECIPE_GENERATE 8,60,2: 8 sequences x 60 frames,
#:                 supersampled x2, one held out) at RECIPE_SIZE (128x224), train the full objective (defaults +
#:                 RECIPE_SET) for RECIPE_STEPS (4000) x batch 4, lr 2e-4, AMP, seeds RECIPE_SEEDS (0,1) at once, held-out
#:                 curves every 250 steps, then evaluate (frames decoded once, into RECIPE_DATA-decoded); resumable in
#:                 RECIPE_OUT (build/recipe): repeat the call
step_recipe() {
  local size="${RECIPE_SIZE:-128x224}"
  SWEEP_OUT="${RECIPE_OUT:-build/recipe}" SWEEP_ARGS="--data ${RECIPE_DATA:-build/data_recipe} \
--generate ${RECIPE_GENERATE:-8,60,2} --height ${size%x*} --width ${size#*x} --steps ${RECIPE_STEPS:-4000} \
--seeds ${RECIPE_SEEDS:-0,1} --jobs 2 --variant recipe${RECIPE_SET:+:$RECIPE_SET} --set train.batch_size=4 \
--set train.amp=true --set train.lr=2e-4 --set data.num_workers=4 --set data.decode_cache=${RECIPE_DATA:-build/data_recipe}-decoded \
--set train.eval_every=250 --set train.eval_samples=24 --set eval.num_vis=3" step_sweep
}

#: findings        the paper's findings at the CPU recipe's schedule (64x112, FINDINGS_STEPS (1200) x batch 1, lr 3e-4,
#:                 fp32, seeds 0,1) on FINDINGS_DATA (generated 8,60,2 at 64x112 here): full objective, WV-only, the
#:                 peer presets, CV none / S1+S2, no PNC, no CH, ~L_NC, C6-C4; FINDINGS_JOBS (6) runs at once,
#:                 resumable in FINDINGS_OUT (build/findings): repeat the call
step_findings() {
  SWEEP_OUT="${FINDINGS_OUT:-build/findings}" SWEEP_ARGS="--data ${FINDINGS_DATA:-build/data_findings} --generate 8,60,2 \
--height 64 --width 112 --steps ${FINDINGS_STEPS:-1200} --seeds 0,1 --jobs ${FINDINGS_JOBS:-6} --threads 2 --variant full \
--variant wv_only:objective.cv_spatial=;objective.cv_spatial_temporal=;objective.w_photo_cv_s=0;objective.w_photo_cv_st=0;objective.w_vpc=0 \
--variant row:cvcdepth --variant row:geosurdepth --variant row:cv_none \
--variant cv_s1s2:objective.cv_spatial=1,2;objective.cv_spatial_temporal=1,2 --variant row:no_pnc --variant row:no_ch \
--variant row:nc_depth_interp --variant row:c6c4 --set train.batch_size=1 --set train.lr=3e-4 --set train.amp=false \
--set data.num_workers=1 --set data.decode_cache=${FINDINGS_DATA:-build/data_findings}-decoded --set train.eval_every=300 \
--set train.eval_samples=24 --set eval.num_vis=1" step_sweep
}

RECIPE_BG_LOG=build/recipe-bg.log
recipe_running() { pgrep -f "train.experiments.sweep --out ${RECIPE_OUT:-build/recipe} " > /dev/null; }
#: recipe-bg       the recipe started detached (its own session: it outlives this call and runs on while the machine
#:                 stays warm, so the steps after it and the next calls share the GPU with it), within RECIPE_BG_S
#:                 (1500) s of its own; its summary: build/recipe-bg.log. Then e.g. test sanitize recipe-wait
step_recipe_bg() {
  ensure_built || return 1
  local s="${RECIPE_BG_S:-1500}"
  if [ -n "$DRY" ]; then echo "   would start detached: BUDGET=$s GPU_RES=build/gpu-recipe bash scripts/gpu.sh recipe"; return 0; fi
  if recipe_running; then echo "   a recipe is running already"; return 0; fi
  BUDGET="$s" SWEEP_TIMEOUT="$s" GPU_RES=build/gpu-recipe OUT=build/gpu-recipe-out \
    setsid nohup bash "${BASH_SOURCE[0]}" recipe > "$RECIPE_BG_LOG" 2>&1 < /dev/null &
  echo "   started (pid $!), summary in $RECIPE_BG_LOG"
}

#: recipe-wait     wait, within this call's time, for the detached recipe; keep what it has written (a call that
#:                 ends first leaves it running: call recipe-wait again on the warm machine)
step_recipe_wait() {
  ensure_built || return 1   # up to date after recipe-bg; on a bare machine it has nothing to wait for
  local out="${RECIPE_OUT:-build/recipe}"
  if [ -z "$DRY" ]; then
    while recipe_running && [ $((BUDGET - SECONDS)) -gt 45 ]; do sleep 5; done
    recipe_running && echo "   still running: call recipe-wait again"
    show "$RECIPE_BG_LOG" 12
    [ -f build/gpu-recipe/sweep.log ] && cp build/gpu-recipe/sweep.log "$RES/recipe-sweep.log"
  fi
  keep_sweep "$out"
}

# ------------------------------------------------------------------------------ the call

list_steps() { sed -n 's/^#: \{0,1\}//p' "${BASH_SOURCE[0]}"; }

pack() {   # runs here, not on the device: the headers the GPU image lacks, to carry
  local src="${NANOFLANN:-/usr/include/nanoflann.hpp}"
  [ -f "$src" ] || { echo "pack: $src not found (install libnanoflann-dev or set NANOFLANN=path/to/nanoflann.hpp)" >&2; return 1; }
  mkdir -p build/device_include && cp "$src" build/device_include/ && echo "pack: build/device_include/nanoflann.hpp; carry build/device_include"
  # kornia for the step benchmark's kornia variant, as wheels for the GPU image's Python 3.12 (no network there)
  "${PACK_PY:-python3}" -m pip download -q kornia==0.9.0 kornia_rs==0.2.0 --only-binary=:all: --python-version 3.12 \
    --platform manylinux_2_17_x86_64 --no-deps -d build/device_include/wheels \
    && echo "pack: kornia wheels in build/device_include/wheels" || echo "pack: no kornia wheels (the benchmark skips that variant)"
}

steps() {   # steps STEP...: the call, printed as it goes
  local s status=0
  for s in "$@"; do
    declare -F "step_${s//-/_}" > /dev/null || { echo "unknown step '$s'; the steps: bash scripts/gpu.sh list"; return 2; }
  done
  echo "scripts/gpu.sh $* (budget ${BUDGET} s${DRY:+, dry run})"
  for s in "$@"; do
    echo "== $s (at ${SECONDS} s)"
    "step_${s//-/_}" || { status=1; echo "== $s FAILED"; }
  done
  echo "== done in ${SECONDS} s, $([ $status -eq 0 ] && echo 'every step passed' || echo 'a step FAILED')"
  return $status
}

finish() {   # the files that come back: kept results, summary.txt, gpu-logs.tgz
  local f name topic n=0 big
  if [ -f "$RES/.keep" ]; then
    while IFS=$'\t' read -r f name topic; do
      if [ "$n" -lt "$GPU_KEEP" ] && [ ! -e "$OUT/$name" ]; then
        cp "$f" "$OUT/$name"; n=$((n + 1)); echo "kept $OUT/$name (-> benchmarks/results/$topic/$name)"
      else
        echo "in gpu-logs.tgz only: $f (-> benchmarks/results/$topic/$name)"
      fi
    done < "$RES/.keep" | tee -a "$RES/summary.txt"
  fi
  cp "$RES/summary.txt" "$OUT/summary.txt"
  local ex=(--exclude='*.pt' --exclude=tb --exclude='*.png' --exclude=.keep --exclude=inductor-cache --exclude=sweep-runs.tgz)
  local top; top=$(dirname "$RES")
  tar czf "$OUT/gpu-logs.tgz" "${ex[@]}" -C "$top" "$(basename "$RES")"
  if [ "$(stat -c %s "$OUT/gpu-logs.tgz")" -gt $((15 * 1024 * 1024)) ]; then   # 16 MiB a file comes back
    big=$(mktemp); find "$RES" -type f -size +1M | sed "s|^$top/||" > "$big"
    tar czf "$OUT/gpu-logs.tgz" "${ex[@]}" --exclude-from="$big" -C "$top" "$(basename "$RES")"
    echo "gpu-logs.tgz: files over 1 MiB left out: $(tr '\n' ' ' < "$big")" | tee -a "$OUT/summary.txt"
  fi
}

if [[ "${BASH_SOURCE[0]}" == "$0" ]]; then
  # shellcheck disable=SC2086  # GPU_STEPS: a list of steps
  [ $# -gt 0 ] || set -- ${GPU_STEPS:-}
  case "${1:-}" in
    "" | -h | --help | help) sed -n '2,/^set -uo/p' "$0" | sed '$d; s/^# \{0,1\}//'; echo "Steps:"; list_steps; exit 2 ;;
    list) list_steps; exit 0 ;;
    pack) pack; exit $? ;;
  esac
  case "$RES" in "" | / | . | .. | "$PWD") echo "GPU_RES=$RES: not a folder this script may empty" >&2; exit 2 ;; esac
  rm -rf "$RES"; mkdir -p "$RES" "$OUT"
  steps "$@" 2>&1 | tee "$RES/summary.txt"
  rc=${PIPESTATUS[0]}
  finish
  exit "$rc"
fi
