"""Full-size cached inference latency at batch 1 in bf16: prefill, action steps, total.

    python -m experiments.bench_infer --steps 10 --calls 60
    python -m experiments.bench_infer --variants "" "unroll=30 flow_unroll=1" \
        "unroll=30 flow_unroll=1 xla_gpu_graph_min_graph_size=1" --trace /tmp/trace

Parameters are built once and cast to bf16 (inference reads them once per call); each
variant (space-separated `key=value`: `unroll`, `flow_unroll`, or an `xla_*` compiler
option for that compile alone) is compiled and timed against the same weights. Reports
p50/p99 over `--calls` timed calls after warm-up, each blocked on, next to its floors: weight
bytes over the measured copy bandwidth and FLOPs over the measured matmul rate. `--trace`
profiles each variant and adds device busy time and the top kernels to its row.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time

import numpy as np
import jax
import jax.numpy as jnp
import tyro
from flax import nnx

from experiments import benchlog, flops, trace_summary
from wam_jax import configs, inference
from wam_jax.batch import example_batch, observation
from wam_jax.model import WorldActionModel
from wam_jax.params import count_params


@dataclasses.dataclass(frozen=True)
class Args:
  steps: int = 10
  calls: int = 60
  kernel: str = "groups"
  impl: str | None = "cudnn"
  bandwidth: float = 2.8e12
  peak: float = 790e12
  out: str | None = None
  preset: str = "wam-5b"  # "tiny" for a CPU smoke run
  variants: tuple[str, ...] = ("",)  # e.g. "unroll=30 flow_unroll=1 xla_gpu_graph_min_graph_size=1"
  trace: str | None = None  # profile every variant into this folder


def pct(xs, q):
  return round(1e3 * float(np.percentile(xs, q)), 2)


def parse_variant(text: str) -> tuple[dict, dict]:
  """"unroll=30 flow_unroll=1 xla_flag=v" -> (config overrides, compiler options)."""
  overrides, options = {}, {}
  for item in text.split():
    key, _, value = item.partition("=")
    if key.startswith("xla_"):
      options[key] = {"true": True, "false": False}.get(value.lower(), value)
    elif key == "unroll":
      overrides["inference_unroll"] = int(value)
    elif key == "flow_unroll":
      overrides["flow_unroll"] = bool(int(value))
    else:
      raise ValueError(f"unknown variant key {key!r} in {text!r} (unroll, flow_unroll, xla_*)")
  return overrides, options


def time_variant(a: Args, cfg, params, obs_pair, variant: str, trace_dir: str | None) -> dict:
  overrides, options = parse_variant(variant)
  vcfg = dataclasses.replace(cfg, **overrides)
  graphdef = nnx.split(nnx.eval_shape(lambda: WorldActionModel(vcfg, rngs=nnx.Rngs(0))))[0]
  pre = jax.jit(lambda p, o: inference.prefill_fn(graphdef, p, o))
  samp = jax.jit(lambda p, c, r: inference.sample_fn(graphdef, p, c, r, None, 0, num_steps=a.steps))
  one = jax.jit(lambda p, c, r: inference.sample_fn(graphdef, p, c, r, None, 0, num_steps=1))
  obs, obs2 = obs_pair
  t0 = time.perf_counter(); pre_c = pre.lower(params, obs).compile(options or None)
  c_pre = time.perf_counter() - t0
  cache = pre_c(params, obs)
  t0 = time.perf_counter(); samp_c = samp.lower(params, cache, jax.random.key(0)).compile(options or None)
  c_samp = time.perf_counter() - t0
  one_c = one.lower(params, cache, jax.random.key(0)).compile(options or None)

  def call(i):
    t0 = time.perf_counter(); c = pre_c(params, obs if i % 2 else obs2); jax.block_until_ready(c)
    t1 = time.perf_counter(); x = samp_c(params, c, jax.random.key(i)); jax.block_until_ready(x)
    t2 = time.perf_counter(); y = one_c(params, c, jax.random.key(i)); jax.block_until_ready(y)
    return t1 - t0, t2 - t1, time.perf_counter() - t2

  times = np.array([call(i) for i in range(a.calls + 5)][5:])
  t_pre, t_samp, t_one = times.T
  counts = count_params(vcfg)
  nbytes = {k: 2 * counts[k] for k in ("video_expert", "action_expert")}  # bf16 weights
  pf, sf = flops.prefill_flops(vcfg), flops.action_step_flops(vcfg)
  floor_pre = max(nbytes["video_expert"] / a.bandwidth, pf / a.peak)
  floor_step = max(nbytes["action_expert"] / a.bandwidth, sf / a.peak)
  res = {"kernel": a.kernel, "impl": a.impl, "flow_steps": a.steps, "variant": variant,
         "prefill_ms_p50": pct(t_pre, 50), "prefill_ms_p99": pct(t_pre, 99),
         "loop_ms_p50": pct(t_samp, 50), "loop_ms_p99": pct(t_samp, 99),
         "one_step_call_ms_p50": pct(t_one, 50),
         "per_step_ms": round((pct(t_samp, 50) - pct(t_one, 50)) / max(a.steps - 1, 1), 3),
         "total_ms_p50": pct(t_pre + t_samp, 50), "total_ms_p99": pct(t_pre + t_samp, 99),
         "floor_prefill_ms": round(1e3 * floor_pre, 2), "floor_step_ms": round(1e3 * floor_step, 3),
         "floor_total_ms": round(1e3 * (floor_pre + a.steps * floor_step), 2),
         "compile_prefill_s": round(c_pre, 1), "compile_loop_s": round(c_samp, 1),
         "hlo_prefill": trace_summary.hlo_stats(pre_c), "hlo_loop": trace_summary.hlo_stats(samp_c)}
  if trace_dir:
    os.makedirs(trace_dir, exist_ok=True)
    for name, fn in (("prefill", lambda: pre_c(params, obs)),
                     ("loop", lambda: samp_c(params, cache, jax.random.key(1)))):
      d = tempfile.mkdtemp(dir=trace_dir, prefix=name + "-")
      with jax.profiler.trace(d, create_perfetto_trace=True):
        for _ in range(3):
          jax.block_until_ready(fn())
      res[f"trace_{name}"] = trace_summary.summarize(trace_summary.find_trace(d), calls=3)
  return res


def main(a: Args) -> list[dict]:
  cfg = configs.get(a.preset, attention_kernel=a.kernel, attention_impl=a.impl, remat="none")
  params = nnx.split(nnx.jit(lambda: WorldActionModel(cfg, rngs=nnx.Rngs(0)))())[1]
  params = jax.tree.map(lambda p: p.astype(jnp.bfloat16), params)
  obs_pair = tuple(jax.tree.map(jnp.asarray, observation(example_batch(cfg, 1, seed=s)))
                   for s in (0, 1))
  rows = []
  for variant in a.variants:
    try:
      row = time_variant(a, cfg, params, obs_pair, variant, a.trace)
    except Exception as err:  # one bad flag must not lose the other variants' numbers
      if len(a.variants) == 1:
        raise
      row = {"variant": variant, "error": f"{type(err).__name__}: {str(err)[:300]}"}
    rows.append(benchlog.emit(row, a.out))
  return rows


if __name__ == "__main__":
  main(tyro.cli(Args))
