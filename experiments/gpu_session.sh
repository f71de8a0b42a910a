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
# Variants are the script's arguments. By default, what session 5 could not run: the serving
# layout (now with in-place K/V slots and the one-call plan) with XLA's default command
# buffers, with CUDA graphs over the while loop too, with none, then the rolled baseline.
if (( $# == 0 )); then
  B="serve=1 instruction=1 loop_impl=xla"
  CB="xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
  set -- "$B" "$B $CB xla_gpu_graph_min_graph_size=1" "$B xla_gpu_enable_command_buffer=" "" \
    "$B $CB" "$B flow_unroll=1 $CB xla_gpu_graph_min_graph_size=1"
fi
step $(( ${BUDGET_S:-570} - 10 )) python -m experiments.bench_infer --calls 50 --trace /tmp/trace \
  --out "$OUT/infer.jsonl" --variants "$@"
