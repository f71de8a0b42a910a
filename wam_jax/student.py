"""The training-only 4D student (DESIGN §5): clean A/R/C tokens after block 15 -> a
Track4World-like 1430-dim descriptor through 16 learned queries and a 2-layer decoder.

Letters: B batch, Q queries, N visual tokens, D student width, H heads, K head dim.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from wam_jax import attention, axes, layers
from wam_jax.configs import ModelConfig


class MultiHeadAttention(nnx.Module):
  def __init__(self, dim: int, heads: int, *, rngs: nnx.Rngs, dtype: str):
    names = (axes.EMBED, axes.HEADS)
    self.q = layers.Linear(dim, dim, names, rngs=rngs, dtype=dtype)
    self.k = layers.Linear(dim, dim, names, rngs=rngs, dtype=dtype)
    self.v = layers.Linear(dim, dim, names, rngs=rngs, dtype=dtype)
    self.o = layers.Linear(dim, dim, (axes.HEADS, axes.EMBED), rngs=rngs, dtype=dtype)
    self.heads = heads

  def __call__(self, x_BQD: jax.Array, mem_BND: jax.Array) -> jax.Array:
    b, q, d = x_BQD.shape
    split = lambda t: t.reshape(b, t.shape[1], self.heads, d // self.heads)
    o = attention.sdpa(split(self.q(x_BQD)), split(self.k(mem_BND)), split(self.v(mem_BND)))
    return self.o(o.reshape(b, q, d)).astype(jnp.float32)


class DecoderLayer(nnx.Module):
  """Pre-norm: query self-attention, cross-attention to the visual tokens, FFN."""

  def __init__(self, dim: int, heads: int, ffn_dim: int, eps: float, *, rngs: nnx.Rngs,
               dtype: str):
    self.norm1 = layers.LayerNorm(dim, eps, rngs=rngs)
    self.self_attn = MultiHeadAttention(dim, heads, rngs=rngs, dtype=dtype)
    self.norm2 = layers.LayerNorm(dim, eps, rngs=rngs)
    self.cross_attn = MultiHeadAttention(dim, heads, rngs=rngs, dtype=dtype)
    self.norm3 = layers.LayerNorm(dim, eps, rngs=rngs)
    self.ffn = layers.MLP(dim, ffn_dim, dim, (axes.EMBED, axes.MLP, axes.EMBED), rngs=rngs,
                          dtype=dtype)

  def __call__(self, q_BQD: jax.Array, mem_BND: jax.Array) -> jax.Array:
    h = self.norm1(q_BQD)
    q_BQD = q_BQD + self.self_attn(h, h)
    q_BQD = q_BQD + self.cross_attn(self.norm2(q_BQD), mem_BND)
    return q_BQD + self.ffn(self.norm3(q_BQD)).astype(jnp.float32)


class FourDStudent(nnx.Module):
  def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
    d = cfg.student_dim
    self.proj = layers.Linear(cfg.video_dim, d, (axes.EMBED, axes.MLP), rngs=rngs,
                              dtype=cfg.dtype)
    self.queries = layers.param(rngs, jax.nn.initializers.normal(0.02),
                                (cfg.student_queries, d), (None, axes.EMBED))
    self.layers = nnx.List([DecoderLayer(d, cfg.student_heads, cfg.student_ffn_dim, cfg.eps,
                                         rngs=rngs, dtype=cfg.dtype)
                            for _ in range(cfg.student_layers)])
    self.norm = layers.LayerNorm(d, cfg.eps, rngs=rngs)
    self.out = layers.Linear(d, cfg.descriptor_dim, (axes.EMBED, axes.VOCAB), rngs=rngs,
                             dtype="float32")

  def __call__(self, tokens_BND: jax.Array) -> jax.Array:
    mem = self.proj(tokens_BND)
    q = jnp.broadcast_to(self.queries[...], (tokens_BND.shape[0], *self.queries[...].shape))
    for layer in self.layers:
      q = layer(q, mem)
    return self.out(jnp.mean(self.norm(q), axis=1))
