"""The action layer's middle as one persistent kernel (`wam_jax.persistent`): from the
self-attention's key splits to the cross-attention's query, in five phases:

  0. o = the self-attention's key splits merged (when given as `Partials`)
  1. P_o = o @ W_o, split-K partials          3. P_q = h3 @ W_q, split-K partials
  2. x1 = x + gate * (sum P_o + b_o);          4. q = RMSNorm(sum P_q + b_q)
     h3 = norm3(x1)

XLA runs these as seven kernels (the merge's two, o GEMM, residual, norm3, cross q GEMM, q
norm: 18 us on an H200, session 32's trace, for 8.4 MB of weights). Each program loads its
W_o and W_q slabs at entry (unpipelined: `Tiling.stages` 1). Rounding follows `blocks.DiTBlock.attend_context`: each
projection rounded to bf16 before its bias (also bf16). Letters: M rows (batch x tokens),
D width, I the self-attention's width (heads x head dim).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from wam_jax import decode_attention, layers, persistent

Partials = decode_attention.Partials


@dataclasses.dataclass(frozen=True)
class Plan(persistent.Plan):
  """The grid and tilings (`plan_for`)."""

  o: persistent.Tiling
  q: persistent.Tiling


def plan_for(d: int, inner: int, programs: int = 128, num_warps: int = 4, per_sm: int = 1,
             **tiling) -> Plan:
  """wam-5b's 3072 -> 1024 and 1024 -> 1024 at 128 programs: 16 tiles x 8 splits each
  (64 columns; 32 x 4 at 32). `tiling`: `persistent.tiler`'s."""
  t = persistent.tiler(programs, **tiling)
  return Plan(programs, t(d, inner), t(d, d), num_warps=num_warps, per_sm=per_sm)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Weights:
  """One layer's middle parameters: kernels [I, N], biases [N], norm3's scale and bias [D],
  the cross-attention's q-norm scale [D], the modulation table [6, D] (row 2: the gate)."""

  o: jax.Array
  o_bias: jax.Array
  norm3_scale: jax.Array
  norm3_bias: jax.Array
  q: jax.Array
  q_bias: jax.Array
  q_scale: jax.Array
  table: jax.Array


def reference(x_MD, o, w: Weights, e0_M6D, eps: float, q_eps: float, dtype=jnp.bfloat16):
  """The middle in jnp, as `DiTBlock.attend_context` computes it around its cross-attention
  (o [M, I], or `Partials` merged first): (x1 [M, D] fp32, q [M, D] `dtype`, normed)."""
  w = persistent.values(w)
  if isinstance(o, Partials):
    o = o.merged(dtype).reshape(x_MD.shape[0], -1)
  gate = w.table[2].astype(jnp.float32) + e0_M6D[:, 2].astype(jnp.float32)
  x1 = x_MD.astype(jnp.float32) + layers.affine(o, w.o, w.o_bias, dtype).astype(
      jnp.float32) * gate
  h3 = layers.layer_norm(x1, eps) * w.norm3_scale + w.norm3_bias
  q = layers.affine(h3, w.q, w.q_bias, dtype)
  return x1, layers.rms_norm(q, w.q_scale, q_eps)


def supports(x_MD, w: Weights, plan: Plan) -> str | None:
  m, d = x_MD.shape
  if m < 16 or m & (m - 1) or m > 128:
    return f"{m} rows: a power of two from 16 to a decode step's 128 (Triton tiles)"
  for what, t in (("o", plan.o), ("cross q", plan.q)):
    why = t.check(what)
    if why:
      return why
  if w.o.shape[1] != d or w.q.shape != (d, d):
    return f"kernels {w.o.shape}, {w.q.shape} for width {d}"
  return None


def _x1(r, eps: float, programs: int):
  """2: x1 = x + gate * o-projection, h3 = norm3(x1)."""
  def body(row):
    gate = persistent.modulation(r, row, 2)
    x1 = r["x"][row, :] + persistent.projection(r["p_o"], r["o_bias"], row,
                                                 r["h3"].dtype) * gate
    h = layers.layer_norm(x1, eps) * r["norm3_scale"][...].astype(jnp.float32) + r[
        "norm3_bias"][...].astype(jnp.float32)
    r["x1"][row, :] = x1
    r["h3"][row, :] = h.astype(r["h3"].dtype)
  persistent.rows(r["x"].shape[0], programs, body)


def _q(r, q_eps: float, programs: int):
  """4: q = RMSNorm of the cross q projection, in fp32 from its bf16 rounding."""
  def body(row):
    y = persistent.projection(r["p_q"], r["q_bias"], row, r["q"].dtype)
    scale = r["q_scale"][...].astype(jnp.float32)
    r["q"][row, :] = layers.rms_norm(y, scale, q_eps).astype(r["q"].dtype)
  persistent.rows(r["x"].shape[0], programs, body)


def _phases(plan: Plan, eps: float, q_eps: float, merge: bool) -> list[persistent.Phase]:
  P, p = persistent.Phase, plan.programs
  first = [persistent.merge_phase("o", p)] if merge else []
  return first + [
      P(lambda r: persistent.gemm_partials(r["o"], r["w_o"], r["p_o"], plan.o, p,
                                           r.get("o_slabs")),
        lambda r: persistent.first_slab(r["w_o"], plan.o, p), name="o_slabs"),
      P(lambda r: _x1(r, eps, p)),
      P(lambda r: persistent.gemm_partials(r["h3"], r["w_q"], r["p_q"], plan.q, p,
                                           r.get("q_slabs")),
        lambda r: persistent.first_slab(r["w_q"], plan.q, p), name="q_slabs"),
      P(lambda r: _q(r, q_eps, p)),
  ]


def middle(x_MD, o, w: Weights, e0_M6D, eps: float, q_eps: float, plan: Plan | None = None,
           *, dtype=jnp.bfloat16, fused: bool = True, interpret: bool = False):
  """`reference` as one persistent kernel (or, `fused=False`, a kernel a phase), o [M, I] or
  `Partials`: (x1 [M, D] fp32, q [M, D] `dtype`, barrier timeouts over the programs: 0)."""
  m, d = x_MD.shape
  inner = w.o.shape[0]
  plan = plan or plan_for(d, inner)
  why = supports(x_MD, w, plan)
  if why:
    raise ValueError(f"action middle: {why}")
  o_in, outputs, merge = persistent.attention_input("o", o, m, dtype)
  # Vectors go in as they are (the kernel widens them): a cast here is a kernel of its own.
  inputs = dict(x=x_MD.astype(jnp.float32), **o_in, e0=e0_M6D, table=w.table,
                w_o=w.o.astype(dtype), o_bias=w.o_bias, norm3_scale=w.norm3_scale,
                norm3_bias=w.norm3_bias, w_q=w.q.astype(dtype), q_bias=w.q_bias,
                q_scale=w.q_scale)
  s = jax.ShapeDtypeStruct
  outputs.update(p_o=s((plan.o.splits, m, d), jnp.float32), x1=s((m, d), jnp.float32),
                 h3=s((m, d), dtype), p_q=s((plan.q.splits, m, d), jnp.float32),
                 q=s((m, d), dtype))
  outs, timeouts = persistent.call(_phases(plan, eps, q_eps, merge), inputs, outputs, plan,
                                   name="action_middle", fused=fused, interpret=interpret)
  return outs["x1"], outs["q"], timeouts


def apply(x_MD, o, w: Weights, e0_M6D, eps: float, q_eps: float, plan: Plan | None = None,
          dtype=jnp.bfloat16):
  """The fused kernel on CUDA, its phases interpreted elsewhere (CPU tests), `reference`
  where the shapes do not fit the tiles: (x1 [M, D] fp32, q [M, D] `dtype`)."""
  plan = plan or plan_for(x_MD.shape[1], w.o.shape[0])
  if supports(x_MD, w, plan):
    return reference(x_MD, o, w, e0_M6D, eps, q_eps, dtype)
  return persistent.on_device(lambda fused: middle(
      x_MD, o, w, e0_M6D, eps, q_eps, plan, dtype=dtype, fused=fused, interpret=not fused)[:2])
