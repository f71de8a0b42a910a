"""The action layer's head as one persistent kernel (`wam_jax.persistent`): adaLN 1, the
fused q|k|v projection and the q and k RMSNorms, in three phases:

  0. h1 = adaLN 1 of the stream x          1. y = h1 @ W_qkv + b  (all three planes)
                  2. y's q and k planes RMSNormed in place

XLA runs these as three kernels (the adaLN, the GEMM with its bias, the joint q/k norm:
deviceless H100 compile of `wam-5b-serve`), the GEMM's weights (18.9 MB for wam-5b) loaded
only once the adaLN's kernel has ended. Here, unpipelined (`Tiling.stages` 1), each
program issues its first slab's loads at entry, under the adaLN phase and its barrier. The output is the q|k|v GEMM's own layout [M,
3 I], q and k normed, unrotated: the Pallas decode kernel reads its planes where they lie and
rotates them on chip. Rounding follows `Attention.query_key_value`: the adaLN output and the
projection (before its bias) rounded to bf16, each norm in fp32 from the bf16 projection.
Letters: M rows (batch x tokens), D width, I the self-attention's width (heads x head dim).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from wam_jax import layers, persistent


@dataclasses.dataclass(frozen=True)
class Plan(persistent.Plan):
  """The grid and the GEMM's tiling (`plan_for`)."""

  qkv: persistent.Tiling


def plan_for(d: int, inner: int, programs: int = 128, num_warps: int = 4, per_sm: int = 1,
             **tiling) -> Plan:
  """wam-5b's 1024 -> 9216 at 128 programs: 144 tiles of 64 columns (288 of 32), unsplit
  (1-2 a program; a K-split would add fp32 partials of the whole width to the norm
  phase). `tiling`: `persistent.tiler`'s."""
  t = persistent.tiler(programs, **tiling)
  return Plan(programs, t(3 * inner, d, split=False), num_warps=num_warps, per_sm=per_sm)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Weights:
  """One layer's head parameters: the q|k|v kernel [D, 3 I] and bias [3 I], the q and k norm
  scales [2, I], the modulation table [6, D] (rows 0-1: adaLN 1's shift and scale)."""

  qkv: jax.Array
  qkv_bias: jax.Array
  qk_scale: jax.Array
  table: jax.Array


def reference(x_MD, w: Weights, e0_M6D, eps: float, qk_eps: tuple[float, float],
              dtype=jnp.bfloat16) -> jax.Array:
  """The head in jnp, as `DiTBlock.qkv` computes it before the rotation: y [M, 3 I]
  `dtype`, its q and k planes normed."""
  w = persistent.values(w)
  m, d = x_MD.shape
  mod = lambda k: (w.table[k] + e0_M6D[:, k].astype(jnp.float32))[None]  # [1, M, D]
  h = layers.adaln(x_MD[None].astype(jnp.float32), mod(0), mod(1), eps)
  y = layers.affine(h[0], w.qkv, w.qkv_bias, dtype)
  inner = w.qk_scale.shape[-1]
  qk = jnp.stack([layers.rms_norm(y[:, g * inner:(g + 1) * inner], w.qk_scale[g], qk_eps[g])
                  for g in range(2)], axis=1)
  return jnp.concatenate([qk.reshape(m, 2 * inner), y[:, 2 * inner:]], axis=1)


def supports(x_MD, w: Weights, plan: Plan) -> str | None:
  m, d = x_MD.shape
  if m < 16 or m & (m - 1) or m > 128:
    return f"{m} rows: a power of two from 16 to a decode step's 128 (Triton tiles)"
  if d & (d - 1):
    return f"width {d}: a power of two (a row is one Triton block)"
  why = plan.qkv.check("q|k|v")
  if why:
    return why
  inner = w.qk_scale.shape[-1]
  if w.qkv.shape != (d, 3 * inner) or w.qk_scale.shape != (2, inner):
    return f"kernel {w.qkv.shape}, norm scales {w.qk_scale.shape} for width {d}"
  return None


def _adaln(r, eps: float, programs: int):
  """0: h1 = adaLN 1 of x."""
  def body(row):
    mod = lambda k: persistent.modulation(r, row, k)
    h = layers.layer_norm(r["x"][row, :], eps) * (1.0 + mod(1)) + mod(0)
    r["h1"][row, :] = h.astype(r["h1"].dtype)
  persistent.rows(r["x"].shape[0], programs, body)


def _qkv(r, plan: Plan):
  """1: y = h1 @ W_qkv + b, each tile rounded as `layers.affine` rounds it."""
  t = plan.qkv

  def store(item, col, split, acc):
    cols = pl.ds(col * t.block_n, t.block_n)
    r["y"][:, cols] = persistent.round_bias(acc, r["qkv_bias"][cols], r["y"].dtype).astype(
        r["y"].dtype)
  persistent.gemm(r["h1"], r["qkv"], t, plan.programs, store, r.get("qkv_slabs"))


def _norms(r, qk_eps: tuple[float, float], programs: int):
  """2: y's q and k planes RMSNormed, a row a program, in power-of-two chunks (3072 is no
  Triton block)."""
  inner = r["qk_scale"].shape[-1]
  chunk = inner & -inner
  for_chunks = lambda g: [pl.ds(g * inner + c * chunk, chunk) for c in range(inner // chunk)]

  def body(row):
    for g in range(2):
      parts = [r["y"][row, cols].astype(jnp.float32) for cols in for_chunks(g)]
      mean_sq = sum(jnp.sum(p * p) for p in parts) / inner
      inv = jax.lax.rsqrt(mean_sq + qk_eps[g])
      for c, (cols, p) in enumerate(zip(for_chunks(g), parts)):
        scale = r["qk_scale"][g, pl.ds(c * chunk, chunk)].astype(jnp.float32)
        r["y"][row, cols] = (p * inv * scale).astype(r["y"].dtype)
  persistent.rows(r["x"].shape[0], programs, body)


def _phases(plan: Plan, eps: float, qk_eps: tuple[float, float]) -> list[persistent.Phase]:
  P, p = persistent.Phase, plan.programs
  return [
      P(lambda r: _adaln(r, eps, p)),
      P(lambda r: _qkv(r, plan), lambda r: persistent.first_slab(r["qkv"], plan.qkv, p),
        name="qkv_slabs"),
      P(lambda r: _norms(r, qk_eps, p)),
  ]


def head(x_MD, w: Weights, e0_M6D, eps: float, qk_eps: tuple[float, float],
         plan: Plan | None = None, *, dtype=jnp.bfloat16, fused: bool = True,
         interpret: bool = False):
  """`reference` as one persistent kernel (or, `fused=False`, a kernel a phase): (y [M, 3 I]
  `dtype`, barrier timeouts over the programs: 0)."""
  m, d = x_MD.shape
  inner = w.qk_scale.shape[-1]
  plan = plan or plan_for(d, inner)
  why = supports(x_MD, w, plan)
  if why:
    raise ValueError(f"action head: {why}")
  # Vectors go in as they are (the kernel widens them): a cast here is a kernel of its own.
  inputs = dict(x=x_MD.astype(jnp.float32), e0=e0_M6D, table=w.table,
                qkv=w.qkv.astype(dtype), qkv_bias=w.qkv_bias, qk_scale=w.qk_scale)
  s = jax.ShapeDtypeStruct
  outputs = dict(h1=s((m, d), dtype), y=s((m, 3 * inner), dtype))
  outs, timeouts = persistent.call(_phases(plan, eps, qk_eps), inputs, outputs, plan,
                                   name="action_head", fused=fused, interpret=interpret)
  return outs["y"], timeouts


def apply(x_MD, w: Weights, e0_M6D, eps: float, qk_eps: tuple[float, float],
          plan: Plan | None = None, dtype=jnp.bfloat16) -> jax.Array:
  """The fused kernel on CUDA, its phases interpreted elsewhere (CPU tests), `reference`
  where the shapes do not fit the tiles: y [M, 3 I] `dtype`."""
  plan = plan or plan_for(x_MD.shape[1], w.qk_scale.shape[-1])
  if supports(x_MD, w, plan):
    return reference(x_MD, w, e0_M6D, eps, qk_eps, dtype)
  return persistent.on_device(lambda fused: head(
      x_MD, w, e0_M6D, eps, qk_eps, plan, dtype=dtype, fused=fused, interpret=not fused)[0])
