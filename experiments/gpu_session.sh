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
# The serving layout (per-layer weights, fused projections) against the rolled baseline,
# most informative first: with the cached instruction, with XLA attention in the action
# loop, without the instruction cache, without fusion, and the straight-line Euler loop
# (slow compile) last.
step $(( ${BUDGET_S:-570} - 10 )) python -m experiments.bench_infer --calls 50 --trace /tmp/trace --out "$OUT/infer.jsonl" \
  --variants "" "serve=1 instruction=1" "serve=1 instruction=1 loop_impl=xla" "serve=1" \
  "serve=1 fuse=0 instruction=1" "serve=1 instruction=1 flow_unroll=1"
