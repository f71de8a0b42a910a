"""The Wan2.2 VAE (48 latent channels, 16x spatial, 4x temporal) in Flax NNX, fp32.

Channels-last throughout ([B, T, H, W, C]). Causality is reproduced the way the reference
does it — chunk by chunk ([0:1], [1:5], [5:9], ... frames in; one latent frame at a time
out) with each causal conv's last two input frames cached — because the reference's first
chunk is special in three places (downsample3d skips its time conv, upsample3d does not
double latent 0, DupUp3D drops the first frames); a whole-sequence rewrite would have to
re-derive each of them. The chunk loop is Python, unrolled under jit: shapes are static.

`encode` returns normalised latents ((mu - mean) / std, the posterior mean); `decode`
inverts the normalisation and clamps pixels to [-1, 1].
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import jax
import jax.numpy as jnp
from flax import nnx

from wam_jax import layers, param_io

CACHE_T = 2

LATENTS_MEAN = (
    -0.2289, -0.0052, -0.1323, -0.2339, -0.2799, 0.0174, 0.1838, 0.1557, -0.1382, 0.0542, 0.2813,
    0.0891, 0.1570, -0.0098, 0.0375, -0.1825, -0.2246, -0.1207, -0.0698, 0.5109, 0.2665, -0.2108,
    -0.2158, 0.2502, -0.2055, -0.0322, 0.1109, 0.1567, -0.0729, 0.0899, -0.2799, -0.1230, -0.0313,
    -0.1649, 0.0117, 0.0723, -0.2839, -0.2083, -0.0520, 0.3748, 0.0152, 0.1957, 0.1433, -0.2944,
    0.3573, -0.0548, -0.1681, -0.0667)
LATENTS_STD = (
    0.4765, 1.0364, 0.4514, 1.1677, 0.5313, 0.4990, 0.4818, 0.5013, 0.8158, 1.0344, 0.5894, 1.0901,
    0.6885, 0.6165, 0.8454, 0.4978, 0.5759, 0.3523, 0.7135, 0.6804, 0.5833, 1.4146, 0.8986, 0.5659,
    0.7069, 0.5338, 0.4889, 0.4917, 0.4069, 0.4999, 0.6866, 0.4093, 0.5709, 0.6065, 0.6415, 0.4944,
    0.5726, 1.2042, 0.5458, 1.6887, 0.3971, 1.0600, 0.3943, 0.5537, 0.5444, 0.4089, 0.7468, 0.7744)


@dataclasses.dataclass(frozen=True)
class VAEConfig:
  """`AutoencoderKLWan` with the Wan2.2 flags (is_residual, patch 2, 48 channels)."""

  base_dim: int = 160
  decoder_base_dim: int = 256
  z_dim: int = 48
  dim_mult: tuple[int, ...] = (1, 2, 4, 4)
  num_res_blocks: int = 2
  temporal_downsample: tuple[bool, ...] = (False, True, True)
  patch: int = 2
  latents_mean: tuple[float, ...] = LATENTS_MEAN
  latents_std: tuple[float, ...] = LATENTS_STD

  def __post_init__(self):
    if len(self.latents_mean) != self.z_dim or len(self.latents_std) != self.z_dim:
      raise ValueError(f"latents_mean/std need {self.z_dim} values (the 2.1 defaults have 16)")


class _Cache:
  """The reference's flat per-conv cache: slots in visit order; None, "Rep" or frames."""

  def __init__(self):
    self.slots: list = []
    self.idx = 0

  def take(self):
    if self.idx == len(self.slots):
      self.slots.append(None)
    return self.slots[self.idx]

  def put(self, value):
    self.slots[self.idx] = value
    self.idx += 1


def _keep_tail(x, prev):
  """Last CACHE_T input frames, topped up from the previous chunk when this one is short."""
  tail = x[:, -CACHE_T:]
  if tail.shape[1] < CACHE_T and prev is not None and not isinstance(prev, str):
    tail = jnp.concatenate([prev[:, -1:], tail], 1)
  return tail


class CausalConv3d(nnx.Module):
  def __init__(self, cin, cout, kernel, *, rngs, stride=(1, 1, 1), padding=(0, 0, 0)):
    kernel = (kernel,) * 3 if isinstance(kernel, int) else tuple(kernel)
    padding = (padding,) * 3 if isinstance(padding, int) else tuple(padding)
    self.kernel = layers.param(rngs, jax.nn.initializers.lecun_normal(), (*kernel, cin, cout),
                               (None, None, None, None, None))
    self.bias = layers.param(rngs, jax.nn.initializers.zeros, (cout,), (None,))
    self.stride, self.padding = tuple(stride), padding

  def __call__(self, x_BTHWC, prev=None):
    pt, ph, pw = self.padding
    front = 2 * pt
    if prev is not None and front > 0:
      x_BTHWC = jnp.concatenate([prev, x_BTHWC], 1)
      front -= prev.shape[1]
    x = jnp.pad(x_BTHWC, ((0, 0), (front, 0), (ph, ph), (pw, pw), (0, 0)))
    y = jax.lax.conv_general_dilated(x, self.kernel[...], self.stride, "VALID",
                                     dimension_numbers=("NDHWC", "DHWIO", "NDHWC"),
                                     precision=jax.lax.Precision.HIGHEST)
    return y + self.bias[...]

  def cached(self, x, cache: _Cache | None):
    if cache is None:
      return self(x)
    prev = cache.take()
    out = self(x, prev)
    cache.put(_keep_tail(x, prev))
    return out


class Conv2d(nnx.Module):
  def __init__(self, cin, cout, k, *, rngs, stride=1, padding=0):
    self.kernel = layers.param(rngs, jax.nn.initializers.lecun_normal(), (k, k, cin, cout),
                               (None, None, None, None))
    self.bias = layers.param(rngs, jax.nn.initializers.zeros, (cout,), (None,))
    self.stride, self.padding = stride, padding

  def __call__(self, x_NHWC):
    p = self.padding
    y = jax.lax.conv_general_dilated(x_NHWC, self.kernel[...], (self.stride,) * 2,
                                     ((p, p), (p, p)), dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                     precision=jax.lax.Precision.HIGHEST)
    return y + self.bias[...]


class RMSNorm(nnx.Module):
  """F.normalize over channels * sqrt(C) * gamma."""

  def __init__(self, dim, *, rngs):
    self.gamma = layers.param(rngs, jax.nn.initializers.ones, (dim,), (None,))

  def __call__(self, x):
    norm = jnp.sqrt(jnp.sum(jnp.square(x), -1, keepdims=True))
    return x / jnp.maximum(norm, 1e-12) * np.sqrt(x.shape[-1]) * self.gamma[...]


class ResidualBlock(nnx.Module):
  def __init__(self, cin, cout, *, rngs):
    self.norm1 = RMSNorm(cin, rngs=rngs)
    self.conv1 = CausalConv3d(cin, cout, 3, padding=1, rngs=rngs)
    self.norm2 = RMSNorm(cout, rngs=rngs)
    self.conv2 = CausalConv3d(cout, cout, 3, padding=1, rngs=rngs)
    self.conv_shortcut = CausalConv3d(cin, cout, 1, rngs=rngs) if cin != cout else None

  def __call__(self, x, cache):
    h = x if self.conv_shortcut is None else self.conv_shortcut(x)
    x = self.conv1.cached(jax.nn.silu(self.norm1(x)), cache)
    x = self.conv2.cached(jax.nn.silu(self.norm2(x)), cache)
    return x + h


class AttentionBlock(nnx.Module):
  """Single-head self-attention over each frame's pixels (no temporal mixing)."""

  def __init__(self, dim, *, rngs):
    self.norm = RMSNorm(dim, rngs=rngs)
    self.to_qkv = Conv2d(dim, 3 * dim, 1, rngs=rngs)
    self.proj = Conv2d(dim, dim, 1, rngs=rngs)

  def __call__(self, x_BTHWC):
    b, t, h, w, c = x_BTHWC.shape
    y = self.to_qkv(self.norm(x_BTHWC.reshape(b * t, h, w, c))).reshape(b * t, h * w, 1, 3 * c)
    q, k, v = jnp.split(y, 3, axis=-1)
    o = jax.nn.dot_product_attention(q, k, v).reshape(b * t, h, w, c)
    return self.proj(o).reshape(b, t, h, w, c) + x_BTHWC


class MidBlock(nnx.Module):
  def __init__(self, dim, *, rngs):
    self.resnets = nnx.List([ResidualBlock(dim, dim, rngs=rngs), ResidualBlock(dim, dim, rngs=rngs)])
    self.attentions = nnx.List([AttentionBlock(dim, rngs=rngs)])

  def __call__(self, x, cache):
    x = self.resnets[0](x, cache)
    return self.resnets[1](self.attentions[0](x), cache)


def _per_frame(fn, x_BTHWC):
  b, t = x_BTHWC.shape[:2]
  y = fn(x_BTHWC.reshape(b * t, *x_BTHWC.shape[2:]))
  return y.reshape(b, t, *y.shape[1:])


class Resample(nnx.Module):
  def __init__(self, dim, mode, *, rngs):
    self.mode = mode
    if mode.startswith("up"):
      self.resample = Conv2d(dim, dim, 3, padding=1, rngs=rngs)
    else:
      self.resample = Conv2d(dim, dim, 3, stride=2, rngs=rngs)
    self.time_conv = (
        CausalConv3d(dim, 2 * dim, (3, 1, 1), padding=(1, 0, 0), rngs=rngs) if mode == "upsample3d"
        else CausalConv3d(dim, dim, (3, 1, 1), stride=(2, 1, 1), rngs=rngs) if mode == "downsample3d"
        else None)

  def __call__(self, x, cache):
    b, t, h, w, c = x.shape
    if self.mode == "upsample3d" and cache is not None:
      prev = cache.take()
      if prev is None:   # first chunk: latent 0 is not doubled in time
        cache.put("Rep")
      else:
        tail = x[:, -CACHE_T:]
        if tail.shape[1] < CACHE_T:
          head = jnp.zeros_like(tail) if isinstance(prev, str) else prev[:, -1:]
          tail = jnp.concatenate([head, tail], 1)
        y = self.time_conv(x) if isinstance(prev, str) else self.time_conv(x, prev)
        cache.put(tail)
        x = y.reshape(b, t, h, w, 2, c).transpose(0, 1, 4, 2, 3, 5).reshape(b, 2 * t, h, w, c)
    if self.mode.startswith("up"):
      x = jnp.repeat(jnp.repeat(x, 2, axis=2), 2, axis=3)  # nearest-exact x2
      x = _per_frame(self.resample, x)
    else:
      x = _per_frame(self.resample, jnp.pad(x, ((0, 0), (0, 0), (0, 1), (0, 1), (0, 0))))
    if self.mode == "downsample3d" and cache is not None:
      prev = cache.take()
      if prev is None:   # first chunk: no time conv
        cache.put(x)
      else:
        tail = x[:, -1:]
        x = self.time_conv(jnp.concatenate([prev[:, -1:], x], 1))
        cache.put(tail)
    return x


def avg_down(x, cout, ft, fs):
  """Parameter-free shortcut: space/time-to-channel, then average channel groups."""
  pad = (ft - x.shape[1] % ft) % ft
  x = jnp.pad(x, ((0, 0), (pad, 0), (0, 0), (0, 0), (0, 0)))
  b, t, h, w, c = x.shape
  x = x.reshape(b, t // ft, ft, h // fs, fs, w // fs, fs, c).transpose(0, 1, 3, 5, 7, 2, 4, 6)
  x = x.reshape(b, t // ft, h // fs, w // fs, cout, c * ft * fs * fs // cout)
  return x.mean(-1)


def dup_up(x, cout, ft, fs, first_chunk):
  b, t, h, w, c = x.shape
  x = jnp.repeat(x, cout * ft * fs * fs // c, axis=-1).reshape(b, t, h, w, cout, ft, fs, fs)
  x = x.transpose(0, 1, 5, 2, 6, 3, 7, 4).reshape(b, t * ft, h * fs, w * fs, cout)
  return x[:, ft - 1:] if first_chunk else x


class DownBlock(nnx.Module):
  def __init__(self, cin, cout, n, temporal, down, *, rngs):
    self.resnets = nnx.List([ResidualBlock(cin if i == 0 else cout, cout, rngs=rngs) for i in range(n)])
    self.downsampler = (Resample(cout, "downsample3d" if temporal else "downsample2d", rngs=rngs)
                        if down else None)
    self.shortcut = (cout, 2 if temporal else 1, 2 if down else 1)

  def __call__(self, x, cache):
    skip = avg_down(x, *self.shortcut)
    for r in self.resnets:
      x = r(x, cache)
    if self.downsampler is not None:
      x = self.downsampler(x, cache)
    return x + skip


class UpBlock(nnx.Module):
  def __init__(self, cin, cout, n, temporal, up, *, rngs):
    self.resnets = nnx.List([ResidualBlock(cin if i == 0 else cout, cout, rngs=rngs)
                             for i in range(n + 1)])
    self.upsampler = (Resample(cout, "upsample3d" if temporal else "upsample2d", rngs=rngs)
                      if up else None)
    self.shortcut = (cout, 2 if temporal else 1, 2) if up else None

  def __call__(self, x, cache, first_chunk):
    skip = x
    for r in self.resnets:
      x = r(x, cache)
    if self.upsampler is not None:
      x = self.upsampler(x, cache)
    if self.shortcut is not None:
      x = x + dup_up(skip, *self.shortcut, first_chunk)
    return x


class Encoder(nnx.Module):
  def __init__(self, cfg: VAEConfig, *, rngs):
    dims = [cfg.base_dim * m for m in (1,) + cfg.dim_mult]
    self.conv_in = CausalConv3d(3 * cfg.patch ** 2, dims[0], 3, padding=1, rngs=rngs)
    last = len(cfg.dim_mult) - 1
    self.down_blocks = nnx.List([
        DownBlock(a, b, cfg.num_res_blocks, cfg.temporal_downsample[i] if i != last else False,
                  i != last, rngs=rngs)
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:]))])
    self.mid_block = MidBlock(dims[-1], rngs=rngs)
    self.norm_out = RMSNorm(dims[-1], rngs=rngs)
    self.conv_out = CausalConv3d(dims[-1], 2 * cfg.z_dim, 3, padding=1, rngs=rngs)

  def __call__(self, x, cache):
    x = self.conv_in.cached(x, cache)
    for blk in self.down_blocks:
      x = blk(x, cache)
    x = self.mid_block(x, cache)
    return self.conv_out.cached(jax.nn.silu(self.norm_out(x)), cache)


class Decoder(nnx.Module):
  def __init__(self, cfg: VAEConfig, *, rngs):
    mult = cfg.dim_mult
    dims = [cfg.decoder_base_dim * m for m in (mult[-1],) + mult[::-1]]
    up = cfg.temporal_downsample[::-1]
    self.conv_in = CausalConv3d(cfg.z_dim, dims[0], 3, padding=1, rngs=rngs)
    self.mid_block = MidBlock(dims[0], rngs=rngs)
    last = len(mult) - 1
    self.up_blocks = nnx.List([
        UpBlock(a, b, cfg.num_res_blocks, up[i] if i != last else False, i != last, rngs=rngs)
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:]))])
    self.norm_out = RMSNorm(dims[-1], rngs=rngs)
    self.conv_out = CausalConv3d(dims[-1], 3 * cfg.patch ** 2, 3, padding=1, rngs=rngs)

  def __call__(self, x, cache, first_chunk):
    x = self.mid_block(self.conv_in.cached(x, cache), cache)
    for blk in self.up_blocks:
      x = blk(x, cache, first_chunk)
    return self.conv_out.cached(jax.nn.silu(self.norm_out(x)), cache)


def patchify(x_BTHWC, p):
  """2x2 pixel patches to channels in Wan2.2's (c, r=w-sub, q=h-sub) order."""
  b, t, h, w, c = x_BTHWC.shape
  x = x_BTHWC.reshape(b, t, h // p, p, w // p, p, c).transpose(0, 1, 2, 4, 6, 5, 3)
  return x.reshape(b, t, h // p, w // p, c * p * p)


def unpatchify(x_BTHWC, p):
  b, t, h, w, cpp = x_BTHWC.shape
  x = x_BTHWC.reshape(b, t, h, w, cpp // (p * p), p, p).transpose(0, 1, 2, 6, 3, 5, 4)
  return x.reshape(b, t, h * p, w * p, cpp // (p * p))


class WanVAE(nnx.Module):
  def __init__(self, cfg: VAEConfig = VAEConfig(), *, rngs: nnx.Rngs):
    self.config = cfg
    self.encoder = Encoder(cfg, rngs=rngs)
    self.quant_conv = CausalConv3d(2 * cfg.z_dim, 2 * cfg.z_dim, 1, rngs=rngs)
    self.post_quant_conv = CausalConv3d(cfg.z_dim, cfg.z_dim, 1, rngs=rngs)
    self.decoder = Decoder(cfg, rngs=rngs)

  def encode(self, video_BTHWC: jax.Array) -> jax.Array:
    """Pixels in [-1, 1], T = 1 + 4k frames -> normalised latents [B, 1 + k, H/16, W/16, z]."""
    cfg = self.config
    t = video_BTHWC.shape[1]
    if (t - 1) % 4:
      raise ValueError(f"the Wan VAE encodes 1 + 4k frames, got {t}")
    x = patchify(video_BTHWC.astype(jnp.float32), cfg.patch)
    cache, outs = _Cache(), []
    for i in range(1 + (t - 1) // 4):
      cache.idx = 0
      outs.append(self.encoder(x[:, :1] if i == 0 else x[:, 1 + 4 * (i - 1):1 + 4 * i], cache))
    mu = self.quant_conv(jnp.concatenate(outs, 1))[..., :cfg.z_dim]
    return (mu - jnp.asarray(cfg.latents_mean)) / jnp.asarray(cfg.latents_std)

  def decode(self, latents_BTHWC: jax.Array) -> jax.Array:
    """Normalised latents [B, T', h, w, z] -> pixels [B, 1 + 4(T'-1), 16h, 16w, 3] in [-1, 1]."""
    cfg = self.config
    z = latents_BTHWC * jnp.asarray(cfg.latents_std) + jnp.asarray(cfg.latents_mean)
    x = self.post_quant_conv(z)
    cache, outs = _Cache(), []
    for i in range(x.shape[1]):
      cache.idx = 0
      outs.append(self.decoder(x[:, i:i + 1], cache, first_chunk=i == 0))
    return jnp.clip(unpatchify(jnp.concatenate(outs, 1), cfg.patch), -1.0, 1.0)


def _torch_key(path: tuple) -> str:
  """Our parameter path -> diffusers key (`kernel` is `weight`; resample convs sit at `.1`)."""
  names = [str(p) for p in path]
  if names[-1] == "kernel":
    names[-1] = "weight"
  if len(names) >= 2 and names[-2] == "resample":
    names.insert(-1, "1")
  return ".".join(names)


def _to_ours(w: np.ndarray, name: str) -> np.ndarray:
  if name == "gamma":
    return w.reshape(-1)
  if w.ndim == 5:   # Conv3d [O, I, kt, kh, kw] -> [kt, kh, kw, I, O]
    return w.transpose(2, 3, 4, 1, 0)
  if w.ndim == 4:   # Conv2d [O, I, kh, kw] -> [kh, kw, I, O]
    return w.transpose(2, 3, 1, 0)
  return w


def load_diffusers(model: WanVAE, source) -> WanVAE:
  """Strictly fill `model` from a diffusers `AutoencoderKLWan` state dict (Wan2.2 config)."""
  mapping = {_torch_key(path): (tuple(path), None, functools.partial(_to_ours, name=str(path[-1])))
             for path, _ in nnx.to_flat_state(nnx.state(model, nnx.Param))}
  return param_io.fill_params(model, mapping, source, "AutoencoderKLWan (diffusers) -> wam_jax VAE")
