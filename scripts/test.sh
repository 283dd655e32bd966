#!/usr/bin/env bash
# Sets up (scripts/setup.sh) and runs every test: pytest, then the C++ GoogleTest suite via ctest.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
. scripts/setup.sh
status=0
"$VENV_PY" -m pytest -q "$@" || status=$?
bash scripts/cpp_tests.sh || status=$?
exit $status
