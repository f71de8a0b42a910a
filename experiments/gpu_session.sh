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
# Variants are the script's arguments. By default, in order of what they can decide: the
# serving layout with XLA attention in the loop (session 7, H100: plan 36.6 ms); the Pallas
# decode kernel, now with the rope on chip (492 kernels a step, XLA's loop 732); the same
# with key splits (24 self / 8 cross heads leave most SMs idle: 144 / 88 programs, and 72 /
# 32 with 128-key tiles); the Pallas loop without command buffers (if its fresh-cache cost,
# +3.1 ms, is command-buffer updates for the cache addresses, it goes); cuDNN with the dense
# mask in the prefill (one attention call, none of the per-group slices and transposes);
# cuBLAS instead of Triton split-K GEMMs; the rolled baseline.
if (( $# == 0 )); then
  B="serve=1 instruction=1 loop_impl=xla"
  P="serve=1 instruction=1 loop_impl=pallas"
  set -- "$B" "$P" "$P splits=6,11" "$P splits=3,4 max_block=128" \
    "$P xla_gpu_enable_command_buffer=" "$B kernel=dense" "$B xla_gpu_enable_triton_gemm=false" ""
fi
# The loop's two attention shapes alone, kernel settings vs XLA (~1-2 min; DECODE=0 skips):
# in the served loop the Pallas kernel's calls took 13.1 and 3.6 us and the trace cannot say
# which is self- and which cross-attention.
(( ${DECODE:-1} )) && step 120 python -m experiments.bench_decode_attention --calls 10 \
  --out "$OUT/decode.jsonl"
step $(( deadline - $(date +%s) - ${DISPATCH:-1} * 90 - 5 )) python -m experiments.bench_infer \
  --calls ${CALLS:-50} --trace /tmp/trace --out "$OUT/infer.jsonl" --variants "$@"
# Host cost per call with the serving layout's 1,357 weight buffers (tiny widths): on this
# CPU a no-op over them costs 0.27 ms; here it tells whether dispatch is the fixed ~6 ms.
# DISPATCH=0 skips it (a short call).
(( ${DISPATCH:-1} )) && step 85 python -m experiments.bench_dispatch --out "$OUT/dispatch.jsonl"
