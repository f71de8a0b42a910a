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
# The card's XLA target description, for deviceless kernel counts (experiments/targets/).
python -c "import jax; from jax._src.lib import xla_client as xc
print(xc.get_topology_for_devices(jax.devices()).target_config)" > "$OUT/target_config.txtpb" 2>/dev/null
# Variants are the script's arguments. By default, in order of what they can decide:
# the serving layout (in-place K/V slots, joint q/k-norm reduction, one-call plan); the action
# loop's attention as one Pallas kernel each, no K/V slots (522 kernels a step, not 732); with CUDA
# graphs over the while loop (the loop is launch-bound: 763 kernels a step, 1.6 us idle after
# each); with XLA attention in the prefill too (236 cuDNN/cuBLAS custom calls left 6.7 ms
# idle in a 16 ms prefill); with cuBLAS instead of Triton split-K GEMMs; the rolled
# baseline; no command buffers at all.
if (( $# == 0 )); then
  B="serve=1 instruction=1 loop_impl=xla"
  CB="xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
  CB1="$CB xla_gpu_graph_min_graph_size=1"
  P="serve=1 instruction=1 loop_impl=pallas"
  set -- "$B" "$P" "$P $CB1" "$B $CB1" "$P $CB1 impl=xla kernel=dense" \
    "$P xla_gpu_enable_triton_gemm=false" "" "$P xla_gpu_enable_command_buffer="
fi
step $(( deadline - $(date +%s) - ${DISPATCH:-1} * 90 - 5 )) python -m experiments.bench_infer \
  --calls ${CALLS:-50} --trace /tmp/trace --out "$OUT/infer.jsonl" --variants "$@"
# Host cost per call with the serving layout's 1,357 weight buffers (tiny widths): on this
# CPU a no-op over them costs 0.27 ms; here it tells whether dispatch is the fixed ~6 ms.
# DISPATCH=0 skips it (a short call).
(( ${DISPATCH:-1} )) && step 85 python -m experiments.bench_dispatch --out "$OUT/dispatch.jsonl"
