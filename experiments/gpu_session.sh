#!/usr/bin/env bash
# One device call's worth of GPU benchmarks, most important first; each step starts only if
# its time budget still fits inside the call. Results: $OUT/*.jsonl, logs: $OUT/session.log.
#   bash experiments/gpu_session.sh [VARIANT ...]   (on the device, with wheels/ carried)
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
# Variants are the script's arguments; by default the serving layout against the rolled
# baseline (see RESULTS.md for what each row showed).
if (( $# == 0 )); then
  set -- "" "serve=1 instruction=1" "serve=1 instruction=1 loop_impl=xla" "serve=1" \
    "serve=1 fuse=0 instruction=1" "serve=1 instruction=1 flow_unroll=1"
fi
step $(( ${BUDGET_S:-570} - 10 )) python -m experiments.bench_infer --calls 50 --trace /tmp/trace \
  --out "$OUT/infer.jsonl" --variants "$@"
