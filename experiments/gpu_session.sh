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
step 100 python -m experiments.check_kernels --layers 2 --out "$OUT/kernels.jsonl"
step 170 python -m experiments.bench_infer --calls 50 --out "$OUT/infer.jsonl"
for args in "--kernel groups --impl cudnn" "--kernel dense --impl cudnn" \
            "--kernel groups --impl xla" "--kernel groups --impl cudnn --remat dots_no_batch" \
            "--kernel groups --impl cudnn --batch 16"; do
  step 90 python -m experiments.bench_train --layers 8 --batch 8 $args --out "$OUT/train.jsonl"
done
step 120 python -m experiments.bench_train --layers 16 --batch 8 --out "$OUT/train.jsonl"
