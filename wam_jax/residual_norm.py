"""The action loop's residual adds and the LayerNorms after them, one Pallas kernel each.

At 32 tokens the action step is launch-bound (H100, session 8: ~500 kernels a step, ~2 us
each), and XLA writes the residual stream out in a kernel of its own before each norm that
reads it: a Triton normalization fusion has one output, and the stream is needed again
downstream. Per layer that is 2 kernels beyond the norms (deviceless count, H100 target).
Here the projection before the residual add runs as an explicit split-K GEMM (`partials`:
XLA's own choice at M = 32, split 8 or 16, but with the splits as an output axis) and one
kernel sums the splits, adds bias and gated residual, and writes both the new stream and its
norm: `y = x + g * (sum_j P_j + b)`, `h = LN(y) * a + c`. Three such kernels replace five
fusions per layer: after the o-projection (norm3, affine), after the cross-attention (adaLN
2), and after the FFN, where the next layer's adaLN 1 is the norm (the caller carries the
FFN's partials into the next layer). Timed at last (H200, session 28): `plan` no faster
(+0.1 to +1 ms), so `action_fused_residual` stays off by default.

Letters: J splits, M rows (batch x tokens), D width, I a GEMM's input width.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from wam_jax import layers


def partials(x_MI: jax.Array, kernel_ID: jax.Array, splits: int, dtype) -> jax.Array:
  """x @ kernel as `splits` partial products over slices of I: [J, M, D] fp32 (one batched
  GEMM: the split is a batch axis of both operands, no copy of either)."""
  m, i = x_MI.shape
  x_MJI = x_MI.astype(dtype).reshape(m, splits, i // splits)
  w_JID = kernel_ID.astype(dtype).reshape(splits, i // splits, kernel_ID.shape[-1])
  return jax.lax.dot_general(x_MJI, w_JID, (((2,), (1,)), ((1,), (0,))),
                             preferred_element_type=jnp.float32)


def splits_for(i: int, wanted: int) -> int:
  """The largest power of two <= `wanted` that divides I."""
  j = 1
  while j * 2 <= wanted and i % (j * 2) == 0:
    j *= 2
  return j


@dataclasses.dataclass(frozen=True)
class Rows:
  """A [D] vector per row: `base` [D] (a norm's scale), or row `k` of a table `base` [T, D]
  (a modulation table) plus, if `e0_M6D` is given, row `k` of the per-token time
  projection; `one` adds 1 (adaLN's 1 + scale). Tables are passed whole and their row picked
  by the kernel's block index: a sliced row would be a copy kernel of its own."""

  base: jax.Array
  k: int | None = None
  e0_M6D: jax.Array | None = None
  one: bool = False

  def value(self) -> jax.Array:
    """[M, D] or [D], fp32."""
    v = (self.base if self.k is None else self.base[self.k]).astype(jnp.float32)
    if self.e0_M6D is not None:
      v = v + self.e0_M6D[:, self.k].astype(jnp.float32)
    return v + 1.0 if self.one else v


def residual(p_JMD, bias_D, x_MD, gate: Rows | None) -> jax.Array:
  """x + g * (sum_j P_j + b) in jnp, fp32 [M, D]: the kernel's first half."""
  y = p_JMD.sum(0) + bias_D.astype(jnp.float32)
  return x_MD.astype(jnp.float32) + (y if gate is None else y * gate.value())


def reference(p_JMD, bias_D, x_MD, gate: Rows | None, scale: Rows, shift: Rows, eps: float,
              dtype):
  """The kernel's math in jnp: (y [M, D] fp32, h [M, D] `dtype`)."""
  y = residual(p_JMD, bias_D, x_MD, gate)
  return y, (layers.layer_norm(y, eps) * scale.value() + shift.value()).astype(dtype)


def supports(p_JMD) -> str | None:
  j, _, d = p_JMD.shape
  pow2 = lambda n: n >= 1 and n & (n - 1) == 0
  if not (pow2(j) and pow2(d) and d >= 16):
    return f"splits {j} and width {d} must be powers of two (width >= 16): Triton tiles"
  return None


def _kernel(*refs, gated, rows, eps):
  """One row: sum the splits, add bias and the (gated) residual, LayerNorm, modulate."""
  p_ref, bias_ref, x_ref, *refs, y_ref, h_ref = refs
  it = iter(refs)

  def value(spec):  # spec: (has_e0, one) for a Rows argument, in the order of `rows`
    v = next(it)[...].astype(jnp.float32)
    if spec[0]:
      v = v + next(it)[...]
    return v + 1.0 if spec[1] else v

  acc_D = jnp.sum(p_ref[...], axis=0) + bias_ref[...].astype(jnp.float32)
  if gated:
    acc_D = acc_D * value(rows[0])
  y_D = x_ref[...].astype(jnp.float32) + acc_D
  d = y_D.shape[0]
  mean = jnp.sum(y_D) / d
  c_D = y_D - mean
  n_D = c_D * jax.lax.rsqrt(jnp.sum(c_D * c_D) / d + eps)
  scale_D = value(rows[-2])
  shift_D = value(rows[-1])
  y_ref[...] = y_D
  h_ref[...] = (n_D * scale_D + shift_D).astype(h_ref.dtype)


def residual_norm(p_JMD, bias_D, x_MD, gate: Rows | None, scale: Rows, shift: Rows, eps: float,
                  dtype, *, num_warps: int = 4, interpret: bool = False):
  """`reference` as one kernel, one program per row: (y [M, D] fp32, h [M, D] `dtype`)."""
  why = supports(p_JMD)
  if why:
    raise ValueError(f"residual_norm: {why}")
  j, m, d = p_JMD.shape
  vec = pl.BlockSpec((d,), lambda i: (0,))
  row = pl.BlockSpec((None, d), lambda i: (i, 0))
  in_specs = [pl.BlockSpec((j, None, d), lambda i: (0, i, 0)), vec, row]
  args = [p_JMD, bias_D, x_MD.astype(jnp.float32)]
  specs = []
  for r in ([gate] if gate is not None else []) + [scale, shift]:
    in_specs.append(vec if r.k is None else pl.BlockSpec((None, d), lambda i, k=r.k: (k, 0)))
    args.append(r.base)
    if r.e0_M6D is not None:
      in_specs.append(pl.BlockSpec((None, None, d), lambda i, k=r.k: (i, k, 0)))
      args.append(r.e0_M6D.astype(jnp.float32))
    specs.append((r.e0_M6D is not None, r.one))
  kernel = functools.partial(_kernel, gated=gate is not None, rows=tuple(specs), eps=eps)
  return pl.pallas_call(
      kernel, grid=(m,), in_specs=in_specs, out_specs=[row, row],
      out_shape=[jax.ShapeDtypeStruct((m, d), jnp.float32), jax.ShapeDtypeStruct((m, d), dtype)],
      interpret=interpret, name="residual_norm",
      compiler_params=plgpu.CompilerParams(num_warps=num_warps),
  )(*args)


def apply(p_JMD, bias_D, x_MD, gate: Rows | None, scale: Rows, shift: Rows, eps: float, dtype):
  """The Triton kernel on CUDA, interpreted elsewhere (CPU tests); jnp where the shapes do
  not fit Triton's tiles."""
  if supports(p_JMD):
    return reference(p_JMD, bias_D, x_MD, gate, scale, shift, eps, dtype)
  run = lambda interpret: residual_norm(p_JMD, bias_D, x_MD, gate, scale, shift, eps, dtype,
                                        interpret=interpret)
  return jax.lax.platform_dependent(cuda=lambda: run(False), default=lambda: run(True))
