"""Small building blocks shared by both experts: linear, norms, FFN, timestep embedding.

Precision follows Wan's reference (DESIGN §1): parameters are stored in `param_dtype`
(fp32), matmuls run in the compute dtype, and norms, modulation and the residual stream stay
fp32. Every parameter carries its logical axis names in the `logical` metadata field.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from wam_jax import axes

Init = jax.nn.initializers.Initializer


def param(rngs: nnx.Rngs, init: Init, shape: Sequence[int], names: Sequence[str | None],
          dtype=jnp.float32) -> nnx.Param:
  if len(names) != len(shape):
    raise ValueError(f"logical names {tuple(names)} do not match shape {tuple(shape)}")
  return nnx.Param(init(rngs.params(), tuple(shape), dtype), logical=tuple(names))


def modulation_init(dim: int) -> Init:
  """Wan initialises its modulation tables as randn / sqrt(dim)."""
  def init(key, shape, dtype=jnp.float32):
    return jax.random.normal(key, shape, dtype) / math.sqrt(dim)
  return init


# x, kernel [in, out], bias or None, compute dtype -> x @ kernel + bias: another GEMM for
# `Linear` to run (`wam_jax.row_gemm.linear`, for a decode step's few rows).
Gemm = Callable[[jax.Array, jax.Array, jax.Array | None, str], jax.Array]


def affine(x, kernel, bias, dtype, gemm: Gemm | None = None) -> jax.Array:
  """x @ kernel + bias in `dtype` (XLA's GEMM, or `gemm`)."""
  if gemm is not None:
    return gemm(x, kernel, bias, dtype)
  y = jnp.dot(x.astype(dtype), kernel.astype(dtype))
  return y if bias is None else y + bias.astype(dtype)


class Linear(nnx.Module):
  """y = x @ kernel + bias with kernel [in, out] (PyTorch's weight transposed)."""

  def __init__(self, din: int, dout: int, names: tuple[str | None, str | None], *,
               rngs: nnx.Rngs, dtype: str = "float32", bias: bool = True,
               kernel_init: Init = jax.nn.initializers.xavier_uniform()):
    self.kernel = param(rngs, kernel_init, (din, dout), names)
    self.bias = param(rngs, jax.nn.initializers.zeros, (dout,), names[1:]) if bias else None
    self.dtype = dtype

  def __call__(self, x: jax.Array, gemm: Gemm | None = None) -> jax.Array:
    return affine(x, self.kernel[...], None if self.bias is None else self.bias[...],
                  self.dtype, gemm)


class FusedLinear(nnx.Module):
  """Several `Linear`s of one input as one GEMM: x @ [W_1 | W_2 | ...], split after.

  A serving layout (`wam_jax.serving`): one wider GEMM instead of several narrow ones of the
  same activations — fewer launches and more output tiles for small token counts.
  """

  def __init__(self, parts: Sequence[Linear]):
    if len({p.dtype for p in parts}) != 1 or len({p.bias is None for p in parts}) != 1:
      raise ValueError("fused linears must share compute dtype and bias presence")
    cat = lambda vs: jnp.concatenate([v[...] for v in vs], axis=-1)
    meta = lambda v: {"logical": v.get_metadata()["logical"]} if "logical" in v.get_metadata() else {}
    self.kernel = nnx.Param(cat([p.kernel for p in parts]), **meta(parts[0].kernel))
    self.bias = (None if parts[0].bias is None else
                 nnx.Param(cat([p.bias for p in parts]), **meta(parts[0].bias)))
    self.sizes = tuple(p.kernel.shape[-1] for p in parts)
    self.dtype = parts[0].dtype

  def project(self, x: jax.Array, gemm: Gemm | None = None) -> jax.Array:
    """The joint output [..., sum(sizes)], unsplit."""
    return affine(x, self.kernel[...], None if self.bias is None else self.bias[...],
                  self.dtype, gemm)

  def __call__(self, x: jax.Array) -> tuple[jax.Array, ...]:
    y = self.project(x)
    edges = [sum(self.sizes[:i]) for i in range(len(self.sizes) + 1)]
    return tuple(y[..., a:b] for a, b in zip(edges[:-1], edges[1:]))


def compose(first: Linear, second: Linear | FusedLinear) -> Linear:
  """`second(first(x))` as one Linear: weight W1 W2 and bias b1 W2 + b2, formed once in
  fp32, in `second`'s compute dtype (`second` may carry a leading layer axis). Exact in real
  arithmetic; in floats it drops the rounding of first's output to the compute dtype. For a
  narrow input feeding wide projections: the proprio token is an 80 -> 3072 embedding of the
  state, and its cross-attention K/V read a 3072 x 6144 weight per layer for one token."""
  w1, w2 = (l.kernel[...].astype(jnp.float32) for l in (first, second))
  bias = jnp.zeros(w2.shape[:-2] + w2.shape[-1:], jnp.float32)
  if first.bias is not None:
    bias = bias + jnp.einsum("o,...oj->...j", first.bias[...].astype(jnp.float32), w2)
  if second.bias is not None:
    bias = bias + second.bias[...].astype(jnp.float32)
  dtype = jnp.dtype(second.dtype)
  logical = second.kernel.get_metadata().get("logical")
  meta = {} if logical is None else {"logical": (*logical[:-2], None, logical[-1])}
  out = Linear(w1.shape[0], w2.shape[-1], (None, None), rngs=nnx.Rngs(0), dtype=second.dtype)
  out.kernel = nnx.Param(jnp.einsum("io,...oj->...ij", w1, w2).astype(dtype), **meta)
  out.bias = nnx.Param(bias.astype(dtype), **({} if logical is None else
                                               {"logical": (*logical[:-2], logical[-1])}))
  return out


def layer_norm(x: jax.Array, eps: float) -> jax.Array:
  """LayerNorm without affine, in fp32."""
  x = x.astype(jnp.float32)
  mean = jnp.mean(x, axis=-1, keepdims=True)
  var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
  return (x - mean) * jax.lax.rsqrt(var + eps)


class LayerNorm(nnx.Module):
  """Affine LayerNorm (Wan's `norm3` before the ungated cross-attention)."""

  def __init__(self, dim: int, eps: float, *, rngs: nnx.Rngs):
    self.scale = param(rngs, jax.nn.initializers.ones, (dim,), (axes.EMBED,))
    self.bias = param(rngs, jax.nn.initializers.zeros, (dim,), (axes.EMBED,))
    self.eps = eps

  def __call__(self, x: jax.Array) -> jax.Array:
    return layer_norm(x, self.eps) * self.scale[...] + self.bias[...]


class RMSNorm(nnx.Module):
  """RMSNorm over the full width (Wan's qk-norm spans all heads), computed in fp32."""

  def __init__(self, dim: int, eps: float, *, rngs: nnx.Rngs, name: str = axes.EMBED):
    self.scale = param(rngs, jax.nn.initializers.ones, (dim,), (name,))
    self.eps = eps

  def __call__(self, x: jax.Array) -> jax.Array:
    return rms_norm(x, self.scale[...], self.eps)


def rms_norm(x: jax.Array, scale: jax.Array, eps) -> jax.Array:
  """RMSNorm over the last axis in fp32, back in x's dtype; `scale`, `eps` broadcast."""
  x32 = x.astype(jnp.float32)
  x32 = x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) + eps)
  return (x32 * scale).astype(x.dtype)


class RMSNormPair(nnx.Module):
  """Two RMSNorms of q|k columns of one fused GEMM, as one reduction over [..., 2, I] (a
  reshape of those columns): XLA gives each norm its own kernel. The scales are stacked
  once here — stacked per call, the stack is a kernel of its own in every loop step."""

  def __init__(self, norm_q: RMSNorm, norm_k: RMSNorm):
    # Axis -2, so a leading layer axis of stacked blocks stays first (serving.prepare).
    scale = jnp.stack([norm_q.scale[...], norm_k.scale[...]], axis=-2)
    logical = norm_q.scale.get_metadata().get("logical")
    meta = {} if logical is None else {"logical": (*logical[:-1], None, logical[-1])}
    self.scale = nnx.Param(scale, **meta)
    self.eps = ((norm_q.eps,), (norm_k.eps,))

  def __call__(self, qk: jax.Array) -> jax.Array:
    return rms_norm(qk, self.scale[...], jnp.array(self.eps))


def gelu_tanh(x: jax.Array) -> jax.Array:
  return jax.nn.gelu(x, approximate=True)


class MLP(nnx.Module):
  """Linear -> GELU(tanh) -> Linear, as Wan's FFN and its text/time embedders."""

  def __init__(self, din: int, dhidden: int, dout: int, names: tuple[str, str, str], *,
               rngs: nnx.Rngs, dtype: str, act=gelu_tanh,
               kernel_init: Init = jax.nn.initializers.xavier_uniform()):
    self.fc1 = Linear(din, dhidden, names[:2], rngs=rngs, dtype=dtype, kernel_init=kernel_init)
    self.fc2 = Linear(dhidden, dout, names[1:], rngs=rngs, dtype=dtype, kernel_init=kernel_init)
    self.act = act

  def __call__(self, x: jax.Array) -> jax.Array:
    return self.fc2(self.act(self.fc1(x)))


def sinusoidal(t: jax.Array, dim: int) -> jax.Array:
  """Wan's timestep embedding: [cos, sin] of t * 10000^(-i/half), t in [0, 1000]."""
  half = dim // 2
  freqs = jnp.power(10000.0, -jnp.arange(half, dtype=jnp.float32) / half)
  angles = t.astype(jnp.float32)[..., None] * freqs
  return jnp.concatenate([jnp.cos(angles), jnp.sin(angles)], axis=-1)


class TimeEmbedding(nnx.Module):
  """sigma -> (e, e0): Wan's time_embedding MLP (SiLU) and 6-way time_projection, fp32.

  Runs once per distinct sigma segment (a latent frame, or an action token): modulation is
  constant within a frame, so computing it per frame and broadcasting is exact and keeps the
  [B, L, 6, D] table out of memory.
  """

  def __init__(self, freq_dim: int, dim: int, *, rngs: nnx.Rngs):
    normal = jax.nn.initializers.normal(0.02)
    self.embed = MLP(freq_dim, dim, dim, (axes.VOCAB, axes.EMBED, axes.EMBED), rngs=rngs,
                     dtype="float32", act=jax.nn.silu, kernel_init=normal)
    self.project = Linear(dim, 6 * dim, (axes.EMBED, axes.MLP), rngs=rngs, dtype="float32",
                          kernel_init=normal)
    self.freq_dim = freq_dim
    self.dim = dim

  def __call__(self, sigma: jax.Array) -> tuple[jax.Array, jax.Array]:
    e = self.embed(sinusoidal(1000.0 * sigma, self.freq_dim))
    e0 = self.project(jax.nn.silu(e))
    return e, e0.reshape(*e0.shape[:-1], 6, self.dim)


def adaln(x_BLD: jax.Array, shift_BSD: jax.Array, scale_BSD: jax.Array, eps: float) -> jax.Array:
  """Modulated LayerNorm where each of S segments of L/S tokens shares one shift/scale."""
  b, l, d = x_BLD.shape
  s = shift_BSD.shape[1]
  x = layer_norm(x_BLD, eps).reshape(b, s, l // s, d)
  x = x * (1.0 + scale_BSD[:, :, None]) + shift_BSD[:, :, None]
  return x.reshape(b, l, d)


def gate(y_BLD: jax.Array, gate_BSD: jax.Array) -> jax.Array:
  """y * gate per segment, in fp32 (the residual stream's dtype)."""
  b, l, d = y_BLD.shape
  s = gate_BSD.shape[1]
  y = y_BLD.astype(jnp.float32).reshape(b, s, l // s, d) * gate_BSD[:, :, None]
  return y.reshape(b, l, d)
