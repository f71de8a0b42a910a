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
# Variants are the script's arguments. By default, in order of what they can decide
# (session 8, H100: XLA loop plan 35.5 ms; Pallas with key splits 6,11 and the rotation by
# strided loads 34.7): the XLA loop; the Pallas loop with splits, its rotation now a pair-swap
# MMA on contiguous loads (strided loads doubled the self-attention kernel); cross-attention
# unsplit (its 11 splits cost 2 merge kernels a layer); no command buffers (are ~4 ms a call
# CUDA-graph updates for new buffer addresses?); the same program traced with graphs on
# (`command_buffer_updates` per call); cuDNN with the dense mask in the prefill; cuBLAS
# GEMMs. Contexts are full length (the Pallas cross-attention's worst case).
if (( $# == 0 )); then
  B="serve=1 instruction=1 loop_impl=xla"
  P="serve=1 instruction=1 loop_impl=pallas splits=6,11"
  set -- "$B" "$P" "serve=1 instruction=1 loop_impl=pallas splits=6,1" \
    "$P xla_gpu_enable_command_buffer=" "$P xla_enable_command_buffers_during_profiling=true" \
    "$B kernel=dense" "$B xla_gpu_enable_triton_gemm=false"
fi
# The loop's two attention shapes alone, kernel settings vs XLA (~1.5 min; DECODE=0 skips).
(( ${DECODE:-1} )) && step 100 python -m experiments.bench_decode_attention --calls 10 \
  --warps 4 --out "$OUT/decode.jsonl"
step $(( deadline - $(date +%s) - ${DISPATCH:-1} * 90 - 5 )) python -m experiments.bench_infer \
  --calls ${CALLS:-50} --trace /tmp/trace --out "$OUT/infer.jsonl" --variants "$@"
# Host cost per call with the serving layout's 1,357 weight buffers (tiny widths): a no-op
# over them costs 0.91 ms as a list on the H100 (session 8; 3.6 ms as an nnx.State).
# DISPATCH=0 skips it (a short call).
(( ${DISPATCH:-1} )) && step 85 python -m experiments.bench_dispatch --out "$OUT/dispatch.jsonl"
