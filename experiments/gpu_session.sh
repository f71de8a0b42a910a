#!/usr/bin/env bash
# One device call's worth of GPU benchmarks, most important first; each step starts only if
# its time budget still fits inside the call. Results: $OUT/*.jsonl, logs: $OUT/session.log.
#   bash experiments/gpu_session.sh            (on the device, with wheels/ carried)
set -u
export PYTHONPATH=.:$(ls wheels/*.whl | tr '\n' ':') PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
deadline=$(( $(date +%s) + ${BUDGET_S:-580} ))
step() {  # step SECONDS command...
  local need=$1; shift
  local left=$(( deadline - $(date +%s) ))
  if (( left < need )); then echo "SKIP (${left}s left < ${need}s): $*"; return; fi
  echo "=== $*"; timeout "$need" "$@" 2>&1 | grep -v "^WARNING: All log messages" | tail -n 12
}
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv,noheader
# Inference: the unrolled layer scan (unmeasured so far) against the rolled baseline.
step 200 python -m experiments.bench_infer --calls 50 --unroll 30 --out "$OUT/infer.jsonl"
step 150 python -m experiments.bench_infer --calls 50 --out "$OUT/infer.jsonl"
# Train: the best measured setting first (2026-12-13 H200: 54.6% MFU), then its neighbours.
for args in "--batch 16" "--batch 24" "--layers 16 --batch 16"; do
  step 160 python -m experiments.bench_train --layers 8 --remat dots_no_batch $args \
      --steps 6 --out "$OUT/train.jsonl"
done
step 150 python -m experiments.check_kernels --layers 2 --out "$OUT/kernels.jsonl"
