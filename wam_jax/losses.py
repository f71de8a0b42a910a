"""Flow-matching noising and the five training objectives (DESIGN §1, §6).

y_sigma = (1 - sigma) y + sigma eps, target v = eps - y. Video sigma = shift(u), one per
sample (shared by its future slices); action sigma = 0.999 Beta(1.5, 1) + 0.001 per sample,
broadcast per token so that training-time RTC prefixes can sit at sigma = 0.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp

from wam_jax.configs import LossConfig
from wam_jax.model import WorldActionModel


def shift(u: jax.Array, s: float) -> jax.Array:
  return s * u / (1.0 + (s - 1.0) * u)


def sample_video_sigma(rng, batch_size: int, cfg: LossConfig) -> jax.Array:
  return shift(jax.random.uniform(rng, (batch_size,)), cfg.video_shift)


def sample_action_sigma(rng, batch_size: int, cfg: LossConfig) -> jax.Array:
  a, b = cfg.action_beta
  return 0.999 * jax.random.beta(rng, a, b, (batch_size,)) + 0.001


def rtc_prefix(rng, action_mask_BTA: jax.Array, max_prefix: int) -> jax.Array:
  """Per-sample prefix d ~ U{0..max_prefix}, capped so one valid step stays supervised: [B, T]."""
  b, t = action_mask_BTA.shape[:2]
  valid_steps = jnp.sum(jnp.any(action_mask_BTA, -1), -1)
  d = jax.random.randint(rng, (b,), 0, max_prefix + 1)
  d = jnp.minimum(d, jnp.maximum(valid_steps - 1, 0))
  return jnp.arange(t)[None] < d[:, None]


def _masked_mean(x, mask):
  mask = jnp.broadcast_to(mask, x.shape).astype(jnp.float32)
  return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def noise_batch(batch: Mapping[str, jax.Array], rng, cfg: LossConfig):
  """All stochastic inputs of one step: noisy futures/actions, their sigmas and targets."""
  r_sv, r_ev, r_sa, r_ea, r_rtc = jax.random.split(rng, 5)
  z, a = batch["future_latents"], batch["actions"]
  b = z.shape[0]
  sigma_v = sample_video_sigma(r_sv, b, cfg)
  eps_v = jax.random.normal(r_ev, z.shape, jnp.float32)
  sv = sigma_v[:, None, None, None, None]
  sigma_a = sample_action_sigma(r_sa, b, cfg)
  eps_a = jax.random.normal(r_ea, a.shape, jnp.float32)
  prefix = (rtc_prefix(r_rtc, batch["action_mask"], cfg.rtc_max_prefix)
            if cfg.rtc_max_prefix > 0 else jnp.zeros(a.shape[:2], bool))
  sigma_tok = jnp.where(prefix, 0.0, sigma_a[:, None])
  noisy_a = (1.0 - sigma_tok[..., None]) * a + sigma_tok[..., None] * eps_a
  return {
      "future": (1.0 - sv) * z + sv * eps_v,
      "future_sigma": jnp.broadcast_to(sigma_v[:, None], batch["future_valid"].shape),
      "video_target": eps_v - z,
      "actions": noisy_a,
      "action_sigma": sigma_tok,
      "action_target": eps_a - a,
      "prefix": prefix,
  }


def total_loss(model: WorldActionModel, batch: Mapping[str, jax.Array], rng,
               cfg: LossConfig = LossConfig()) -> tuple[jax.Array, dict[str, jax.Array]]:
  """Weighted sum of L_video, L_action, L_delta, L_align, L_4D; every term a metric."""
  n = noise_batch(batch, rng, cfg)
  use_student = cfg.fourd_weight > 0
  out = model(batch, n["future"], n["future_sigma"], n["actions"], n["action_sigma"],
              align=cfg.align_weight > 0, student=use_student)
  fvalid = batch["future_valid"][:, :, None, None, None]

  l_video = _masked_mean(jnp.square(out.video_velocity - n["video_target"]), fvalid)

  # Action: per-sample masked MSE over supervised (step, dim), times the source weight.
  sup = batch["action_mask"] & ~n["prefix"][..., None]
  err = jnp.square(out.action_velocity - n["action_target"]) * sup
  count = jnp.sum(sup, (1, 2))
  per_sample = jnp.sum(err, (1, 2)) / jnp.maximum(count, 1)
  weight = jnp.asarray(cfg.source_weights, jnp.float32)[batch["source"]]
  has = (count > 0).astype(jnp.float32)
  l_action = jnp.sum(weight * per_sample * has) / jnp.maximum(jnp.sum(has), 1.0)

  # Delta: adjacent clean-latent differences, z_{t+0} = current latent.
  z = batch["future_latents"]
  prev = jnp.concatenate([batch["observed_latents"][:, 2:3], z[:, :-1]], 1)
  l_delta = _masked_mean(jnp.square(out.delta - (z - prev)), fvalid)

  metrics = {"loss/video": l_video, "loss/action": l_action, "loss/delta": l_delta}
  total = cfg.video_weight * l_video + cfg.action_weight * l_action + cfg.delta_weight * l_delta

  if cfg.align_weight > 0:
    src = out.taps["align_source"]
    tgt = jax.lax.stop_gradient(out.taps["align_target"])
    cos = jnp.sum(src * tgt, -1) / (
        jnp.linalg.norm(src, axis=-1) * jnp.linalg.norm(tgt, axis=-1) + 1e-6)
    l_align = _masked_mean(1.0 - cos, batch["future_valid"][:, -1:])
    metrics["loss/align"] = l_align
    total = total + cfg.align_weight * l_align

  if use_student:
    diff = out.descriptor - jax.lax.stop_gradient(batch["descriptor"])
    per = jnp.mean(jnp.square(diff), -1)
    l_4d = _masked_mean(per, batch["descriptor_valid"])
    metrics["loss/4d"] = l_4d
    total = total + cfg.fourd_weight * l_4d

  metrics["loss/total"] = total
  return total, metrics
