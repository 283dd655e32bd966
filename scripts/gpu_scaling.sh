#!/usr/bin/env bash
# Issue 9's run, for a several-GPU kind: build, then train.experiments.scaling at 384x640 (full objective,
# batch 1 per GPU, 1/2/4/8 GPUs as the machine has them, NCCL, NVLink multicast off) and the
# loss agreement of the largest count with one GPU on the same global batch. One tarball in $OUT.
set -uo pipefail
. scripts/gpu_lib.sh
gpu_begin build/gpu_scaling
export NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1 NVSHMEM_DISABLE_NVLS=1
{
  nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
  step 150 $RES/build.log $PY setup.py build_ext --inplace
  step 500 $RES/scaling.log $PY -m train.experiments.scaling --out $RES/scaling --data build/data_scaling \
      --procs ${PROCS:-1,2,4,8} --height 384 --width 640 --steps ${STEPS:-30} --warmup 5 --batch-size ${BATCH:-1} \
      --set data.num_workers=${WORKERS:-4} ${SCALING_SET:-}
  cat $RES/scaling/scaling.md 2>/dev/null
} 2>&1 | tee "$RES/summary.txt"
cp "$RES/summary.txt" "$OUT/scaling-summary.txt"
tar czf "$OUT/scaling-results.tgz" --exclude="*.pt" --exclude="tb" -C build gpu_scaling
