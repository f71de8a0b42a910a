"""The action loop's FFN up-projection and the GELU after it as one Pallas (Triton) kernel.

At 32 tokens XLA runs x @ W1 as a split-K GEMM (4 splits on the H100 target) and the split
sum, bias and GELU as a kernel of its own: 30 kernels per action step, 0.61 ms of a
10-step chunk (H100, session 8: 2.0 us each). The splits exist for parallelism, not for
bytes: 4 programs per output tile keep more SMs streaming the 8 MB weight. Here the tiles
are narrow instead (`block_n` 32: 128 programs for N = 4096), each program streams its
[I, block_n] weight slab through the whole input width with pipelined loads, and bias and
GELU are applied in registers before the one store. Inference only (no backward).

Letters: M rows (batch x tokens), I input width, N output width.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from wam_jax import decode_attention, layers


def reference(x_MI: jax.Array, kernel_IN: jax.Array, bias_N: jax.Array | None, dtype
              ) -> jax.Array:
  """The kernel's math in jnp: GELU(x @ W + b), accumulated and activated in fp32."""
  y = jnp.dot(x_MI.astype(dtype), kernel_IN.astype(dtype), preferred_element_type=jnp.float32)
  if bias_N is not None:
    y = y + bias_N.astype(jnp.float32)
  return layers.gelu_tanh(y).astype(dtype)


def supports(x_MI, kernel_IN, block_n: int, block_k: int) -> str | None:
  """None if the kernel takes these shapes, else why not (callers fall back to XLA)."""
  (m, i), (i_w, n) = x_MI.shape, kernel_IN.shape
  pow2 = lambda v: v >= 16 and v & (v - 1) == 0
  if i != i_w:
    return f"input width {i} against a kernel of {i_w} rows"
  if not (pow2(m) and pow2(block_n) and pow2(block_k)):
    return f"rows {m}, block_n {block_n} and block_k {block_k} must be powers of two >= 16"
  if m > 128:  # each program holds all rows' [M, block_n] fp32 accumulator in registers
    return f"{m} rows: more than a decode step's 128 (XLA tiles a GEMM that tall well)"
  if n % block_n or i % block_k:
    return f"widths {i} -> {n} are not multiples of blocks {block_k} -> {block_n}"
  return None


def _kernel(x_ref, w_ref, b_ref, o_ref, *, block_k: int):
  """One [M, block_n] output tile: the input width in `block_k` steps, then bias and GELU."""
  m, i = x_ref.shape

  def step(k, acc_MN):
    x_MK = x_ref[:, pl.ds(k * block_k, block_k)]
    w_KN = w_ref[pl.ds(k * block_k, block_k), :]
    return acc_MN + jnp.dot(x_MK, w_KN, preferred_element_type=jnp.float32)

  acc_MN = jax.lax.fori_loop(0, i // block_k, step,
                             jnp.zeros((m, o_ref.shape[-1]), jnp.float32))
  if b_ref is not None:
    acc_MN = acc_MN + b_ref[...].astype(jnp.float32)[None]
  o_ref[...] = layers.gelu_tanh(acc_MN).astype(o_ref.dtype)


def gelu_gemm(x_MI, kernel_IN, bias_N, dtype, *, block_n: int = 32, block_k: int = 128,
              num_warps: int = 4, num_stages: int = 3, interpret: bool = False) -> jax.Array:
  """`reference` as one kernel, one program per `block_n` output columns: [M, N] `dtype`."""
  why = supports(x_MI, kernel_IN, block_n, block_k)
  if why:
    raise ValueError(f"gelu_gemm: {why}")
  (m, i), n = x_MI.shape, kernel_IN.shape[-1]
  in_specs = [pl.BlockSpec((m, i), lambda j: (0, 0)),
              pl.BlockSpec((i, block_n), lambda j: (0, j))]
  args = [x_MI.astype(dtype), kernel_IN.astype(dtype)]
  if bias_N is not None:
    in_specs.append(pl.BlockSpec((block_n,), lambda j: (j,)))
    args.append(bias_N)
  body = functools.partial(_kernel, block_k=block_k)
  kernel = body if bias_N is not None else lambda x, w, o: body(x, w, None, o)
  return pl.pallas_call(
      kernel, grid=(n // block_n,), in_specs=in_specs,
      out_specs=pl.BlockSpec((m, block_n), lambda j: (0, j)),
      out_shape=jax.ShapeDtypeStruct((m, n), dtype), interpret=interpret, name="gelu_gemm",
      compiler_params=plgpu.CompilerParams(num_warps=num_warps, num_stages=num_stages),
  )(*args)


def tile(n: int, most: int) -> int:
  """The largest power-of-two block from 16 to `most` (<= 128) dividing n (16 if none does:
  `supports` then refuses it)."""
  return decode_attention.key_block(n, most) or 16


def apply(x_MI, kernel_IN, bias_N, dtype, *, block_n: int = 32, block_k: int = 128,
          **options) -> jax.Array:
  """The Triton kernel on CUDA, interpreted elsewhere (CPU tests); jnp where the shapes do
  not fit Triton's tiles. Blocks shrink to what divides the widths."""
  (_, i), n = x_MI.shape, kernel_IN.shape[-1]
  blocks = dict(block_n=tile(n, block_n), block_k=tile(i, block_k), **options)
  if supports(x_MI, kernel_IN, blocks["block_n"], blocks["block_k"]):
    return reference(x_MI, kernel_IN, bias_N, dtype)
  run = lambda interpret: gelu_gemm(x_MI, kernel_IN, bias_N, dtype, interpret=interpret,
                                    **blocks)
  return jax.lax.platform_dependent(cuda=lambda: run(False), default=lambda: run(True))
