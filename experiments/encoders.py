"""The real frozen encoders behind the feature-cache interface (uint8 canvases -> latents).

`wan_vae_encoder` wraps the Wan2.2 VAE port for `input_pipeline.latents.write`: each canvas
is encoded alone through the causal first-frame path (DESIGN §3), jitted once per batch
shape. The fingerprint hashes the configuration and every parameter, so latents cached with
other weights are refused.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from wam_jax.vae import WanVAE


def params_fingerprint(model: nnx.Module, extra: dict) -> str:
  h = hashlib.sha256(json.dumps(extra, sort_keys=True, default=str).encode())
  for path, leaf in sorted(nnx.to_flat_state(nnx.state(model, nnx.Param)), key=lambda x: x[0]):
    h.update("/".join(map(str, path)).encode())
    h.update(np.asarray(leaf.get_value()).tobytes())
  return h.hexdigest()[:16]


def wan_vae_encoder(model: WanVAE):
  graphdef, params = nnx.split(model)

  @jax.jit
  def run(params, x_NHWC):
    frames = (x_NHWC.astype(jnp.float32) / 127.5 - 1.0)[:, None]   # [N, 1, H, W, 3] in [-1, 1]
    return nnx.merge(graphdef, params).encode(frames)[:, 0]

  def encode(canvases: np.ndarray) -> np.ndarray:
    return np.asarray(run(params, jnp.asarray(canvases)))

  cfg = dataclasses.asdict(model.config)
  return encode, "wan22-vae-" + params_fingerprint(model, cfg)
