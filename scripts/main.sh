#!/usr/bin/env bash
# Sets up (scripts/setup.sh) and runs the main job on its built-in default.
# Until the training driver exists: the CPU benchmark of every op against the
# eager and torch.compile references, printed as a table (files under build/benchmarks).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
. scripts/setup.sh
"$VENV_PY" -m benchmarks.run --device cpu --out build/benchmarks "$@"
