"""The action layer's persistent kernels (`wam_jax.action_head`, `action_middle`,
`action_tail`) on cold weights, each against XLA's kernels for the same math.

    python -m experiments.bench_action_kernels --kernel tail --out /tmp/k.jsonl  # on the GPU

As `bench_loop_gemm` does, every layer has its own weights (30 x 18.9 MB for the head or
the tail, 8.4 MB for the middle: past the L2), the layers run in a `fori_loop` whose trip
count is a runtime argument, and `(t(R2) - t(R1)) / (R2 - R1)` is one pass without the
call's host time. Each layer's inputs come from the stream (so nothing is loop-invariant):
the tail's cross-attention output is the stream itself; the middle's attention output is
the stream three times over, and its q is added back; the head's first D columns are. The
stitching is the same few XLA kernels in every variant. Variants: "xla" (the kernel's
`reference` under jit), "fused" (the persistent kernel), "phases" (the same phases as a
kernel each: what the barriers buy over launches), each optionally
":programs=P,per_sm=C,warps=W,bn=N,bk=K,stages=S,ahead=A" (`persistent.Tiling`, `call`);
and "barrier:n=N" (a kernel of N grid barriers and no work: us a barrier, from the slope
over N). Rows carry us a layer, the weights' TB/s, the barrier timeouts (must be 0) and the
max deviation from the first variant after one pass.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from experiments import benchlog
from experiments.bench_loop_gemm import pass_seconds, streaming
from wam_jax import action_head, action_middle, action_tail, persistent

# Around the default tiling (`persistent.TILING`). A barrier measured ~0.04 us (session 37,
# H200: "barrier:n=4" 1.66 us a kernel, "barrier:n=36" 2.88), so barriers are not default.
DEFAULT_VARIANTS = ("xla", "fused", "fused:stages=1,bn=32", "fused:ahead=1", "fused:ahead=2",
                    "fused:warps=8", "fused:stages=6", "fused:bn=128,bk=64",
                    "fused:programs=96", "fused:programs=256,per_sm=2")
EPS, Q_EPS, QK_EPS = 1e-6, 1e-6, (1e-6, 1e-6)


@dataclasses.dataclass(frozen=True)
class Args:
  kernel: Literal["tail", "middle", "head"] = "tail"
  variants: tuple[str, ...] = DEFAULT_VARIANTS
  rows: int = 32
  width: int = 1024
  ffn: int = 4096  # the tail's FFN width
  inner: int = 3072  # the self-attention's width (the middle's o input, the head's planes)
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
             else {"programs", "per_sm", "warps", "bn", "bk", "stages", "ahead"})
  if set(opts) - allowed or (opts and impl == "xla"):
    raise ValueError(f"variant {variant!r}: options {sorted(opts)} not understood")
  return impl, opts


def _mat(key, i, n):
  return (jax.random.normal(key, (i, n), jnp.float32) / i ** 0.5).astype(jnp.bfloat16)


def _vec(key, n, scale=0.1):
  return (scale * jax.random.normal(key, (n,), jnp.float32)).astype(jnp.bfloat16)


def layer_weights(a: Args, key):
  """One layer's weights of `a.kernel`: matrices bf16, vectors bf16, the table fp32."""
  k = jax.random.split(key, 8)
  d, f, i = a.width, a.ffn, a.inner
  table = 0.1 * jax.random.normal(k[7], (6, d), jnp.float32)
  if a.kernel == "tail":
    return action_tail.Weights(_mat(k[0], d, d), _vec(k[1], d), _mat(k[2], d, f),
                               _vec(k[3], f), _mat(k[4], f, d), _vec(k[5], d), table)
  if a.kernel == "middle":
    return action_middle.Weights(_mat(k[0], i, d), _vec(k[1], d), 1.0 + _vec(k[2], d),
                                 _vec(k[3], d), _mat(k[4], d, d), _vec(k[5], d),
                                 1.0 + _vec(k[6], d), table)
  return action_head.Weights(_mat(k[0], d, 3 * i), _vec(k[1], 3 * i),
                             1.0 + 0.1 * jax.random.normal(k[2], (2, i), jnp.float32),
                             table)


def layer_bytes(a: Args) -> int:
  w = jax.eval_shape(lambda: layer_weights(a, jax.random.key(0)))
  return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(w))


def make_plan(a: Args, opts: dict):
  kw = dict(programs=opts.get("programs", 128),
            block_n=opts.get("bn", persistent.TILING[0]),
            block_k=opts.get("bk", persistent.TILING[1]),
            stages=opts.get("stages", persistent.TILING[2]),
            ahead=opts.get("ahead", persistent.TILING[3]), num_warps=opts.get("warps", 4),
            per_sm=opts.get("per_sm", 1))
  if a.kernel == "tail":
    return action_tail.plan_for(a.width, a.ffn, **kw)
  mod = action_middle if a.kernel == "middle" else action_head
  return mod.plan_for(a.width, a.inner, **kw)


def layer_fn(a: Args, impl: str, opts: dict):
  """(x [M, D] fp32, w, e0) -> (x', barrier timeouts) for one layer."""
  kernel = {"tail": action_tail.tail, "middle": action_middle.middle,
            "head": action_head.head}[a.kernel]
  reference = {"tail": action_tail.reference, "middle": action_middle.reference,
               "head": action_head.reference}[a.kernel]
  plan = None if impl == "xla" else make_plan(a, opts)
  extra = {"tail": (EPS,), "middle": (EPS, Q_EPS), "head": (EPS, QK_EPS)}[a.kernel]

  def run(*args):
    if impl == "xla":
      return reference(*args, *extra), jnp.int32(0)
    *outs, timeouts = kernel(*args, *extra, plan, fused=impl == "fused",
                             interpret=a.interpret)
    return (outs[0] if len(outs) == 1 else tuple(outs)), timeouts

  def one(x, w, e0):
    if a.kernel == "tail":
      return run(x, x, w, e0)
    if a.kernel == "middle":
      o = jnp.tile(x, (1, a.inner // a.width)).astype(jnp.bfloat16)
      (x1, q), t = run(x, o, w, e0)
      return x1 + q.astype(jnp.float32), t
    y, t = run(x, w, e0)
    return x + y[:, :a.width].astype(jnp.float32), t
  return one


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


def main(a: Args) -> list[dict]:
  if a.inner % a.width:
    raise ValueError(f"inner {a.inner}: a multiple of the width {a.width}")
  k = jax.random.split(jax.random.key(1), 3)
  x = jax.random.normal(k[0], (a.rows, a.width), jnp.float32)
  e0 = 0.1 * jax.random.normal(k[2], (a.rows, 6, a.width), jnp.float32)
  weights = [layer_weights(a, jax.random.fold_in(jax.random.key(0), layer))
             for layer in range(a.layers)]
  nbytes = layer_bytes(a)
  floor_us = 1e6 * nbytes / a.bandwidth
  ref, rows = None, []
  for variant in a.variants:
    impl, opts = parse(variant)
    row = dict(bench="action_kernels", kernel=a.kernel, variant=variant, rows=a.rows,
               width=a.width, layers=a.layers)
    try:
      if impl == "barrier":
        row.update(_time_barriers(a, opts))
      else:
        one = layer_fn(a, impl, opts)

        def looped(x, w, steps):  # the weights an argument, not constants of the program
          def one_pass(_, carry):  # carry: (stream, barrier timeouts so far)
            y, timeouts = carry
            for layer in w:
              y, t = one(y, layer, e0)
              timeouts = timeouts + t
            return y, timeouts
          return jax.lax.fori_loop(0, steps, one_pass, (x, jnp.int32(0)))

        compiled = jax.jit(looped).lower(x, weights, 1).compile()
        got, timeouts = compiled(x, weights, 1)
        got = np.asarray(got)
        us = 1e6 * pass_seconds(lambda s: compiled(x, weights, s), a.steps, a.calls) / a.layers
        ref = got if ref is None else ref
        row.update(layer_mb=round(nbytes / 1e6, 1), floor_us_per_layer=round(floor_us, 2),
                   us_per_layer=round(us, 2), timeouts=int(timeouts),
                   **streaming(nbytes, us, floor_us, got, ref))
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
