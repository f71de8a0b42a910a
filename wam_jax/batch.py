"""The training batch (DESIGN §3) as a flat dict of arrays, its spec, and a synthetic batch.

Latents are channels-last: a canvas encodes to [h, w, 48] = [16, 24, 48] (Wan's [48, 16, 24]
transposed). Observation keys are the subset inference needs.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import jax
import jax.numpy as jnp

from wam_jax.configs import ModelConfig

SOURCES = ("robot", "umi", "ego2robot", "ego")
OBSERVATION_KEYS = ("observed_latents", "state", "t5_embedding", "vlm_context", "vlm_mask",
                    "action_mask")


def spec(cfg: ModelConfig, batch_size: int) -> dict[str, jax.ShapeDtypeStruct]:
  """Shapes and dtypes of every batch field."""
  b, lat = batch_size, (cfg.latent_height, cfg.latent_width, cfg.latent_channels)
  f32, s = jnp.float32, jax.ShapeDtypeStruct
  return {
      "observed_latents": s((b, 3, *lat), f32),        # anchor, recent, current
      "future_latents": s((b, cfg.num_future, *lat), f32),
      "future_valid": s((b, cfg.num_future), jnp.bool_),
      "actions": s((b, cfg.action_horizon, cfg.canonical_dim), f32),
      "action_mask": s((b, cfg.action_horizon, cfg.canonical_dim), jnp.bool_),
      "state": s((b, cfg.canonical_dim), f32),
      "t5_embedding": s((b, cfg.t5_len, cfg.text_dim), f32),
      "vlm_context": s((b, cfg.vlm_len, cfg.vlm_dim), f32),
      "vlm_mask": s((b, cfg.vlm_len), jnp.bool_),
      "source": s((b,), jnp.int32),
      "descriptor": s((b, cfg.descriptor_dim), f32),
      "descriptor_valid": s((b,), jnp.bool_),
  }


def validate(batch: Mapping[str, jax.Array], cfg: ModelConfig) -> None:
  """Raise a ValueError naming every missing or misshapen field."""
  expected = spec(cfg, next(iter(batch.values())).shape[0])
  problems = [f"missing field {k!r}" for k in expected if k not in batch]
  problems += [f"{k}: shape {tuple(batch[k].shape)}, expected {v.shape}"
               for k, v in expected.items() if k in batch and tuple(batch[k].shape) != v.shape]
  if problems:
    raise ValueError("batch does not match the DESIGN §3 layout: " + "; ".join(problems))


def observation(batch: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
  return {k: batch[k] for k in OBSERVATION_KEYS}


def example_batch(cfg: ModelConfig, batch_size: int, seed: int = 0) -> dict[str, np.ndarray]:
  """A random batch in the DESIGN §3 layout with realistic masks, never zeros.

  Samples alternate embodiments (single-arm EEF + gripper, bimanual joints + grippers) so
  masks differ; some samples end inside the window (masked action tail, invalid future
  slices); VLM contexts have varying valid lengths; T5 embeddings are zero past the prompt.
  """
  rng = np.random.default_rng(seed)
  shapes = spec(cfg, batch_size)
  out = {k: rng.standard_normal(v.shape).astype(np.float32)
         for k, v in shapes.items() if v.dtype == jnp.float32}
  b, h, d = batch_size, cfg.action_horizon, cfg.canonical_dim
  dims = np.zeros((b, d), bool)
  for i in range(b):
    if i % 2 == 0:   # single arm: EEF (6 relative dims used) + gripper, left slots
      dims[i, 7:13] = dims[i, 16] = True
    else:            # bimanual joints + grippers
      dims[i, 0:7] = dims[i, 40:47] = dims[i, 16] = dims[i, 56] = True
  # Steps until the episode ends: every third sample ends inside the window.
  steps_left = np.where(np.arange(b) % 3 == 1, rng.integers(h // 2, h, size=b),
                        rng.integers(h, 2 * h, size=b))
  step_valid = np.arange(h)[None] < steps_left[:, None]
  out["action_mask"] = step_valid[:, :, None] & dims[:, None, :]
  out["actions"] = np.where(out["action_mask"], np.tanh(out["actions"]), 0).astype(np.float32)
  out["state"] = np.where(dims, out["state"], 0).astype(np.float32)
  offsets = cfg.future_stride * np.arange(1, cfg.num_future + 1)
  out["future_valid"] = offsets[None] <= steps_left[:, None]
  prompt = rng.integers(1, cfg.t5_len + 1, size=b)
  out["t5_embedding"] *= (np.arange(cfg.t5_len)[None] < prompt[:, None])[..., None]
  vlm_len = rng.integers(1, cfg.vlm_len + 1, size=b)
  out["vlm_mask"] = np.arange(cfg.vlm_len)[None] < vlm_len[:, None]
  out["vlm_context"] *= out["vlm_mask"][..., None]
  out["source"] = (np.arange(b) % len(SOURCES)).astype(np.int32)
  desc = out["descriptor"]
  out["descriptor"] = (desc / np.linalg.norm(desc, axis=-1, keepdims=True)).astype(np.float32)
  out["descriptor_valid"] = np.arange(b) % 3 != 2
  return out
