"""Full-size cached inference latency at batch 1 in bf16: prefill, action steps, total.

    python -m experiments.bench_infer --steps 10 --calls 60

Parameters are cast to bf16 (inference reads them once per call). Reports p50/p99 over
`--calls` timed calls after warm-up, each blocked on, next to its floors: weight bytes over
the measured copy bandwidth and FLOPs over the measured matmul rate.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import jax
import jax.numpy as jnp
import tyro
from flax import nnx

from experiments import benchlog, flops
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
  unroll: int = 1  # layer-scan unroll of prefill and action step (30: fully unrolled)


def pct(xs, q):
  return round(1e3 * float(np.percentile(xs, q)), 2)


def main(a: Args) -> dict:
  cfg = configs.get(a.preset, attention_kernel=a.kernel, attention_impl=a.impl, remat="none",
                    inference_unroll=a.unroll)
  graphdef, params = nnx.split(nnx.jit(lambda: WorldActionModel(cfg, rngs=nnx.Rngs(0)))())
  params = jax.tree.map(lambda p: p.astype(jnp.bfloat16), params)
  obs = jax.tree.map(jnp.asarray, observation(example_batch(cfg, 1, seed=0)))
  pre = jax.jit(lambda p, o: inference.prefill_fn(graphdef, p, o))
  samp = jax.jit(lambda p, c, r: inference.sample_fn(graphdef, p, c, r, None, 0, num_steps=a.steps))
  one = jax.jit(lambda p, c, r: inference.sample_fn(graphdef, p, c, r, None, 0, num_steps=1))
  t0 = time.perf_counter(); pre_c = pre.lower(params, obs).compile(); c_pre = time.perf_counter() - t0
  cache = pre_c(params, obs)
  t0 = time.perf_counter(); samp_c = samp.lower(params, cache, jax.random.key(0)).compile()
  c_samp = time.perf_counter() - t0
  one_c = one.lower(params, cache, jax.random.key(0)).compile()
  obs2 = jax.tree.map(lambda x: x, observation(jax.tree.map(jnp.asarray, example_batch(cfg, 1, seed=1))))
  t_pre, t_samp, t_one, t_tot = [], [], [], []
  for i in range(a.calls + 5):
    o = obs if i % 2 else obs2
    t0 = time.perf_counter(); c = pre_c(params, o); jax.block_until_ready(c); t1 = time.perf_counter()
    x = samp_c(params, c, jax.random.key(i)); jax.block_until_ready(x); t2 = time.perf_counter()
    y = one_c(params, c, jax.random.key(i)); jax.block_until_ready(y); t3 = time.perf_counter()
    if i >= 5:
      t_pre.append(t1 - t0); t_samp.append(t2 - t1); t_one.append(t3 - t2); t_tot.append(t2 - t0)
  counts = count_params(cfg)
  nbytes = {k: 2 * counts[k] for k in ("video_expert", "action_expert")}  # bf16 weights
  pf, sf = flops.prefill_flops(cfg), flops.action_step_flops(cfg)
  floor_pre = max(nbytes["video_expert"] / a.bandwidth, pf / a.peak)
  floor_step = max(nbytes["action_expert"] / a.bandwidth, sf / a.peak)
  res = {"kernel": a.kernel, "impl": a.impl, "flow_steps": a.steps, "unroll": a.unroll,
         "prefill_ms_p50": pct(t_pre, 50), "prefill_ms_p99": pct(t_pre, 99),
         "loop_ms_p50": pct(t_samp, 50), "loop_ms_p99": pct(t_samp, 99),
         "one_step_call_ms_p50": pct(t_one, 50),
         "per_step_ms": round((pct(t_samp, 50) - pct(t_one, 50)) / max(a.steps - 1, 1), 3),
         "total_ms_p50": pct(t_tot, 50), "total_ms_p99": pct(t_tot, 99),
         "floor_prefill_ms": round(1e3 * floor_pre, 2), "floor_step_ms": round(1e3 * floor_step, 3),
         "floor_total_ms": round(1e3 * (floor_pre + a.steps * floor_step), 2),
         "compile_prefill_s": round(c_pre, 1), "compile_loop_s": round(c_samp, 1)}
  return benchlog.emit(res, a.out)


if __name__ == "__main__":
  main(tyro.cli(Args))
