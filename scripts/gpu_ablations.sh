#!/usr/bin/env bash
# One short GPU call: build, the autograd floor, then the ablation table at the main job's
# schedule (64x112, 150 steps, the CPU table's settings; fp32 so the numbers compare with the
# CPU table), ABL_JOBS rows at a time, each capped at its share of BUDGET (seconds, whole call).
set -uo pipefail
. scripts/gpu_lib.sh
gpu_begin build/gpu_abl
{
  nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
  git log --oneline -1
  step 150 $RES/build.log $PY setup.py build_ext --inplace
  step 30 $RES/autograd-floor.md $PY -m benchmarks.autograd_floor --device cuda
  cat $RES/autograd-floor.md
  abl_budget=$(( (BUDGET - SECONDS - 25) / 6 ))   # tenths of a minute; 25 s for the dataset and the table
  step 600 $RES/ablations.log $PY -m train.experiments.ablations --out $RES/ablations --data build/data_main \
      --height 64 --width 112 --sequences 3 --frames 36 --steps 150 --batch-size 1 --max-minutes 4 \
      --budget-minutes "$((abl_budget / 10)).$((abl_budget % 10))" --jobs ${ABL_JOBS:-4} \
      --set objective.ch_normals=prior --set objective.w_ch=0.03 --set train.lr=3e-4 --set model.pose_scale=0.5 \
      --set train.amp=false --set data.num_workers=${ABL_WORKERS:-2}
  cat $RES/ablations/ablations.md 2>/dev/null | head -n 24
} 2>&1 | tee "$RES/summary.txt"
cp "$RES/summary.txt" "$OUT/abl-summary.txt"
tar czf "$OUT/abl-results.tgz" --exclude="*.pt" --exclude="*.png" -C build gpu_abl
