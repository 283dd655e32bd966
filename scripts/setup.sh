#!/usr/bin/env bash
# Sets up a fresh machine unattended and finishes in seconds on a warm one:
# Debian build packages, the .venv with requirements.txt, the compiled extension.
# Source it (". scripts/setup.sh") to get the environment (VENV_PY, ccache vars).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

# --- Debian packages the build needs ------------------------------------------
need=()
# libeigen3-dev, libnanoflann-dev: ICP. libusb-1.0-0: needed by open3d's wheel (the ICP test oracle).
# libopencv-dev: the C++ example (examples/cpp: libtorch + OpenCV), built by tests/test_export.py.
for pkg in cmake ninja-build ccache libgtest-dev libgmock-dev libeigen3-dev libnanoflann-dev libusb-1.0-0 libopencv-dev; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${need[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi

# --- Python venv ----------------------------------------------------------------
PY="$(command -v python3.11 || command -v python3)"
VENV="$ROOT/.venv"
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
VENV_PY="$VENV/bin/python"
stamp="$VENV/.articu-requirements"
if ! cmp -s requirements.txt "$stamp"; then
  echo "setup: installing requirements.txt into .venv"
  # The venv takes about 7 GB (torch's CUDA libraries); pip's wheel cache would double that.
  free_kb=$(df -Pk "$ROOT" | awk 'NR==2 {print $4}')
  if [ "${free_kb:-0}" -lt $((9 * 1024 * 1024)) ]; then
    echo "setup: warning: $((free_kb / 1024)) MB free under $ROOT; the venv needs about 7 GB" >&2
  fi
  "$VENV_PY" -m pip install -q --no-cache-dir --upgrade pip
  if ! "$VENV_PY" -m pip install -q --no-cache-dir -r requirements.txt; then
    echo "setup: BLOCKED: could not install the pinned torch/requirements from PyPI (see the error above)." >&2
    exit 1
  fi
  cp requirements.txt "$stamp"
fi
# `import articu_ops` from anywhere inside the venv.
site="$("$VENV_PY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
echo "$ROOT" > "$site/articu_ops_repo.pth"

# --- build the extension (ninja is incremental; ccache makes clean clones fast) --
export CCACHE_BASEDIR="$ROOT" CCACHE_NOHASHDIR=1 CCACHE_SLOPPINESS=include_file_mtime,include_file_ctime,time_macros
export PATH="/usr/lib/ccache:$VENV/bin:$PATH"
export MAX_JOBS="${MAX_JOBS:-$(nproc)}"
export TORCH_CUDA_ARCH_LIST="${TORCH_CUDA_ARCH_LIST:-9.0}"
NVCC="${CUDA_HOME:-/usr/local/cuda}/bin/nvcc"
if [ -x "$NVCC" ] && command -v ccache >/dev/null; then export PYTORCH_NVCC="ccache $NVCC"; fi
log="$ROOT/build/setup-build.log"
mkdir -p "$ROOT/build"
start=$(date +%s)
if ! "$VENV_PY" setup.py build_ext --inplace >"$log" 2>&1; then
  tail -n 60 "$log" >&2
  echo "setup: building the extension failed (full log: $log)" >&2
  exit 1
fi
grep -m1 "articu_ops: CUDA" "$log" || true
echo "setup: extension built in $(( $(date +%s) - start ))s"
"$VENV_PY" -c "import articu_ops; print('setup: articu_ops ready', articu_ops.build_info())"
export VENV_PY
