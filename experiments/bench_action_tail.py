"""The action layer's tail (cross o, adaLN 2, FFN, residuals) on cold weights: XLA's kernels
against one persistent Pallas kernel with grid barriers (`wam_jax.action_tail`).

    python -m experiments.bench_action_tail --out /tmp/tail.jsonl   # on the GPU

As `bench_loop_gemm` does, every layer has its own weights (30 x 18.9 MB, past the L2), the
layers run in a `fori_loop` whose trip count is a runtime argument, and `(t(R2) - t(R1)) /
(R2 - R1)` is one pass without the call's host time. Variants: "xla" (`action_tail.reference`
under jit: XLA's six kernels, as in the loop; the cross-attention output stands in as the
stream itself, read in place, so no GEMM is loop-invariant), "fused" (the persistent kernel), "phases"
(the same phases as five kernels: what the barriers buy over launches), each optionally
":programs=P,warps=W,bn=N,bk=K,stages=S"; and "barrier:n=N" (a kernel of N grid barriers and no
work: us a barrier, from the slope over N). Rows carry us a layer, the weights' TB/s, the
barrier timeouts (must be 0) and the max deviation from "xla" after one pass.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from experiments import benchlog
from experiments.bench_loop_gemm import pass_seconds
from wam_jax import action_tail, persistent

DEFAULT_VARIANTS = ("xla", "fused", "phases", "fused:warps=8", "fused:bk=64",
                    "barrier:n=4", "barrier:n=36")


@dataclasses.dataclass(frozen=True)
class Args:
  variants: tuple[str, ...] = DEFAULT_VARIANTS
  rows: int = 32
  width: int = 1024
  ffn: int = 4096
  layers: int = 30
  steps: tuple[int, int] = (2, 6)  # R1, R2 passes over the layers
  calls: int = 15
  bandwidth: float = 2.8e12  # B/s for the floor column (the H100's measured copy rate)
  interpret: bool = False  # "phases" interpreted (a CPU smoke run; times mean nothing)
  out: str | None = None


def parse(variant: str) -> tuple[str, dict]:
  impl, _, rest = variant.partition(":")
  if impl not in ("xla", "fused", "phases", "barrier"):
    raise ValueError(f"variant {variant!r}: unknown implementation {impl!r}")
  opts = {k: int(v) for k, v in (kv.split("=") for kv in rest.split(",") if kv)}
  allowed = ({"n", "programs"} if impl == "barrier"
             else {"programs", "warps", "bn", "bk", "stages"})
  if set(opts) - allowed or (opts and impl == "xla"):
    raise ValueError(f"variant {variant!r}: options {sorted(opts)} not understood")
  return impl, opts


def make_layers(a: Args) -> list[action_tail.Weights]:
  key, out = jax.random.key(0), []
  for layer in range(a.layers):
    k = jax.random.split(jax.random.fold_in(key, layer), 7)
    mat = lambda k, i, n: (jax.random.normal(k, (i, n), jnp.float32) / i ** 0.5).astype(
        jnp.bfloat16)
    vec = lambda k, n: (0.1 * jax.random.normal(k, (n,), jnp.float32)).astype(jnp.bfloat16)
    d, f = a.width, a.ffn
    out.append(action_tail.Weights(
        mat(k[0], d, d), vec(k[1], d), mat(k[2], d, f), vec(k[3], f), mat(k[4], f, d),
        vec(k[5], d), 0.1 * jax.random.normal(k[6], (6, d), jnp.float32)))
  return out


def barrier_kernel(sem_ref, out_ref, *, n: int, programs: int):
  late = jnp.int32(0)
  for i in range(n):
    late += persistent.barrier(sem_ref, (i + 1) * programs)
  persistent.release(sem_ref, (n + 1) * programs)
  out_ref[pl.program_id(0)] = late


def barriers(n: int, programs: int):
  """A kernel of `n` grid barriers and no work: its timeouts over the programs."""
  return pl.pallas_call(
      functools.partial(barrier_kernel, n=n, programs=programs), grid=(programs,),
      out_shape=jax.ShapeDtypeStruct((programs,), jnp.int32), name="barriers",
      compiler_params=plgpu.CompilerParams(num_warps=4))(persistent.semaphore()).sum()


def layer_fn(a: Args, impl: str, opts: dict):
  """(x, c, w, e0) -> (x', timeouts) for one layer."""
  if impl == "xla":
    return lambda x, c, w, e0: (action_tail.reference(x, c, w, e0, 1e-6), jnp.int32(0))
  plan = action_tail.plan_for(a.width, a.ffn, programs=opts.get("programs", 128),
                              block_n=opts.get("bn", 32), block_k=opts.get("bk", 128),
                              num_warps=opts.get("warps", 4), stages=opts.get("stages", 1))

  def run(x, c, w, e0):
    return action_tail.tail(x, c, w, e0, 1e-6, plan, fused=impl == "fused",
                            interpret=a.interpret)
  return run


def main(a: Args) -> list[dict]:
  k = jax.random.split(jax.random.key(1), 3)
  x = jax.random.normal(k[0], (a.rows, a.width), jnp.float32)
  e0 = 0.1 * jax.random.normal(k[2], (a.rows, 6, a.width), jnp.float32)
  weights = make_layers(a)
  layer_bytes = 2 * (a.width * a.width + 2 * a.width * a.ffn) + 2 * (2 * a.width + a.ffn)
  floor_us = 1e6 * layer_bytes / a.bandwidth
  ref, rows = None, []
  for variant in a.variants:
    impl, opts = parse(variant)
    row = dict(bench="action_tail", variant=variant, rows=a.rows, width=a.width, ffn=a.ffn,
               layers=a.layers)
    try:
      if impl == "barrier":
        row.update(_time_barriers(a, opts))
      else:
        one = layer_fn(a, impl, opts)

        def looped(x, w, steps):  # the weights an argument, not constants of the program
          def one_pass(_, carry):  # carry: (stream, barrier timeouts so far)
            y, timeouts = carry
            for layer in w:  # c, the cross-attention output, from the stream: not
              y, t = one(y, y, layer, e0)  # loop-invariant
              timeouts = timeouts + t
            return y, timeouts
          return jax.lax.fori_loop(0, steps, one_pass, (x, jnp.int32(0)))

        compiled = jax.jit(looped).lower(x, weights, 1).compile()
        got, timeouts = compiled(x, weights, 1)
        got = np.asarray(got)
        us = 1e6 * pass_seconds(lambda s: compiled(x, weights, s), a.steps, a.calls) / a.layers
        ref = got if ref is None else ref
        row.update(layer_mb=round(layer_bytes / 1e6, 1), floor_us_per_layer=round(floor_us, 2),
                   us_per_layer=round(us, 2), tb_s=round(layer_bytes / us / 1e6, 2),
                   vs_floor=round(us / floor_us, 2), timeouts=int(timeouts),
                   max_dev_vs_first=float(np.abs(got - ref).max()),
                   out_max=float(np.abs(ref).max()))
    except Exception as e:  # one variant Triton rejects must not lose the others
      row["error"] = f"{type(e).__name__}: {str(e)[:400]}"
    rows.append(benchlog.emit(row, a.out))
  return rows


def _time_barriers(a: Args, opts: dict) -> dict:
  """us a kernel of n barriers, `layers` kernels a pass (the slope over n is a barrier)."""
  n, programs = opts.get("n", 4), opts.get("programs", 128)

  def one_pass(t):
    for _ in range(a.layers):
      t = t + barriers(n, programs)
    return t
  looped = lambda steps: jax.lax.fori_loop(0, steps, lambda _, t: one_pass(t), jnp.int32(0))
  compiled = jax.jit(looped).lower(1).compile()
  timeouts = int(compiled(1))
  us = 1e6 * pass_seconds(compiled, a.steps, a.calls) / a.layers
  return dict(barriers=n, programs=programs, us_per_kernel=round(us, 2), timeouts=timeouts)


if __name__ == "__main__":
  main(tyro.cli(Args))
