"""A decode step's GEMMs as Mosaic GPU kernels: weights streamed by TMA, activations transposed.

Why: at the action loop's 32 rows every GEMM is a weight stream (session 33: XLA's and
Triton's reach 1.2-2 TB/s of the card's 3.35-4.8 on cold weights; a Triton kernel cannot
keep more than a few K chunks in flight per SM, and loads nothing before the kernel's
first instruction has run). The Tensor Memory Accelerator copies a whole [tile_k, 64]
slab of W into shared memory per instruction, `steps` of them in flight per CTA, with no
registers held for them, so the bytes in flight are set by shared memory alone.

Layout. wgmma's M is 64 rows per warpgroup and a decode step has 32, so the product is
computed transposed ("swap AB"): yT [N, M] = W^T [N, K] @ xT [K, M], W^T a transposed view
of Linear's own [K, N] tile (no weight copy), xT the activations with rows minor. The
output is again [N, M], so a chain of GEMMs (a layer) stays transposed end to end; the
token axis is M (<= 256, a multiple of 8).

K may be split (`splits`) for parallelism (e.g. the FFN down-projection's 1024 outputs are
16 tiles of 64): then the kernel writes fp32 partials [S, N, M] and `linear_t` sums them
and adds the bias in one XLA fusion, as XLA's own split-K GEMMs do. Unsplit, the bias is
added in the kernel's epilogue and yT is written in the output dtype.

Measured (session 38, H200s, `bench_loop_gemm`: the loop's six GEMMs over 30 cold layers):
tile_k 64 with 8 copies in flight 36.2 and 39.6 us a layer in two processes, 128 x 4 36.7,
more or larger copies 39.3-41.8; XLA's in the same processes 37.6-39.6 and 38.4 (the spread
between processes is 2-4 us). So one GEMM a kernel streams as XLA's do, and each kernel's
fixed cost stays: what `tma_ffn` is for.

Letters: M rows (tokens), K input width, N output width, S splits.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import mosaic_gpu as plgpu

TILE_N = 64  # wgmma's M: one warpgroup's accumulator rows


@dataclasses.dataclass(frozen=True)
class TmaTiling:
  tile_k: int = 128  # K rows of W a TMA copy moves (with its xT rows)
  steps: int = 4  # copies in flight per CTA (shared memory: steps x (tile_k x (64 + M)) x 2 B)
  splits: int = 1  # K split over CTAs (fp32 partials summed by XLA)


def supports(xT_KM, w_KN, tiling: TmaTiling) -> str | None:
  """None if the kernel takes these shapes, else why not (callers fall back to XLA)."""
  (k_x, m), (k, n) = xT_KM.shape, w_KN.shape
  if k_x < k:
    return f"input width {k_x} against a kernel of {k} rows"
  if m % 32 or m > 256:
    return f"{m} rows: the kernel takes multiples of 32 up to 256 (wgmma's N)"
  if n % TILE_N:
    return f"output width {n} is not a multiple of {TILE_N}"
  if k % (tiling.splits * tiling.tile_k) or tiling.tile_k % 32:
    return (f"input width {k} is not {tiling.splits} splits of tile_k {tiling.tile_k} "
            "(a multiple of 32)")
  if xT_KM.dtype != w_KN.dtype or w_KN.dtype != jnp.bfloat16:
    return f"dtypes {xT_KM.dtype} and {w_KN.dtype}: the kernel takes bf16"
  return None


def smem_transforms(minor: int, itemsize: int = 2):
  """Tiling and swizzle for a [.., minor] SMEM block that wgmma reads (swizzle = the row's bytes,
  capped at 128)."""
  swizzle = min(128, minor * itemsize)
  return (plgpu.TilingTransform((8, swizzle // itemsize)), plgpu.SwizzleTransform(swizzle))


def gemm_t(xT_KM: jax.Array, w_KN: jax.Array, bias_N: jax.Array | None,
           tiling: TmaTiling = TmaTiling(), out_dtype=jnp.bfloat16) -> jax.Array:
  """yT [N, M] = (x @ W + b)^T, unsplit (bias in the epilogue, `out_dtype`), or fp32
  partials [S, N, M] without the bias when `tiling.splits` > 1. xT may be taller than W:
  its first K rows are read (o-projection of q|k|v's q rows, without a slice copy)."""
  if why := supports(xT_KM, w_KN, tiling):
    raise ValueError(f"tma_gemm: {why}")
  (k, n), m = w_KN.shape, xT_KM.shape[1]
  split = tiling.splits > 1
  k_split = k // tiling.splits
  k_steps = k_split // tiling.tile_k
  # One swizzle for both operands (wgmma's rule): xT rows are m wide, W rows TILE_N.
  x_tf = w_tf = smem_transforms(min(m, TILE_N))
  out_dtype = jnp.float32 if split else out_dtype
  concurrent = min(tiling.steps, k_steps)
  delay = int(concurrent > 1)

  def body(xT_gmem, w_gmem, b_gmem, o_gmem, o_smem, b_smem, b_bar):
    n_idx, s_idx = lax.axis_index("n"), lax.axis_index("s")
    n_slice = pl.ds(n_idx * TILE_N, TILE_N)
    k_slice = pl.ds(s_idx * k_split, k_split)
    if not split:  # the bias tile lands while the weights stream
      plgpu.copy_gmem_to_smem(b_gmem.at[n_slice], b_smem, b_bar)

    def run(acc_ref):
      def step(_, x_smem, w_smem):
        plgpu.wgmma(acc_ref, plgpu.transpose_ref(w_smem, (1, 0)), x_smem)
        plgpu.wgmma_wait(delay)  # one wgmma in flight; its buffers kept until it is done

      plgpu.emit_pipeline(
          step, grid=(k_steps,), max_concurrent_steps=concurrent,
          in_specs=[
              plgpu.BlockSpec((tiling.tile_k, m), lambda kk: (kk, 0), transforms=x_tf,
                              delay_release=delay),
              plgpu.BlockSpec((tiling.tile_k, TILE_N), lambda kk: (kk, 0), transforms=w_tf,
                              delay_release=delay),
          ],
      )(xT_gmem.at[k_slice], w_gmem.at[k_slice, n_slice])
      plgpu.wgmma_wait(0)
      return acc_ref[...]

    acc = pl.run_scoped(run, plgpu.ACC((TILE_N, m), jnp.float32))
    if split:
      o_smem[...] = acc
    else:
      plgpu.barrier_wait(b_bar)
      bias = plgpu.load(b_smem, (), layout=plgpu.Layout.WGMMA.reduce(1))  # the acc's rows
      bias = bias.astype(jnp.float32)
      o_smem[...] = (acc + lax.broadcast_in_dim(bias, acc.shape, [0])).astype(out_dtype)
    plgpu.commit_smem()
    plgpu.copy_smem_to_gmem(o_smem, o_gmem.at[s_idx, n_slice] if split else o_gmem.at[n_slice])
    plgpu.wait_smem_to_gmem(0)

  out_shape = (tiling.splits, n, m) if split else (n, m)
  # As stored (a cast outside would be a kernel a call; the split kernel does not read it).
  bias = jnp.zeros((n,), jnp.float32) if bias_N is None else bias_N
  return plgpu.kernel(
      body,
      out_type=jax.ShapeDtypeStruct(out_shape, out_dtype),
      scratch_types=[plgpu.SMEM((TILE_N, m), out_dtype), plgpu.SMEM((TILE_N,), bias.dtype),
                     plgpu.Barrier(num_arrivals=1)],
      grid=(n // TILE_N, tiling.splits), grid_names=("n", "s"),
      kernel_name="tma_gemm_t",
  )(xT_KM, w_KN, bias)


def linear_t(xT_KM, w_KN, bias_N, tiling: TmaTiling = TmaTiling(), out_dtype=jnp.bfloat16):
  """yT [N, M] in `out_dtype`: `gemm_t`, its split partials summed with the bias by XLA."""
  y = gemm_t(xT_KM, w_KN, bias_N, tiling, out_dtype)
  if tiling.splits == 1:
    return y
  b = 0.0 if bias_N is None else bias_N.astype(jnp.float32)[:, None]
  return (y.sum(0) + b).astype(out_dtype)


def reference_t(xT_KM, w_KN, bias_N, out_dtype=jnp.bfloat16):
  """`linear_t`'s math in jnp (fp32 accumulation, one rounding)."""
  y = jnp.dot(w_KN.T, xT_KM[:w_KN.shape[0]], preferred_element_type=jnp.float32)
  return (y if bias_N is None else y + bias_N.astype(jnp.float32)[:, None]).astype(out_dtype)


def splits_for(k: int, n: int, tile_k: int, ctas: int = 128) -> int:
  """The fewest K splits that give at least `ctas` CTAs (each split a multiple of tile_k)."""
  s = 1
  while (n // TILE_N) * s < ctas and k % (2 * s * tile_k) == 0:
    s *= 2
  return s

