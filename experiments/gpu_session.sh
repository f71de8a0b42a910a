#!/usr/bin/env bash
# One device call's worth of GPU benchmarks, most important first; each step starts only if
# its time budget still fits inside the call. Results: $OUT/*.jsonl, logs: $OUT/session.log.
#   bash experiments/gpu_session.sh            (on the device, with wheels/ carried)
set -u
export PYTHONPATH=.:$(ls wheels/*.whl | tr '\n' ':') PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
deadline=$(( $(date +%s) + ${BUDGET_S:-570} ))
step() {  # step SECONDS command...
  local need=$1; shift
  local left=$(( deadline - $(date +%s) ))
  if (( left < need )); then echo "SKIP (${left}s left < ${need}s): $*"; return; fi
  echo "=== $*"; timeout "$need" "$@" 2>&1 | grep -v "^WARNING: All log messages" | tail -n 20
}
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv,noheader
# Inference (2026-12-13 H100 profile: rolled scans copy each layer's weights out of the stack,
# 7.5 ms of prefill and 14.7 ms of the loop; unrolled flow loop busy 2.3 ms/step at M=32):
# slice-free GEMMs on the rolled scans, then cuBLAS instead of Triton for the unrolled loop.
step 330 python -m experiments.bench_infer --calls 40 --trace /tmp/trace --out "$OUT/infer.jsonl" \
  --variants "xla_gpu_enable_dynamic_slice_fusion=true" \
             "unroll=30 xla_gpu_enable_dynamic_slice_fusion=true" \
             "unroll=30 flow_unroll=1 xla_gpu_enable_triton_gemm=false"
# Train on this card: the best measured setting (H200: B16 54.6% MFU) and a larger batch.
for b in 16 24; do
  step 130 python -m experiments.bench_train --layers 8 --remat dots_no_batch --batch $b \
    --steps 6 --out "$OUT/train.jsonl"
done
