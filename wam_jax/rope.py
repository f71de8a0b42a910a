"""Wan's 3D rotary embedding computed from (f, h, w) positions.

Head dim d splits into d - 4(d//6) / 2(d//6) / 2(d//6) channels for f / h / w (44/42/42 at
d = 128); channel pairs (2i, 2i+1) rotate together. Tables are computed from positions in
float64 on the host (positions are static per layout), so fractional positions — the
action tokens sit between latent frames — are exact, and integer positions reproduce Wan's
1024-row lookup table bit for bit.
"""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp

from wam_jax.configs import ModelConfig


def axis_dims(head_dim: int) -> tuple[int, int, int]:
  hw = 2 * (head_dim // 6)
  return head_dim - 2 * hw, hw, hw


def frame_positions(cfg: ModelConfig, frames) -> np.ndarray:
  """(f, h, w) of every token of the given latent frames, row-major grid: [n*P, 3]."""
  gh, gw = cfg.grid
  h, w = np.meshgrid(np.arange(gh), np.arange(gw), indexing="ij")
  per_frame = [np.stack([np.full(gh * gw, f, np.float64), h.ravel(), w.ravel()], -1)
               for f in frames]
  return np.concatenate(per_frame, 0).astype(np.float64)


def action_positions(cfg: ModelConfig) -> np.ndarray:
  """Action step j sits at f = 2 + (j+1)/4 (between C and the future slices), grid centre."""
  gh, gw = cfg.grid
  j = np.arange(cfg.action_horizon, dtype=np.float64)
  f = 2.0 + (j + 1.0) / cfg.future_stride
  return np.stack([f, np.full_like(f, (gh - 1) / 2), np.full_like(f, (gw - 1) / 2)], -1)


def tables(positions: np.ndarray, head_dim: int, theta: float) -> tuple[np.ndarray, np.ndarray]:
  """cos, sin [L, head_dim/2] (float32) for positions [L, 3]."""
  angles = []
  for axis, dim in enumerate(axis_dims(head_dim)):
    inv = 1.0 / theta ** (np.arange(0, dim, 2, dtype=np.float64) / dim)
    angles.append(np.outer(positions[:, axis], inv))
  angle = np.concatenate(angles, -1)
  return np.cos(angle).astype(np.float32), np.sin(angle).astype(np.float32)


def apply(x_BLHK: jax.Array, cos_LK: jax.Array, sin_LK: jax.Array) -> jax.Array:
  """Rotate adjacent channel pairs of x [B, L, ..., K] (any axes between tokens and channels,
  e.g. heads, or q|k and heads) by per-token angles [L, K/2].

  As x * cos + swap(x) * (-sin, sin) with swap a reversal of each pair: the same products and
  sums as the rotation (bit for bit), but elementwise, so XLA fuses it into the producer (the
  q|k norm) where a stack of the two halves was a concatenate kernel of its own.
  """
  dtype = x_BLHK.dtype
  x = x_BLHK.astype(jnp.float32).reshape(*x_BLHK.shape[:-1], -1, 2)
  per_token = (1, cos_LK.shape[0]) + (1,) * (x_BLHK.ndim - 3) + (cos_LK.shape[1], 1)
  cos = jnp.asarray(cos_LK).reshape(per_token)
  sin = jnp.asarray(sin_LK).reshape(per_token) * jnp.array([-1.0, 1.0], jnp.float32)
  out = x * cos + jax.lax.rev(x, (x.ndim - 1,)) * sin
  return out.reshape(x_BLHK.shape).astype(dtype)
