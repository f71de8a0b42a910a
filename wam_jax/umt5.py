"""UMT5 encoder (Wan's text encoder, umt5-xxl) in Flax NNX, and its transformers weights.

UMT5 differs from T5 in one way that matters: every layer has its own relative-position
bias table (T5 shares layer 0's). Attention is unscaled (the bias absorbs it), norms are
RMS without mean or bias, the FFN is gated GELU(tanh). Wan keeps the outputs of the prompt's
tokens and zero-pads them to 512 (`encode_for_wan`).

Letters: B batch, L tokens, D width, H heads, K head dim, F FFN width, N buckets.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np
import jax
import jax.numpy as jnp
from flax import nnx

from wam_jax import axes, layers, param_io


@dataclasses.dataclass(frozen=True)
class UMT5Config:
  vocab_size: int = 256384
  d_model: int = 4096
  d_kv: int = 64
  d_ff: int = 10240
  num_heads: int = 64
  num_layers: int = 24
  num_buckets: int = 32
  max_distance: int = 128
  eps: float = 1e-6
  text_len: int = 512
  dtype: str = "float32"

  @classmethod
  def from_hf(cls, hf, **overrides) -> "UMT5Config":
    """From a transformers `UMT5Config` (or its dict)."""
    get = hf.get if isinstance(hf, Mapping) else lambda k, d=None: getattr(hf, k, d)
    act = get("dense_act_fn", "gelu_new")
    if act not in ("gelu_new", "gelu_pytorch_tanh") or not get("is_gated_act", True):
      raise ValueError(f"UMT5 with activation {act!r} / non-gated FFN is not supported")
    return cls(vocab_size=get("vocab_size"), d_model=get("d_model"), d_kv=get("d_kv"),
               d_ff=get("d_ff"), num_heads=get("num_heads"), num_layers=get("num_layers"),
               num_buckets=get("relative_attention_num_buckets"),
               max_distance=get("relative_attention_max_distance"),
               eps=get("layer_norm_epsilon"), **overrides)


def relative_buckets(length: int, num_buckets: int, max_distance: int) -> np.ndarray:
  """Bidirectional T5 buckets [L, L] of (key position - query position), float32 as HF."""
  rel = np.arange(length)[None, :] - np.arange(length)[:, None]
  half = num_buckets // 2
  out = (rel > 0).astype(np.int64) * half
  rel = np.abs(rel)
  max_exact = half // 2
  # rel = 0 takes the exact branch below; clamp it so the unused log stays finite.
  log_ratio = (np.log(np.maximum(rel, 1).astype(np.float32) / np.float32(max_exact))
               / np.float32(math.log(max_distance / max_exact)))
  large = max_exact + (log_ratio * np.float32(half - max_exact)).astype(np.int64)
  large = np.minimum(large, half - 1)
  return out + np.where(rel < max_exact, rel, large)


class UMT5Layer(nnx.Module):
  def __init__(self, cfg: UMT5Config, *, rngs: nnx.Rngs):
    inner, dt = cfg.num_heads * cfg.d_kv, cfg.dtype
    lin = lambda i, o, n: layers.Linear(i, o, n, rngs=rngs, dtype=dt, bias=False)
    self.attn_norm = layers.RMSNorm(cfg.d_model, cfg.eps, rngs=rngs)
    self.q, self.k, self.v = (lin(cfg.d_model, inner, (axes.EMBED, axes.HEADS)) for _ in range(3))
    self.o = lin(inner, cfg.d_model, (axes.HEADS, axes.EMBED))
    self.rel_bias = layers.param(rngs, jax.nn.initializers.normal(1.0),
                                 (cfg.num_buckets, cfg.num_heads), (None, axes.HEADS))
    self.ffn_norm = layers.RMSNorm(cfg.d_model, cfg.eps, rngs=rngs)
    self.wi_0 = lin(cfg.d_model, cfg.d_ff, (axes.EMBED, axes.MLP))
    self.wi_1 = lin(cfg.d_model, cfg.d_ff, (axes.EMBED, axes.MLP))
    self.wo = lin(cfg.d_ff, cfg.d_model, (axes.MLP, axes.EMBED))
    self.heads, self.d_kv = cfg.num_heads, cfg.d_kv

  def __call__(self, x_BLD, buckets_LL, key_bias_B11L):
    b, l, _ = x_BLD.shape
    h = self.attn_norm(x_BLD)
    split = lambda t: t.reshape(b, l, self.heads, self.d_kv)
    q, k, v = split(self.q(h)), split(self.k(h)), split(self.v(h))
    bias = jnp.transpose(self.rel_bias[...][buckets_LL], (2, 0, 1))[None] + key_bias_B11L
    logits = jnp.einsum("blhk,bshk->bhls", q, k, preferred_element_type=jnp.float32) + bias
    o = jnp.einsum("bhls,bshk->blhk", jax.nn.softmax(logits, -1).astype(v.dtype), v)
    x_BLD = x_BLD + self.o(o.reshape(b, l, -1)).astype(jnp.float32)
    h = self.ffn_norm(x_BLD)
    g = layers.gelu_tanh(self.wi_0(h)) * self.wi_1(h)
    return x_BLD + self.wo(g).astype(jnp.float32)


class UMT5Encoder(nnx.Module):
  def __init__(self, cfg: UMT5Config, *, rngs: nnx.Rngs):
    self.config = cfg
    self.embed = layers.param(rngs, jax.nn.initializers.normal(1.0),
                              (cfg.vocab_size, cfg.d_model), (axes.VOCAB, axes.EMBED))
    make = nnx.vmap(lambda r: UMT5Layer(cfg, rngs=r), in_axes=0, out_axes=0)
    self.layers = nnx.split_rngs(splits=cfg.num_layers)(make)(rngs)
    self.final_norm = layers.RMSNorm(cfg.d_model, cfg.eps, rngs=rngs)

  def __call__(self, ids_BL: jax.Array, mask_BL: jax.Array) -> jax.Array:
    """Last hidden state [B, L, D] (fp32) of the encoder."""
    cfg = self.config
    x = self.embed[...][ids_BL].astype(jnp.float32)
    buckets = jnp.asarray(relative_buckets(ids_BL.shape[1], cfg.num_buckets, cfg.max_distance))
    key_bias = jnp.where(mask_BL.astype(bool), 0.0, jnp.finfo(jnp.float32).min)[:, None, None, :]
    graphdef, params = nnx.split(self.layers)

    def body(x, p):
      return nnx.merge(graphdef, p)(x, buckets, key_bias), None

    x, _ = jax.lax.scan(body, x, params)
    return self.final_norm(x)

  def encode_for_wan(self, ids_BL: jax.Array, mask_BL: jax.Array) -> jax.Array:
    """Wan's context: prompt tokens' states, zero elsewhere, padded to `text_len` (512)."""
    n = self.config.text_len
    if ids_BL.shape[1] > n:
      raise ValueError(f"{ids_BL.shape[1]} tokens exceed Wan's text_len={n}; tokenize with "
                       f"max_length={n}, truncation=True as Wan does")
    out = self(ids_BL, mask_BL) * mask_BL[..., None]
    return jnp.pad(out, ((0, 0), (0, n - ids_BL.shape[1]), (0, 0)))


def hf_key_map(num_layers: int) -> dict[str, tuple[tuple, int | None, bool]]:
  """transformers `UMT5EncoderModel` key -> (our path, layer or None, transpose)."""
  out = {"shared.weight": (("embed",), None, False),
         "encoder.final_layer_norm.weight": (("final_norm", "scale"), None, False)}
  for i in range(num_layers):
    p = f"encoder.block.{i}.layer"
    for n in "qkvo":
      out[f"{p}.0.SelfAttention.{n}.weight"] = (("layers", n, "kernel"), i, True)
    out[f"{p}.0.SelfAttention.relative_attention_bias.weight"] = (("layers", "rel_bias"), i, False)
    out[f"{p}.0.layer_norm.weight"] = (("layers", "attn_norm", "scale"), i, False)
    for n in ("wi_0", "wi_1", "wo"):
      out[f"{p}.1.DenseReluDense.{n}.weight"] = (("layers", n, "kernel"), i, True)
    out[f"{p}.1.layer_norm.weight"] = (("layers", "ffn_norm", "scale"), i, False)
  return out


def load_hf(model: UMT5Encoder, source: Mapping[str, np.ndarray]) -> UMT5Encoder:
  """Strictly fill `model` from a transformers state dict (`encoder.embed_tokens` aliases `shared`)."""
  mapping = {k: (path, layer, np.transpose if t else (lambda w: w))
             for k, (path, layer, t) in hf_key_map(model.config.num_layers).items()}
  return param_io.fill_params(model, mapping, source, "UMT5 (transformers) -> wam_jax",
                              ignore=("encoder.embed_tokens.weight",))
