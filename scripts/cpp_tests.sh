#!/usr/bin/env bash
# Configures, builds and runs the C++ tests (CMakeLists.txt, tests/cpp) in
# build/cmake. Needs the venv of scripts/setup.sh.
#   ARTICU_WITH_CUDA=0/1 (or OFF/ON)  build the CUDA kernels or not (default: when nvcc is found)
#   ARTICU_PYTHON                     the Python whose torch to use (default .venv/bin/python)
#   BUILD_DIR                         build directory (default build/cmake)
set -euo pipefail
cd "$(dirname "$0")/.."

build_dir=${BUILD_DIR:-build/cmake}
args=(-S . -B "$build_dir" -DARTICU_BUILD_TESTS=ON)
if command -v ninja >/dev/null 2>&1 && [[ ! -f $build_dir/CMakeCache.txt || -f $build_dir/build.ninja ]]; then
  args+=(-G Ninja)  # a generator cannot change in an existing build dir
fi
case "${ARTICU_WITH_CUDA:-}" in
  "") ;;
  1 | ON | on | TRUE | true) args+=(-DARTICU_WITH_CUDA=ON) ;;
  0 | OFF | off | FALSE | false) args+=(-DARTICU_WITH_CUDA=OFF) ;;
  *) echo "cpp_tests.sh: ARTICU_WITH_CUDA must be 0/1 or OFF/ON, got '$ARTICU_WITH_CUDA'" >&2; exit 2 ;;
esac
if [[ -n ${ARTICU_PYTHON:-} ]]; then args+=("-DARTICU_PYTHON=$ARTICU_PYTHON"); fi
# nvcc is often only at CUDA_HOME; CMake looks on PATH.
if ! command -v nvcc >/dev/null 2>&1; then
  for d in "${CUDA_HOME:-}" /usr/local/cuda; do
    if [[ -n $d && -x $d/bin/nvcc ]]; then export PATH="$d/bin:$PATH"; break; fi
  done
fi

# CMake adds ccache as a launcher itself: find the real compilers, not the
# /usr/lib/ccache masquerade that scripts/setup.sh puts first on PATH.
PATH=$(tr ':' '\n' <<<"$PATH" | { grep -vx '/usr/lib/ccache' || true; } | paste -sd: -)
# As scripts/setup.sh: paths relative to the repo, so clones elsewhere hit the cache.
export CCACHE_BASEDIR=${CCACHE_BASEDIR:-$PWD} CCACHE_NOHASHDIR=${CCACHE_NOHASHDIR:-1}
export CCACHE_SLOPPINESS=${CCACHE_SLOPPINESS:-include_file_mtime,include_file_ctime,time_macros}

cmake "${args[@]}"
cmake --build "$build_dir" -j "${JOBS:-2}"
cd "$build_dir"
ctest --output-on-failure -j "${JOBS:-2}"
