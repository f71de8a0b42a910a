"""GEMMs of a decode step's few rows as one Pallas (Triton) kernel, epilogue in registers.

At 32 tokens XLA runs x @ W as a split-K GEMM (4-8 splits on the H100 target) and the split
sum with whatever follows it as a kernel of its own: for the FFN up-projection its GELU
(30 kernels per action step, 0.61 ms of a 10-step chunk; H100, session 8: 2.0 us each), for
the q|k|v and cross-attention q projections their RMSNorms (60 more). The splits exist for
parallelism, not for bytes. Here the tiles are narrow instead (`block_n` 32: 128 programs
for N = 4096, 288 for q|k|v), each program streams its [I, block_n] weight slab through the
whole input width with pipelined loads, and the epilogue runs before the one store:

* `gelu_gemm`: bias and GELU.
* `norm_gemm`: bias, and each row's sum of squares over the tile as a second output. An
  RMSNorm spans all heads (Wan's qk-norm), wider than any tile, so the norm itself is left
  to the attention kernel that reads q and k anyway (`decode_attention.RowNorm`), which
  sums the tiles' partial sums: [planes, tiles, rows], a few KB.
* `linear_gemm`: bias only, either weight layout, the input width optionally split over a
  second grid axis (`linear`: any of the loop's six GEMMs, `action_gemm_kernel`).

Timed (H200, per `plan` of 10 steps): `gelu_gemm` within +-0.3 ms, `norm_gemm` +0.7 to
+1.6 ms (session 28), `linear` for all six GEMMs +3.4 ms (session 33: as fast as XLA's
kernels, but each brings kernels XLA would have fused into its own); all stay off.

Inference only (no backward). Letters: M rows (batch x tokens), I input width, N output
width, G planes (q|k|v: 3), P tiles per plane (padded to a power of two), D a plane's width.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from wam_jax import decode_attention, layers


def _product(x_MI, kernel_IN, bias_N, dtype) -> jax.Array:
  y = jnp.dot(x_MI.astype(dtype), kernel_IN.astype(dtype), preferred_element_type=jnp.float32)
  return y if bias_N is None else y + bias_N.astype(jnp.float32)


def gelu_reference(x_MI, kernel_IN, bias_N, dtype) -> jax.Array:
  """`gelu_gemm`'s math in jnp: GELU(x @ W + b), accumulated and activated in fp32."""
  return layers.gelu_tanh(_product(x_MI, kernel_IN, bias_N, dtype)).astype(dtype)


def padded_tiles(width: int, block_n: int) -> int:
  """Axis 1 of `norm_gemm`'s sums: a plane's tiles, rounded up to a power of two (Triton
  loads power-of-two blocks; the attention kernel masks the rest)."""
  return 1 << max(width // block_n - 1, 0).bit_length()


def norm_reference(x_MI, kernel_IN, bias_N, dtype, planes: int, block_n: int = 32):
  """`norm_gemm`'s math in jnp: (y [M, N] `dtype`, sums [G, P, M] fp32), each tile's sum
  of squares of the rounded y (unwritten padding: zeros here)."""
  y = _product(x_MI, kernel_IN, bias_N, dtype).astype(dtype)
  m, n = y.shape
  tiles = n // planes // block_n
  sq = jnp.square(y.astype(jnp.float32)).reshape(m, planes, tiles, block_n).sum(-1)
  sums = jnp.zeros((planes, padded_tiles(n // planes, block_n), m), jnp.float32)
  return y, sums.at[:, :tiles].set(sq.transpose(1, 2, 0))


def supports(x_MI, kernel_IN, block_n: int, block_k: int, planes: int = 1) -> str | None:
  """None if the kernels take these shapes, else why not (callers fall back to XLA)."""
  (m, i), (i_w, n) = x_MI.shape, kernel_IN.shape
  pow2 = lambda v: v >= 16 and v & (v - 1) == 0
  if i != i_w:
    return f"input width {i} against a kernel of {i_w} rows"
  if not (pow2(m) and pow2(block_n) and pow2(block_k)):
    return f"rows {m}, block_n {block_n} and block_k {block_k} must be powers of two >= 16"
  if m > 128:  # each program holds all rows' [M, block_n] fp32 accumulator in registers
    return f"{m} rows: more than a decode step's 128 (XLA tiles a GEMM that tall well)"
  if n % (planes * block_n) or i % block_k:
    return (f"widths {i} -> {n} ({planes} planes) are not multiples of blocks "
            f"{block_k} -> {block_n}")
  return None


def _accumulate(x_ref, w_ref, b_ref, block_k: int, transposed: bool = False) -> jax.Array:
  """One [M, block_n] output tile in fp32: the input width in `block_k` steps, plus bias.
  `transposed`: the weight block is [block_n, I], each output column's weights contiguous."""
  m, i = x_ref.shape
  n = w_ref.shape[0 if transposed else 1]

  def step(k, acc_MN):
    x_MK = x_ref[:, pl.ds(k * block_k, block_k)]
    if transposed:
      w_NK = w_ref[:, pl.ds(k * block_k, block_k)]
      return acc_MN + jax.lax.dot_general(x_MK, w_NK, (((1,), (1,)), ((), ())),
                                          preferred_element_type=jnp.float32)
    w_KN = w_ref[pl.ds(k * block_k, block_k), :]
    return acc_MN + jnp.dot(x_MK, w_KN, preferred_element_type=jnp.float32)

  acc_MN = jax.lax.fori_loop(0, i // block_k, step, jnp.zeros((m, n), jnp.float32))
  return acc_MN if b_ref is None else acc_MN + b_ref[...].astype(jnp.float32)[None]


def _gelu_kernel(*refs, block_k: int, bias: bool):
  x_ref, w_ref, *rest = refs
  b_ref, o_ref = rest if bias else (None, *rest)
  o_ref[...] = layers.gelu_tanh(_accumulate(x_ref, w_ref, b_ref, block_k)).astype(o_ref.dtype)


def _norm_kernel(*refs, block_k: int, bias: bool):
  x_ref, w_ref, *rest = refs
  b_ref, o_ref, s_ref = rest if bias else (None, *rest)
  y_MN = _accumulate(x_ref, w_ref, b_ref, block_k).astype(o_ref.dtype)
  o_ref[...] = y_MN
  s_ref[...] = jnp.sum(jnp.square(y_MN.astype(jnp.float32)), axis=1)


def _linear_kernel(*refs, block_k: int, bias: bool, transposed: bool):
  x_ref, w_ref, *rest = refs
  b_ref, o_ref = rest if bias else (None, *rest)
  o_ref[...] = _accumulate(x_ref, w_ref, b_ref, block_k, transposed).astype(o_ref.dtype)


def _call(kernel, name, x_MI, kernel_IN, bias_N, dtype, out_specs, out_shape, *, block_n,
          block_k, num_warps, num_stages, interpret):
  (m, i), n = x_MI.shape, kernel_IN.shape[-1]
  in_specs = [pl.BlockSpec((m, i), lambda j: (0, 0)),
              pl.BlockSpec((i, block_n), lambda j: (0, j))]
  args = [x_MI.astype(dtype), kernel_IN.astype(dtype)]
  if bias_N is not None:
    in_specs.append(pl.BlockSpec((block_n,), lambda j: (j,)))
    args.append(bias_N)
  return pl.pallas_call(
      functools.partial(kernel, block_k=block_k, bias=bias_N is not None),
      grid=(n // block_n,), in_specs=in_specs, out_specs=out_specs, out_shape=out_shape,
      interpret=interpret, name=name,
      compiler_params=plgpu.CompilerParams(num_warps=num_warps, num_stages=num_stages),
  )(*args)


def gelu_gemm(x_MI, kernel_IN, bias_N, dtype, *, block_n: int = 32, block_k: int = 128,
              num_warps: int = 4, num_stages: int = 3, interpret: bool = False) -> jax.Array:
  """`gelu_reference` as one kernel, one program per `block_n` output columns: [M, N]."""
  why = supports(x_MI, kernel_IN, block_n, block_k)
  if why:
    raise ValueError(f"gelu_gemm: {why}")
  m, n = x_MI.shape[0], kernel_IN.shape[-1]
  return _call(_gelu_kernel, "gelu_gemm", x_MI, kernel_IN, bias_N, dtype,
               pl.BlockSpec((m, block_n), lambda j: (0, j)),
               jax.ShapeDtypeStruct((m, n), dtype), block_n=block_n, block_k=block_k,
               num_warps=num_warps, num_stages=num_stages, interpret=interpret)


def norm_gemm(x_MI, kernel_IN, bias_N, dtype, planes: int, *, block_n: int = 32,
              block_k: int = 128, num_warps: int = 4, num_stages: int = 3,
              interpret: bool = False):
  """`norm_reference` as one kernel: (y [M, N] `dtype`, sums [G, P, M] fp32, rows >= N / G /
  block_n of axis 1 unwritten)."""
  why = supports(x_MI, kernel_IN, block_n, block_k, planes)
  if why:
    raise ValueError(f"norm_gemm: {why}")
  m, n = x_MI.shape[0], kernel_IN.shape[-1]
  tiles = n // planes // block_n
  out_specs = [pl.BlockSpec((m, block_n), lambda j: (0, j)),
               pl.BlockSpec((None, None, m), lambda j: (j // tiles, j % tiles, 0))]
  out_shape = [jax.ShapeDtypeStruct((m, n), dtype), jax.ShapeDtypeStruct(
      (planes, padded_tiles(n // planes, block_n), m), jnp.float32)]
  return _call(_norm_kernel, "norm_gemm", x_MI, kernel_IN, bias_N, dtype, out_specs,
               out_shape, block_n=block_n, block_k=block_k, num_warps=num_warps,
               num_stages=num_stages, interpret=interpret)


def linear_gemm(x_MI, kernel, bias_N, dtype, *, transposed: bool = False, splits: int = 1,
                block_n: int = 32, block_k: int = 128, num_warps: int = 4, num_stages: int = 3,
                interpret: bool = False) -> jax.Array:
  """x @ W + b: [M, N] `dtype`. `kernel` is [I, N], or with `transposed` [N, I] (each output
  column's weights contiguous, as a decode GEMV streams them). `splits` > 1 splits the
  input width over a second grid axis (more programs where N is narrow) into fp32 partials
  [splits, M, N], summed in XLA with the bias."""
  i, n = kernel.shape[::-1] if transposed else kernel.shape
  kernel_IN = jax.ShapeDtypeStruct((i, n), kernel.dtype)  # `supports` reads shapes only
  why = supports(x_MI, kernel_IN, block_n, block_k) or (
      None if i % (splits * block_k) == 0 else
      f"input width {i} is not a multiple of {splits} splits x block_k {block_k}")
  if why:
    raise ValueError(f"linear_gemm: {why}")
  m, part = x_MI.shape[0], i // splits
  w_block, w_index = (((block_n, part), lambda j, s: (j, s)) if transposed
                      else ((part, block_n), lambda j, s: (s, j)))
  in_specs = [pl.BlockSpec((m, part), lambda j, s: (0, s)), pl.BlockSpec(w_block, w_index)]
  args = [x_MI.astype(dtype), kernel.astype(dtype)]
  fused_bias = bias_N is not None and splits == 1
  if fused_bias:
    in_specs.append(pl.BlockSpec((block_n,), lambda j, s: (j,)))
    args.append(bias_N)
  out_dtype = dtype if splits == 1 else jnp.float32
  y = pl.pallas_call(
      functools.partial(_linear_kernel, block_k=block_k, bias=fused_bias,
                        transposed=transposed),
      grid=(n // block_n, splits), in_specs=in_specs,
      out_specs=pl.BlockSpec((None, m, block_n), lambda j, s: (s, 0, j)),
      out_shape=jax.ShapeDtypeStruct((splits, m, n), out_dtype), interpret=interpret,
      name="linear_gemm",
      compiler_params=plgpu.CompilerParams(num_warps=num_warps, num_stages=num_stages),
  )(*args)
  if splits == 1:
    return y[0]
  y = y.sum(0)
  return (y if bias_N is None else y + bias_N.astype(jnp.float32)).astype(dtype)


def tile(n: int, most: int) -> int:
  """The largest power-of-two block from 16 to `most` (<= 128) dividing n (16 if none does:
  `supports` then refuses it)."""
  return decode_attention.key_block(n, most) or 16


def fitting_blocks(x_MI, kernel_IN, planes: int = 1, block_n: int = 32, block_k: int = 128
                   ) -> dict | None:
  """The kernels' blocks for these shapes, shrunk to what divides the widths, or None where
  they do not fit the tiles (the caller then keeps XLA's GEMM and epilogue)."""
  i, n = kernel_IN.shape
  blocks = dict(block_n=tile(n // planes, block_n), block_k=tile(i, block_k))
  return None if supports(x_MI, kernel_IN, planes=planes, **blocks) else blocks


def _dispatch(run):
  """The Triton kernel on CUDA, interpreted elsewhere (CPU tests)."""
  return jax.lax.platform_dependent(cuda=lambda: run(False), default=lambda: run(True))


def gelu(x_MI, kernel_IN, bias_N, dtype, *, block_n: int = 32, block_k: int = 128,
         **options) -> jax.Array:
  """`gelu_gemm`, or jnp where the shapes do not fit Triton's tiles. Blocks shrink to what
  divides the widths."""
  blocks = fitting_blocks(x_MI, kernel_IN, 1, block_n, block_k)
  if blocks is None:
    return gelu_reference(x_MI, kernel_IN, bias_N, dtype)
  return _dispatch(lambda interpret: gelu_gemm(x_MI, kernel_IN, bias_N, dtype,
                                               interpret=interpret, **blocks, **options))


def norm(x_MI, kernel_IN, bias_N, dtype, planes: int, blocks: dict, **options):
  """`norm_gemm` with `fitting_blocks`' blocks."""
  return _dispatch(lambda interpret: norm_gemm(x_MI, kernel_IN, bias_N, dtype, planes,
                                               interpret=interpret, **blocks, **options))


def splits_for(i: int, n: int, block_n: int, block_k: int, programs: int) -> int:
  """The fewest input-width splits (powers of two that divide it) that give `linear_gemm`
  at least `programs` programs: N / block_n alone leaves most SMs idle where N is narrow."""
  s = 1
  while (n // block_n) * s < programs and i % (2 * s * block_k) == 0:
    s *= 2
  return s


def linear(x, kernel_IN, bias_N, dtype, *, block_n: int = 32, block_k: int = 64,
           num_warps: int = 4, num_stages: int = 6, programs: int = 128) -> jax.Array:
  """`layers.Linear`'s x @ W + b over x's last axis as `linear_gemm` (fp32 accumulation, one
  rounding), or as `Linear` computes it in jnp where the rows or widths do not fit the
  tiles (training batches, odd widths). The default tiling was the fastest of eleven for the
  action loop's six GEMMs on cold weights in one process (`experiments/bench_loop_gemm.py`,
  H200: 33.5 us a layer, XLA 38.6), though not in the next (39.7 against 36.7)."""
  lead, i = x.shape[:-1], x.shape[-1]
  x_MI = x.reshape(-1, i)
  blocks = fitting_blocks(x_MI, kernel_IN, 1, block_n, block_k)
  if blocks is None:
    return layers.affine(x, kernel_IN, bias_N, dtype)
  n = kernel_IN.shape[-1]
  splits = splits_for(i, n, blocks["block_n"], blocks["block_k"], programs)
  y = _dispatch(lambda interpret: linear_gemm(
      x_MI, kernel_IN, bias_N, dtype, splits=splits, num_warps=num_warps,
      num_stages=num_stages, interpret=interpret, **blocks))
  return y.reshape(*lead, n)

