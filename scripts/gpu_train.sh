#!/usr/bin/env bash
# Second GPU call (after scripts/gpu_validate.sh built the extension on the same machine):
#   1. the training step at paper scale with bf16 AMP (fp32 is in gpu_validate.sh);
#   2. the main job's schedule check (train.experiments.tune) on GPU;
#   3. the ablation table (train.experiments.ablations) on a generated synthetic dataset.
# The GPU image has its own torch; nothing is installed. Results: one tarball under $OUT.
set -uo pipefail
. scripts/gpu_lib.sh
gpu_begin build/gpu_train
export TORCHINDUCTOR_CACHE_DIR="$(mktemp -d)"
{
  nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
  git log --oneline -1
  if [ -n "${AMP_BENCH:-}" ]; then
    step 120 $RES/train-amp.log $PY -m train.experiments.benchmark --height 384 --width 640 --batches ${TRAIN_BATCHES:-1,4,8} \
        --steps 5 --warmup 2 --amp --out $RES/train-amp
    tail -n 6 $RES/train-amp.log
  fi
  if [ -n "${TUNE:-base,chp,chp_x3,chp_x10,chp_x3_spatial_x3,ch_x10}" ]; then
    step ${TUNE_TIMEOUT:-200} $RES/tune.log $PY -m train.experiments.tune --out $RES/tune --data build/data_main --max-minutes 0.5 \
        --variants ${TUNE:-base,chp,chp_x3,chp_x10,chp_x3_spatial_x3,ch_x10}
    tail -n 9 $RES/tune.log
  fi
  # 14 rows: 128x224, 5 sequences x 60 frames (4 train, 1 eval), 300 steps x batch 2; each row's training is
  # capped at its share of the time left (--budget-minutes), keeping 60 s for the dataset and the table;
  # ABL_JOBS processes share the GPU (at 128x224, batch 2, one leaves it mostly idle).
  abl_budget=$(( (BUDGET - SECONDS - 60) / 6 ))   # tenths of a minute
  step ${ABL_TIMEOUT:-400} $RES/ablations.log $PY -m train.experiments.ablations --out $RES/ablations --data build/data_ablation \
      --height 128 --width 224 --sequences 5 --frames 60 --steps 300 --batch-size 2 \
      --budget-minutes "$((abl_budget / 10)).$((abl_budget % 10))" --set data.num_workers=${ABL_WORKERS:-4} --jobs ${ABL_JOBS:-3} ${ABL_SET:-}
  cat $RES/ablations/ablations.md 2>/dev/null | head -n 24
} 2>&1 | tee "$RES/summary.txt"
cp "$RES/summary.txt" "$OUT/train-summary.txt"   # names of their own: may follow gpu_validate.sh in one call
tar czf "$OUT/train-results.tgz" --exclude="*.pt" -C build gpu_train
