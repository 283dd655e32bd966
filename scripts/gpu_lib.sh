# Shared by the GPU-call scripts: one device call may run at most 600 s, and the results
# tarball must be written before that, so every step gets min(its own limit, time left).
BUDGET="${BUDGET:-560}"
step() {   # step MAX_SECONDS LOG COMMAND...: runs COMMAND > LOG within the budget, prints seconds and exit status
  local max=$1 log=$2; shift 2
  local left=$((BUDGET - SECONDS))
  if [ "$left" -lt 20 ]; then echo "   skipped (budget): $*"; return 0; fi
  [ "$max" -gt "$left" ] && max=$left
  local s=$SECONDS
  timeout "$max" "$@" > "$log" 2>&1
  echo "   [$((SECONDS - s)) s, exit $?] $(basename "$log")"
}
# The common start of a GPU-call script: where results go ($RES, emptied; $OUT comes back),
# the interpreter and the build/run environment (nanoflann from the carried include folder).
gpu_begin() {   # gpu_begin RESULTS_DIR
  OUT="${OUT:-build/gpu}" RES="$1" PY="${PY:-python3}"
  rm -rf "$RES"; mkdir -p "$RES" "$OUT"
  export PYTHONUNBUFFERED=1 MAX_JOBS="$(nproc)" CPATH="$PWD/build/device_include${CPATH:+:$CPATH}"
}
