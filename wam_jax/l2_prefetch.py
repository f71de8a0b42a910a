"""Weights pulled into L2 ahead of their GEMMs by TMA prefetches, while other kernels run.

Why: at the action loop's 32 rows every GEMM is a weight stream with a fixed cost (launch,
ramp, tail: ~2.5 us each, session 33) during which HBM idles, and the loop's attentions and
elementwise kernels (~half a layer's time) read few bytes. Every kernel XLA emits waits for
its predecessor (`griddepcontrol.wait`) before its first load, so no GEMM starts streaming
early by itself. This kernel issues `cp.async.bulk.prefetch.L2` for whole weights and exits:
the copies need no shared memory and no completion, so HBM streams them while the kernels
after it run, and the GEMMs that follow find their weights in (or on their way into) L2.

Ordering without a data change: the kernel's first operand `dep` is returned as its output,
aliased (the kernel never touches it). Put it on the activations between two ops and it runs
after the first and before the second; nothing else about the program moves.

Each weight is viewed as [rows, 128] (a bitcast: 256 B rows, TMA's 16 B rule) and prefetched
in boxes of up to 256 rows (64 KB), dealt round-robin over `ctas` CTAs.
"""

from __future__ import annotations

import math

import jax
from jax.experimental import pallas as pl
from jax.experimental.pallas import mosaic_gpu as plgpu

try:  # `pallas_call` finds Mosaic GPU's lowering only once this module has registered it
  # (jax 0.11.2 imports it lazily, from `plgpu.kernel`, which takes no aliases).
  from jax._src.pallas.mosaic_gpu import pallas_call_registration  # noqa: F401
except ImportError:  # elsewhere registered as jax's Mosaic GPU imports
  pass

LANES = 128  # elements a viewed row
BOX_ROWS = 256  # TMA's largest box side


def viewable(w: jax.Array) -> bool:
  """Whether w can be viewed as [rows, LANES] (a bitcast)."""
  return w.size % LANES == 0


def boxes_of(c, rows: int, base: int, ctas: int) -> list[tuple]:
  """CTA c's boxes of a weight of `rows` viewed rows: (taken, first row, rows) triples, c a
  Python int or the kernel's traced CTA index. Boxes are numbered across the weights in
  order (`base`: this weight's first) and box g belongs to CTA g % ctas; a weight's last box
  may be short."""
  full = rows // BOX_ROWS
  j0 = (c - base % ctas + ctas) % ctas  # this CTA's first box of the weight
  out = [(j0 + r * ctas < full, (j0 + r * ctas) * BOX_ROWS, BOX_ROWS)
         for r in range(math.ceil(full / ctas))]
  if rows % BOX_ROWS:
    out.append((c == (base + full) % ctas, full * BOX_ROWS, rows - full * BOX_ROWS))
  return out


def prefetch(dep: jax.Array, *weights: jax.Array, ctas: int = 132) -> jax.Array:
  """`dep`, unchanged, once the L2 prefetch of every `viewable` weight has been issued (the
  others are skipped: a hint, not a result)."""
  views = [w.reshape(-1, LANES) for w in weights if viewable(w)]
  if not views:
    return dep
  counts = [math.ceil(v.shape[0] / BOX_ROWS) for v in views]
  first = [sum(counts[:i]) for i in range(len(views))]

  def body(dep_ref, *refs):
    del dep_ref  # aliased to the output: read and written by nobody here
    c = pl.program_id(0)
    for ref, base in zip(refs[:len(views)], first):  # the last ref is the (aliased) output
      for taken, row, n in boxes_of(c, ref.shape[0], base, ctas):
        pl.when(taken)(lambda ref=ref, row=row, n=n:
                       plgpu.async_prefetch(ref.at[pl.ds(row, n), :]))

  gmem = pl.BlockSpec(memory_space=plgpu.GMEM)
  call = pl.pallas_call(
      body,
      out_shape=jax.ShapeDtypeStruct(dep.shape, dep.dtype),
      in_specs=[gmem] * (1 + len(views)), out_specs=gmem, grid=(ctas,),
      input_output_aliases={0: 0}, name="l2_prefetch",
      compiler_params=plgpu.CompilerParams(),
  )
  # Off CUDA there is no L2 to fill: dep as it is.
  return jax.lax.platform_dependent(dep, cuda=lambda d: call(d, *views), default=lambda d: d)
