#!/usr/bin/env bash
# Sets up (scripts/setup.sh) and runs the main job: generates the default synthetic dataset if
# missing, trains the full ArticuSurDepth objective and the within-vehicle-only baseline on a
# short CPU schedule, evaluates both and the untrained network, prints the table and writes
# runs/main/results.md and PNG visualisations (runs/main/*/eval/vis). Extra arguments go to
# `python -m train.main` (e.g. --steps 300, --threads 1, --set train.lr=1e-4).
# The op benchmarks that this script used to run: "$VENV_PY" -m benchmarks.run --device cpu.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
. scripts/setup.sh
"$VENV_PY" -m train.main "$@"
