"""The Wan block recipe, and the coupled MoT block built from two of them.

Each expert block: 6-way adaLN (per segment, fp32) -> self-attention with qk RMSNorm over
the full width and 3D RoPE -> gated residual -> affine LayerNorm -> ungated cross-attention
-> adaLN -> GELU-tanh FFN -> gated residual. In the MoT block both experts compute their
own q/k/v, one directed attention runs over the concatenation (concatenate-attend-split),
and each expert continues with its own o-projection, cross-attention and FFN.

Letters: B batch, L tokens, S segments (frames or tokens sharing a sigma), C context tokens,
D width, H heads, K head dim, F FFN width.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping

import numpy as np
import jax
import jax.numpy as jnp
from flax import nnx

from wam_jax import (action_head, action_middle, action_tail, attention, axes,
                     decode_attention, l2_prefetch, layers, persistent, residual_norm, rope,
                     row_gemm, tma_ffn)
from wam_jax.configs import ModelConfig

ACT = (axes.BATCH, axes.SEQ, axes.EMBED)
HEADS = (axes.BATCH, axes.SEQ, axes.HEADS, axes.HEAD_DIM)
# The action kernels' vectors (`action_head`'s table, `action_middle`'s, `action_tail`'s),
# by path in a `DiTBlock`: what `DiTBlock.pack_vectors` packs into one buffer a layer.
KERNEL_VECTORS = ("modulation", "self_attn/o/bias", "norm3/scale", "norm3/bias",
                  "cross_attn/q/bias", "cross_attn/norm_q/scale", "cross_attn/o/bias",
                  "ffn/fc1/bias", "ffn/fc2/bias")
VECTOR_ALIGN = 64  # elements: each packed vector starts 256-byte aligned
# The vectors the other action-loop kernels read as leaves, by config flag (paths in a
# `DiTBlock`): handed to a custom call, a slice of the Planner's stacks is a copy kernel of
# its own, so `inference.Planner` keeps these whole while their kernel is on.
KERNEL_READS = {
    "action_fused_residual": ("modulation", "self_attn/o/bias", "cross_attn/o/bias",
                              "ffn/fc2/bias", "norm3/scale", "norm3/bias"),  # residual_norm
    "action_gelu_kernel": ("ffn/fc1/bias",),  # row_gemm.gelu
    "action_norm_kernel": ("cross_attn/q/bias", "cross_attn/norm_q/scale"),  # row_gemm.norm
    "action_ffn_kernel": ("ffn/fc1/bias",),  # tma_ffn
}


class Attention(nnx.Module):
  """q/k/v/o projections with full-width qk RMSNorm (Wan's `self_attn` / `cross_attn`).

  `fuse_qkv` / `fuse_kv` switch to the serving layout (one GEMM for projections that share
  their input, and one reduction for the q and k norms of that GEMM); the math is unchanged.
  """

  def __init__(self, dim: int, inner: int, head_dim: int, eps: float, *, rngs: nnx.Rngs,
               dtype: str):
    names = (axes.EMBED, axes.HEADS)
    self.q = layers.Linear(dim, inner, names, rngs=rngs, dtype=dtype)
    self.k = layers.Linear(dim, inner, names, rngs=rngs, dtype=dtype)
    self.v = layers.Linear(dim, inner, names, rngs=rngs, dtype=dtype)
    self.o = layers.Linear(inner, dim, (axes.HEADS, axes.EMBED), rngs=rngs, dtype=dtype)
    self.norm_q = layers.RMSNorm(inner, eps, rngs=rngs, name=axes.HEADS)
    self.norm_k = layers.RMSNorm(inner, eps, rngs=rngs, name=axes.HEADS)
    self.qkv: layers.FusedLinear | None = nnx.data(None)  # set by fuse_qkv
    self.norm_qk: layers.RMSNormPair | None = nnx.data(None)  # set by fuse_qkv
    self.kv: layers.FusedLinear | None = nnx.data(None)  # set by fuse_kv
    self.kv_of_input: layers.Linear | None = nnx.data(None)  # set by fold_input
    self.head_dim = head_dim

  def fuse_qkv(self):
    """Self-attention: q, k and v of the same tokens as one GEMM."""
    self.qkv, self.q, self.k, self.v = layers.FusedLinear([self.q, self.k, self.v]), None, None, None
    self.norm_qk, self.norm_q, self.norm_k = layers.RMSNormPair(self.norm_q, self.norm_k), None, None

  def fuse_kv(self):
    """Cross-attention: k and v of the context as one GEMM (q reads other tokens)."""
    self.kv, self.k, self.v = layers.FusedLinear([self.k, self.v]), None, None

  def fold_input(self, embed: layers.Linear):
    """k|v of `embed`'s output straight from its input (`layers.compose`; after fuse_kv)."""
    self.kv_of_input = layers.compose(embed, self.kv)

  def key_value_of_input(self, x_BLE: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`key_value(embed(x))` through the folded projection (`fold_input`)."""
    return self.joint_key_value_heads(self.kv_of_input(x_BLE))

  def _heads(self, x_BLI: jax.Array) -> jax.Array:
    b, l, _ = x_BLI.shape
    return axes.constrain(x_BLI.reshape(b, l, -1, self.head_dim), HEADS)

  def query(self, x_BLD: jax.Array, gemm: layers.Gemm | None = None) -> jax.Array:
    return self._heads(self.norm_q(self.q(x_BLD, gemm)))

  def key_value(self, x_BLD: jax.Array) -> tuple[jax.Array, jax.Array]:
    if self.kv is None and self.k is None:
      raise ValueError("this cross-attention's k|v projection was moved into the model's "
                       "`action_context_kv` (serving layout): pass its output to "
                       "joint_key_value_heads")
    k, v = self.kv(x_BLD) if self.kv is not None else (self.k(x_BLD), self.v(x_BLD))
    return self.key_value_heads(k, v)

  def key_value_heads(self, k_BLI: jax.Array, v_BLI: jax.Array):
    """Projected k and v [B, L, I] -> [B, L, H, K] each, k normed."""
    return self._heads(self.norm_k(k_BLI)), self._heads(v_BLI)

  def joint_key_value_heads(self, kv_BLJ: jax.Array):
    """`key_value_heads` of one k|v projection's output [B, L, 2I] (k first)."""
    return self.key_value_heads(*jnp.split(kv_BLJ, 2, axis=-1))

  def query_key_value(self, x_BLD: jax.Array, joint: bool = False,
                      gemm: layers.Gemm | None = None):
    """Self-attention q, k, v [B, L, H, K], q and k normed.

    `joint`: (qk [B, L, 2, H, K], v) — q and k as one array, and v as a
    `decode_attention.plane` of the fused GEMM's own output (no copy of its v columns), or
    an array when unfused — for a kernel that reads its operands where they lie.
    """
    b, l, _ = x_BLD.shape
    if self.qkv is None:
      q, k, v = self.q(x_BLD, gemm), self.k(x_BLD, gemm), self.v(x_BLD, gemm)
      if not joint:
        return self._heads(self.norm_q(q)), self._heads(self.norm_k(k)), self._heads(v)
      qk = jnp.stack([self.norm_q(q), self.norm_k(k)], axis=2)
      return qk.reshape(b, l, 2, -1, self.head_dim), self._heads(v)
    y = self.qkv.project(x_BLD, gemm)
    inner = self.qkv.sizes[0]
    qk = self.norm_qk(y[..., :2 * inner].reshape(b, l, 2, inner))
    if joint:
      return (qk.reshape(b, l, 2, -1, self.head_dim),
              (y.reshape(b, l, 3, -1, self.head_dim), 2))
    return self._heads(qk[:, :, 0]), self._heads(qk[:, :, 1]), self._heads(y[..., 2 * inner:])

  def out(self, o_BLHK: jax.Array, gemm: layers.Gemm | None = None) -> jax.Array:
    b, l = o_BLHK.shape[:2]
    return self.o(o_BLHK.reshape(b, l, -1), gemm)


class DiTBlock(nnx.Module):
  """One expert's half of a MoT block (Wan's `WanAttentionBlock` at width `dim`)."""

  def __init__(self, dim: int, ffn_dim: int, attn_dim: int, head_dim: int, eps: float, *,
               rngs: nnx.Rngs, dtype: str):
    self.modulation = layers.param(rngs, layers.modulation_init(dim), (6, dim),
                                   (None, axes.EMBED))
    self.self_attn = Attention(dim, attn_dim, head_dim, eps, rngs=rngs, dtype=dtype)
    self.norm3 = layers.LayerNorm(dim, eps, rngs=rngs)
    self.cross_attn = Attention(dim, dim, head_dim, eps, rngs=rngs, dtype=dtype)
    self.ffn = layers.MLP(dim, ffn_dim, dim, (axes.EMBED, axes.MLP, axes.EMBED), rngs=rngs,
                          dtype=dtype)
    self.eps = eps

  def fuse(self):
    """Serving layout (`wam_jax.serving`): fused self-attention q|k|v, cross-attention k|v."""
    self.self_attn.fuse_qkv()
    self.cross_attn.fuse_kv()

  def mod(self, e0_BS6D: jax.Array) -> tuple[jax.Array, ...]:
    """shift1, scale1, gate1, shift2, scale2, gate2, each [B, S, D], fp32."""
    table = self.modulation[...][None, None] + e0_BS6D.astype(jnp.float32)
    return tuple(table[:, :, i] for i in range(6))

  def qkv(self, x_BLD, mod, cos, sin):
    """Self-attention q, k, v [B, L, H, K]; q and k normed then rotated."""
    q, k, v = self.self_attn.query_key_value(layers.adaln(x_BLD, mod[0], mod[1], self.eps))
    return rope.apply(q, cos, sin), rope.apply(k, cos, sin), v

  def context_kv(self, ctx_BCD: jax.Array) -> tuple[jax.Array, jax.Array]:
    return self.cross_attn.key_value(ctx_BCD)

  def attend_context(self, x_BLD, o_BLHK, mod, ctx_k, ctx_v, ctx_len, implementation=None,
                     decode=None, gemms: Mapping[str, layers.Gemm] | None = None):
    """`finish` up to the cross-attention core: (the stream after the self-attention's gated
    residual, the cross-attention's output [B, L, H, K])."""
    g = (gemms or {}).get
    x = x_BLD + layers.gate(self.self_attn.out(o_BLHK, g("o")), mod[2])
    q = self.cross_attn.query(self.norm3(x), g("cross_q"))
    return x, attention.cross_attention(q, ctx_k, ctx_v, ctx_len, implementation, decode)

  def _vector(self, path: str) -> nnx.Variable | None:
    return functools.reduce(getattr, path.split("/"), self)

  def pack_vectors(self):
    """Serving layout with the action kernels: `KERNEL_VECTORS` (those present) copied into
    one flat fp32 buffer, `kernel_vectors` (the originals stay, for XLA's readers), so
    that the kernels' vectors are one buffer of the call a layer instead of nine."""
    parts = []
    for path in KERNEL_VECTORS:
      v = self._vector(path)
      if v is not None:
        flat = jnp.ravel(v[...]).astype(jnp.float32)
        parts.append(jnp.pad(flat, (0, -flat.size % VECTOR_ALIGN)))
    self.kernel_vectors = nnx.Param(jnp.concatenate(parts))

  def packed_vectors(self) -> dict[str, persistent.Packed]:
    """`KERNEL_VECTORS` by path as views into `kernel_vectors` ({} if not packed)."""
    flat = getattr(self, "kernel_vectors", None)
    if flat is None:
      return {}
    buffer, out, offset = flat[...], {}, 0  # one array: `persistent.call` passes it once
    for path in KERNEL_VECTORS:
      v = self._vector(path)
      if v is not None:
        x = v[...]
        out[path] = persistent.Packed(buffer, offset, tuple(x.shape), x.dtype)
        offset += -(-x.size // VECTOR_ALIGN) * VECTOR_ALIGN
    if offset != buffer.shape[0]:
      raise ValueError(f"kernel_vectors holds {buffer.shape[0]} elements, the block's vectors "
                       f"{offset}: pack_vectors again after changing them")
    return out

  def _kernel_vector(self, packed: dict, path: str, lin: layers.Linear | None = None):
    """A kernel's vector: its packed view, else the leaf (a Linear's bias: zeros if none)."""
    if path in packed:
      return packed[path]
    return _bias(lin, lin.kernel.shape[-1]) if lin is not None else self._vector(path)[...]

  def tail_weights(self) -> action_tail.Weights:
    """The weights of `finish` after the cross-attention core, for `action_tail`."""
    o, fc1, fc2 = self.cross_attn.o, self.ffn.fc1, self.ffn.fc2
    vec = functools.partial(self._kernel_vector, self.packed_vectors())
    return action_tail.Weights(o.kernel[...], vec("cross_attn/o/bias", o), fc1.kernel[...],
                               vec("ffn/fc1/bias", fc1), fc2.kernel[...],
                               vec("ffn/fc2/bias", fc2), vec("modulation"))

  def head_weights(self) -> action_head.Weights:
    """The weights of `qkv` before the rotation, for `action_head` (serving layout: fused
    q|k|v and joint q/k norms)."""
    qkv = self.self_attn.qkv
    return action_head.Weights(qkv.kernel[...], _bias(qkv, qkv.kernel.shape[-1]),
                               self.self_attn.norm_qk.scale[...],
                               self._kernel_vector(self.packed_vectors(), "modulation"))

  def middle_weights(self) -> action_middle.Weights:
    """The weights of `attend_context` around its cross-attention core, for
    `action_middle`."""
    o, q = self.self_attn.o, self.cross_attn.q
    vec = functools.partial(self._kernel_vector, self.packed_vectors())
    return action_middle.Weights(o.kernel[...], vec("self_attn/o/bias", o), vec("norm3/scale"),
                                 vec("norm3/bias"), q.kernel[...], vec("cross_attn/q/bias", q),
                                 vec("cross_attn/norm_q/scale"), vec("modulation"))

  def finish(self, x_BLD, o_BLHK, mod, ctx_k, ctx_v, ctx_len, implementation=None,
             decode=None, gemms: Mapping[str, layers.Gemm] | None = None,
             ffn_kernel: bool = False, prefetch: tuple[jax.Array, ...] = ()):
    """Everything after the self-attention core: o-proj, cross-attention, FFN (`decode`: the
    Pallas cross-attention's kernel settings; `gemms`: other GEMMs by `ACTION_GEMMS` name;
    `ffn_kernel`: the FFN as one Mosaic GPU kernel, `tma_ffn`; `prefetch`: weights pulled
    into L2 before the FFN, `l2_prefetch`: its input is a kernel's output anyway, where the
    cross-attention's would split the fusion of its merge)."""
    g = (gemms or {}).get
    x, c = self.attend_context(x_BLD, o_BLHK, mod, ctx_k, ctx_v, ctx_len, implementation,
                               decode, gemms)
    x = x + self.cross_attn.out(c, g("cross_o")).astype(jnp.float32)
    h = layers.adaln(x, mod[3], mod[4], self.eps)
    if prefetch:  # on the compute-dtype rows the FFN reads: the adaLN fusion writes them
      h = l2_prefetch.prefetch(h.astype(self.ffn.fc1.dtype), *prefetch)
    if ffn_kernel and (y := self.ffn_kernel(h)) is not None:
      return axes.constrain(x + layers.gate(y, mod[5]), ACT)
    h = self.ffn.fc1(h, g("ffn_up"))
    h = axes.constrain(layers.gelu_tanh(h), (axes.BATCH, axes.SEQ, axes.MLP))
    x = x + layers.gate(self.ffn.fc2(h, g("ffn_down")), mod[5])
    return axes.constrain(x, ACT)

  def qkv_weights(self) -> tuple[jax.Array, ...]:
    """The q|k|v projection's matrices (one fused, or q, k and v)."""
    a = self.self_attn
    return tuple(lin.kernel[...] for lin in ((a.qkv,) if a.qkv is not None else (a.q, a.k, a.v)))

  def later_weights(self) -> tuple[jax.Array, ...]:
    """The matrices a layer reads after its q|k|v GEMM, in order (what `l2_prefetch` pulls
    in under the self-attention)."""
    return tuple(lin.kernel[...] for lin in (self.self_attn.o, self.cross_attn.q,
                                             self.cross_attn.o, self.ffn.fc1, self.ffn.fc2))

  def ffn_kernel(self, h_BLD) -> jax.Array | None:
    """The FFN of a decode step's rows as `tma_ffn.ffn` on CUDA (its jnp reference
    elsewhere), in bf16 as `Linear` computes, or None where the kernel cannot take it
    (weights not bf16, or widths that do not fit its tiles)."""
    b, l, d = h_BLD.shape
    fc1, fc2 = self.ffn.fc1, self.ffn.fc2
    f = fc1.kernel.shape[1]
    fit = tma_ffn.fit(b * l, d, f, fc2.kernel.shape[1])
    if fit is None or fc1.kernel.dtype != jnp.bfloat16 or fc2.kernel.dtype != jnp.bfloat16:
      return None
    ctas, tile_k = fit
    args = (h_BLD.reshape(b * l, d).astype(jnp.bfloat16), fc1.kernel[...], _bias(fc1, f),
            fc2.kernel[...], _bias(fc2, d))
    y = jax.lax.platform_dependent(
        cuda=lambda: tma_ffn.ffn(*args, ctas=ctas, tile_k=tile_k),
        default=lambda: tma_ffn.reference(*args))
    return y.reshape(b, l, -1)


class MoTBlock(nnx.Module):
  """A coupled block: the video expert's and the action expert's halves, no shared params."""

  def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
    self.video = DiTBlock(cfg.video_dim, cfg.video_ffn_dim, cfg.attn_dim, cfg.head_dim,
                          cfg.eps, rngs=rngs, dtype=cfg.dtype)
    self.action = DiTBlock(cfg.action_dim, cfg.action_ffn_dim, cfg.attn_dim, cfg.head_dim,
                           cfg.eps, rngs=rngs, dtype=cfg.dtype)


@dataclasses.dataclass(frozen=True)
class Stream:
  """Per-call, layer-invariant inputs of one expert's stream inside the block stack."""

  e0: jax.Array        # [B, S, 6, D] time projection per sigma segment
  cos: jax.Array       # [L, K/2] RoPE tables
  sin: jax.Array
  ctx: jax.Array       # [B, C, D] embedded cross-attention context
  ctx_len: jax.Array   # [B] real context tokens (valid-first layout)


def mot_block(block: MoTBlock, x_v, x_a, video: Stream, action: Stream, layout: attention.Layout,
              cfg: ModelConfig):
  """Concatenate-attend-split over [video; action] under the directed mask."""
  mod_v, mod_a = block.video.mod(video.e0), block.action.mod(action.e0)
  qv, kv, vv = block.video.qkv(x_v, mod_v, video.cos, video.sin)
  qa, ka, va = block.action.qkv(x_a, mod_a, action.cos, action.sin)
  o = attention.directed_attention(
      jnp.concatenate([qv, qa], 1), jnp.concatenate([kv, ka], 1), jnp.concatenate([vv, va], 1),
      layout, layout, cfg.attention_kernel, cfg.attention_impl)
  lv = x_v.shape[1]
  ck, cv = block.video.context_kv(video.ctx)
  x_v = block.video.finish(x_v, o[:, :lv], mod_v, ck, cv, video.ctx_len, cfg.attention_impl)
  ck, cv = block.action.context_kv(action.ctx)
  x_a = block.action.finish(x_a, o[:, lv:], mod_a, ck, cv, action.ctx_len, cfg.attention_impl)
  return x_v, x_a


def video_block(block: DiTBlock, x_v, video: Stream, ctx_kv, layout: attention.Layout,
                cfg: ModelConfig):
  """The video expert alone (prefill over A/R/C/Delta, or plain Wan) against given context
  K/V; also returns the rotated self-attention K/V to cache."""
  mod = block.mod(video.e0)
  q, k, v = block.qkv(x_v, mod, video.cos, video.sin)
  o = attention.directed_attention(q, k, v, layout, layout, cfg.attention_kernel,
                                   cfg.attention_impl)
  return block.finish(x_v, o, mod, ctx_kv[0], ctx_kv[1], video.ctx_len, cfg.attention_impl), (k, v)


def action_block(block: DiTBlock, x_a, action: Stream, slots_kv, ctx_kv, cfg: ModelConfig,
                 next_qkv: tuple[jax.Array, ...] | None = None):
  """The action expert alone against cached video K/V (one step of the action loop).

  `slots_kv`: per-layer K/V of the 4P cached prefix rows, followed — where the loop carries
  slots (`cfg.action_kv_slots`, XLA or cuDNN attention) — by H_a slots whose tail this step
  overwrites with its own K/V: in place inside the Euler loop, where a concatenation would
  rewrite all 4P + H_a rows of every layer at every step. The Pallas kernel instead reads
  the prefix and the step's own K/V where they lie. With `cfg.action_tail_kernel` (and
  `action_middle_kernel`) what follows the self-attention runs as persistent kernels
  (`wam_jax.persistent`), and with `action_head_kernel` what comes before it. Given
  `next_qkv` (the next layer's `qkv_weights`: the model passes them for per-layer blocks
  under `cfg.action_l2_prefetch`; in a layer scan a weight handed to a kernel would be a
  copy of its slice), the layer's later weights are prefetched into L2 after its q|k|v
  GEMM and `next_qkv` before its FFN (`l2_prefetch`). Returns
  (x_a, the carried K/V).
  """
  b, l, d = x_a.shape
  if cfg.action_tail_kernel and action.e0.shape[1] != l:
    raise ValueError(f"action layer kernels: {action.e0.shape[1]} time segments for {l} "
                     "tokens (the action stream has one per token)")
  e0 = action.e0.reshape(b * l, 6, d) if cfg.action_tail_kernel else None
  mod = block.mod(action.e0)
  gemms = action_gemms(cfg)
  attn = block.self_attn
  head = cfg.action_head_kernel and attn.qkv is not None  # fused q|k|v: the serving layout
  if head:  # q|k|v straight from the stream, its q and k planes normed
    plan = action_head.plan_for(d, attn.qkv.sizes[0], **kernel_plan(cfg))
    h = action_head.apply(x_a.reshape(b * l, d), block.head_weights(), e0, block.eps,
                          tuple(float(e[0]) for e in attn.norm_qk.eps), plan,
                          cfg.dtype).reshape(b, l, -1)
  else:
    h = layers.adaln(x_a, mod[0], mod[1], block.eps)
  ahead = block.later_weights() if next_qkv is not None else ()
  o, slots_kv = _action_self_attention(block, h, action, slots_kv, cfg, gemms.get("qkv"),
                                       partials=cfg.action_middle_kernel, head=head,
                                       prefetch=ahead)
  impl = cfg.action_attention_impl or cfg.attention_impl
  if not cfg.action_tail_kernel:
    x_a = block.finish(x_a, o, mod, ctx_kv[0], ctx_kv[1], action.ctx_len, impl,
                       cfg.decode_kernel(1), gemms, cfg.action_ffn_kernel,
                       prefetch=next_qkv or ())
    return x_a, slots_kv
  # The Pallas attentions' key splits come unmerged: the kernels after them merge them.
  cross = dict(cfg.decode_kernel(1), partials=True)
  if cfg.action_middle_kernel:
    plan = action_middle.plan_for(d, block.self_attn.o.kernel.shape[0], **kernel_plan(cfg))
    o = o if isinstance(o, decode_attention.Partials) else o.reshape(b * l, -1)
    x, q = action_middle.apply(x_a.reshape(b * l, d), o, block.middle_weights(), e0,
                               block.norm3.eps, block.cross_attn.norm_q.eps, plan, cfg.dtype)
    c = attention.cross_attention(block.cross_attn._heads(q.reshape(b, l, d)), ctx_kv[0],
                                  ctx_kv[1], action.ctx_len, impl, cross)
  else:
    x, c = block.attend_context(x_a, o, mod, ctx_kv[0], ctx_kv[1], action.ctx_len, impl,
                                cross, gemms)
    x = x.reshape(b * l, d)
  plan = action_tail.plan_for(d, cfg.action_ffn_dim, **kernel_plan(cfg))
  c = c if isinstance(c, decode_attention.Partials) else c.reshape(b * l, d)
  x = action_tail.apply(x, c, block.tail_weights(), e0, block.eps, plan, cfg.dtype)
  return axes.constrain(x.reshape(b, l, d), ACT), slots_kv


def kernel_plan(cfg: ModelConfig) -> dict:
  """The persistent kernels' `plan_for` options from the config."""
  block_n, block_k, stages, ahead = cfg.action_kernel_tiling
  return dict(programs=cfg.action_tail_programs, per_sm=cfg.action_tail_per_sm,
              block_n=block_n, block_k=block_k, stages=stages, ahead=ahead)


def action_gemms(cfg: ModelConfig) -> dict[str, layers.Gemm]:
  """The action loop's GEMMs that `cfg.action_gemm_kernel` names, as `row_gemm.linear` with
  `cfg.action_gemm_blocks`; the others stay XLA's."""
  bn, bk, warps, stages, programs = cfg.action_gemm_blocks
  gemm = functools.partial(row_gemm.linear, block_n=bn, block_k=bk, num_warps=warps,
                           num_stages=stages, programs=programs)
  return {name: gemm for name in cfg.action_gemm_kernel}


def _action_self_attention(block: DiTBlock, h_BLD, action: Stream, slots_kv, cfg: ModelConfig,
                           gemm: layers.Gemm | None = None, partials: bool = False,
                           head: bool = False, prefetch: tuple[jax.Array, ...] = ()):
  """Self-attention of the adaLN'd action tokens `h_BLD` over the cached prefix and
  themselves: (o [B, L, H, K], the carried K/V); `partials`: the Pallas kernel's key splits
  unmerged (`decode_attention.Partials`), for a kernel after it to merge. `head`: h is
  instead `action_head`'s q|k|v [B, L, 3 I], q and k normed. `prefetch`: weights pulled
  into L2 between the q|k|v projection and the attention (`l2_prefetch`; the plain block's
  paths only: the config refuses it with the head kernel and the fused residual)."""
  ahead = lambda x: l2_prefetch.prefetch(x, *prefetch) if prefetch else x
  n_prefix = 4 * cfg.tokens_per_frame
  l = h_BLD.shape[1]
  q_layout = ((attention.ACTION, l),)
  k_layout = attention.prefill_layout(cfg.tokens_per_frame) + q_layout
  impl = cfg.action_attention_impl or cfg.attention_impl
  if cfg.action_kv_slots:
    q, k, v = block.self_attn.query_key_value(h_BLD, gemm=gemm)
    q, k = rope.apply(q, action.cos, action.sin), rope.apply(k, action.cos, action.sin)
    q = ahead(q)
    write = lambda slots, x: jax.lax.dynamic_update_slice_in_dim(slots, x.astype(slots.dtype),
                                                                 n_prefix, axis=1)
    slots_kv = write(slots_kv[0], k), write(slots_kv[1], v)
    o = attention.directed_attention(q, slots_kv[0].astype(q.dtype), slots_kv[1].astype(q.dtype),
                                     q_layout, k_layout, cfg.attention_kernel, impl)
    return o, slots_kv
  # The directed mask lets the action rows see every key: one unmasked call. q and k come
  # normed (or with `action_norm_kernel`, raw, with their norms' inputs), not rotated: the
  # decode kernel norms and rotates them on chip.
  assert attention.group_plan(q_layout, k_layout) == (((0, l), ((0, attention.length(k_layout)),)),)
  attn = block.self_attn
  normed = (cfg.action_norm_kernel and attn.qkv is not None
            and _norm_gemm(attn.qkv, attn.norm_qk, h_BLD, 3, cfg))
  if head:
    y = h_BLD.reshape(-1, l, 3, attn.qkv.sizes[0] // cfg.head_dim, cfg.head_dim)
    q, own_kv, norms = (y, 0), ((y, 1), (y, 2)), (None, None)
  elif normed:
    y, (q_norm, k_norm) = normed
    q, own_kv, norms = (y, 0), ((y, 1), (y, 2)), (q_norm, k_norm)
  else:
    qk, v_src = attn.query_key_value(h_BLD, joint=True, gemm=gemm)
    qk = ahead(qk)
    q, own_kv, norms = (qk, 0), ((qk, 1), v_src), (None, None)
  prefix = tuple(x.astype(q[0].dtype) for x in slots_kv)
  o = attention.cached_attention(q, prefix, own_kv, impl, rope=(action.cos, action.sin),
                                 decode=dict(cfg.decode_kernel(0), partials=partials),
                                 norms=norms)
  return o, slots_kv


def _norm_gemm(lin, norm, h_BLD, planes: int, cfg: ModelConfig):
  """`lin` (q|k|v or cross q) as `row_gemm.norm_gemm`: (y [B, L, G, H, K], the
  `decode_attention.RowNorm`s of its first planes by `norm`'s scales), or None where its
  shapes do not fit the kernel's tiles."""
  b, l, d = h_BLD.shape
  x, w = h_BLD.reshape(b * l, d), lin.kernel[...]
  blocks = row_gemm.fitting_blocks(x, w, planes)
  if blocks is None:
    return None
  y, sums = row_gemm.norm(x, w, None if lin.bias is None else lin.bias[...], cfg.dtype, planes,
                          blocks)
  width = w.shape[-1] // planes
  scales = norm.scale[...].reshape(-1, width)  # RMSNormPair: [2, I]; RMSNorm: [I] (bitcasts)
  eps = np.ravel(norm.eps)
  norms = tuple(decode_attention.RowNorm(sums, g, width // blocks["block_n"], scales,
                                         float(eps[g])) for g in range(len(scales)))
  return y.reshape(b, l, planes, -1, cfg.head_dim), norms


def no_pending(cfg: ModelConfig, rows: int):
  """`fused_action_block`'s carry into the first layer of a layer scan: a zero FFN output
  (per-layer blocks start from (None, None, None))."""
  j = residual_norm.splits_for(cfg.action_ffn_dim, cfg.action_residual_splits[2])
  zeros = lambda *s: jnp.zeros(s, jnp.float32)
  return zeros(j, rows, cfg.action_dim), zeros(cfg.action_dim), zeros(6, cfg.action_dim)


def apply_pending(x_BLD, pending, e0_BL6D):
  """The last layer's FFN residual (`fused_action_block` leaves it to the next layer)."""
  p_JMD, bias_D, table_6D = pending
  b, l, d = x_BLD.shape
  gate = residual_norm.Rows(table_6D, 5, e0_BL6D.reshape(b * l, 6, d))
  return residual_norm.residual(p_JMD, bias_D, x_BLD.reshape(b * l, d), gate).reshape(b, l, d)


def fused_action_block(block: DiTBlock, carry, action: Stream, slots_kv, ctx_kv,
                       cfg: ModelConfig):
  """`action_block` with each residual add and the norm after it as one kernel
  (`wam_jax.residual_norm`; `cfg.action_fused_residual`). carry = (x_a, pending): the
  previous layer's FFN output as split-K partials, its bias and its modulation table (the
  gate is row 5), added here with this layer's adaLN 1 (`no_pending` or Nones before the
  first layer, `apply_pending` after the last). Same math as `action_block`, rounded
  differently: the projections' outputs stay fp32 (there: bf16 before the gate)."""
  x_BLD, (p, bias, table_prev) = carry
  b, l, d = x_BLD.shape
  if action.e0.shape[1] != l:
    raise ValueError(f"fused residual: {action.e0.shape[1]} time segments for {l} tokens "
                     "(the action stream has one per token)")
  e0 = action.e0.reshape(b * l, 6, d).astype(jnp.float32)
  table = block.modulation[...]
  row = lambda k, one=False: residual_norm.Rows(table, k, e0, one)
  norm = lambda p, lin, x, g, scale, shift, eps=block.eps: residual_norm.apply(
      p, _bias(lin, d), x, g, scale, shift, eps, cfg.dtype)
  split = lambda y, lin, j: residual_norm.partials(
      y.reshape(b * l, -1), lin.kernel[...], residual_norm.splits_for(lin.kernel.shape[0], j),
      cfg.dtype)
  j_o, j_c, _ = cfg.action_residual_splits
  if p is None:  # the first of per-layer blocks: nothing pending, XLA's adaLN (one fusion)
    x = x_BLD.reshape(b * l, d).astype(jnp.float32)
    h = layers.adaln(x[None], row(0).value()[None], row(1).value()[None], block.eps)[0]
  else:
    x, h = residual_norm.apply(p, bias, x_BLD.reshape(b * l, d),
                               residual_norm.Rows(table_prev, 5, e0), row(1, True), row(0),
                               block.eps, cfg.dtype)
  o, slots_kv = _action_self_attention(block, h.reshape(b, l, d), action, slots_kv, cfg)
  n3 = block.norm3
  x, h = norm(split(o, block.self_attn.o, j_o), block.self_attn.o, x, row(2),
              residual_norm.Rows(n3.scale[...]), residual_norm.Rows(n3.bias[...]), n3.eps)
  impl = cfg.action_attention_impl or cfg.attention_impl
  cross = block.cross_attn
  normed = cfg.action_norm_kernel and _norm_gemm(cross.q, cross.norm_q, h.reshape(b, l, d), 1,
                                                 cfg)
  if normed:
    q, q_norm = normed[0][:, :, 0], normed[1][0]
  else:
    q, q_norm = cross.query(h.reshape(b, l, d)), None
  c = attention.cross_attention(q, ctx_kv[0], ctx_kv[1], action.ctx_len, impl,
                                cfg.decode_kernel(1), q_norm=q_norm)
  x, h = norm(split(c, block.cross_attn.o, j_c), block.cross_attn.o, x, None, row(4, True), row(3))
  fc1 = block.ffn.fc1
  if cfg.action_gelu_kernel:  # the GELU in the GEMM's registers (`wam_jax.row_gemm`)
    f = row_gemm.gelu(h, fc1.kernel[...], None if fc1.bias is None else fc1.bias[...],
                      cfg.dtype)
  else:
    f = layers.gelu_tanh(fc1(h.reshape(b, l, d)))
  fc2 = block.ffn.fc2
  pending = (split(f, fc2, cfg.action_residual_splits[2]), _bias(fc2, d), table)
  return (axes.constrain(x.reshape(b, l, d), ACT), pending), slots_kv


def _bias(lin: layers.Linear, d: int) -> jax.Array:
  return jnp.zeros((d,), jnp.float32) if lin.bias is None else lin.bias[...]
