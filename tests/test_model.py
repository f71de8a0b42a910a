"""The directed MoT's invariants on the full model (tiny, fp32)."""

import dataclasses

import numpy as np
import jax
import jax.numpy as jnp
import pytest
from flax import nnx

from conftest import randomize_heads, rel_err
from wam_jax import configs, losses
from wam_jax.batch import example_batch, observation, validate
from wam_jax.model import WorldActionModel


def noisy_inputs(batch, seed=0):
  n = losses.noise_batch(batch, jax.random.key(seed), configs.LossConfig())
  return n["future"], n["future_sigma"], n["actions"], n["action_sigma"]


@pytest.fixture(scope="module")
def forward(tiny_model):
  graphdef, params = nnx.split(tiny_model)

  @jax.jit
  def fwd(params, batch, future, fsig, actions, asig):
    return nnx.merge(graphdef, params)(batch, future, fsig, actions, asig)

  return lambda batch, *inputs: fwd(params, batch, *inputs)


@pytest.mark.parametrize("kernel", ["groups", "dense"])
def test_act_and_delta_see_no_future(tiny_cfg, tiny_batch, kernel):
  model = randomize_heads(WorldActionModel(dataclasses.replace(tiny_cfg, attention_kernel=kernel),
                                           rngs=nnx.Rngs(0)))
  _, fsig, actions, asig = noisy_inputs(tiny_batch)
  w = jax.random.normal(jax.random.key(3), (4, 32, 80))

  def observed_outputs(noisy_future, clean_future):
    batch = dict(tiny_batch, future_latents=clean_future)
    n = losses.noise_batch(batch, jax.random.key(0), configs.LossConfig())
    out = model(batch, noisy_future + n["future"], fsig, actions, asig)
    return jnp.sum(out.action_velocity * w) + jnp.sum(out.delta ** 2)

  g_noisy, g_clean = jax.grad(observed_outputs, argnums=(0, 1))(
      jnp.zeros_like(tiny_batch["future_latents"]), tiny_batch["future_latents"])
  assert float(jnp.max(jnp.abs(g_noisy))) == 0.0
  assert float(jnp.max(jnp.abs(g_clean))) == 0.0

  def video_outputs(noisy_future):  # the same path does carry gradient to F outputs
    return jnp.sum(model(tiny_batch, noisy_future, fsig, actions, asig).video_velocity ** 2)
  assert float(jnp.max(jnp.abs(jax.grad(video_outputs)(noisy_inputs(tiny_batch)[0])))) > 0


def test_video_stream_ignores_action_tokens(forward, tiny_batch):
  future, fsig, actions, asig = noisy_inputs(tiny_batch)
  a = forward(tiny_batch, future, fsig, actions, asig)
  other = jax.random.normal(jax.random.key(9), actions.shape)
  b = forward(tiny_batch, future, fsig, other, jnp.full_like(asig, 0.3))
  np.testing.assert_array_equal(a.delta, b.delta)
  np.testing.assert_array_equal(a.video_velocity, b.video_velocity)
  for k in a.taps:
    np.testing.assert_array_equal(a.taps[k], b.taps[k])
  assert rel_err(a.action_velocity, b.action_velocity) > 1e-2  # actions did change


@pytest.mark.parametrize("kernel", ["groups", "dense"])
def test_cached_prefill_and_action_step_equal_training_forward(tiny_cfg, tiny_batch, kernel):
  cfg = dataclasses.replace(tiny_cfg, attention_kernel=kernel)
  model = randomize_heads(WorldActionModel(cfg, rngs=nnx.Rngs(0)))
  future, fsig, actions, asig = noisy_inputs(tiny_batch, seed=4)
  full = model(tiny_batch, future, fsig, actions, asig, align=False, student=False)
  cache = model.prefill(observation(tiny_batch))
  step = model.action_velocity(cache, actions, asig)
  err = rel_err(step, full.action_velocity)
  print(f"{kernel}: cached vs training-path action velocity, max rel err {err:.2e}")
  assert err <= 1e-5


def test_dense_and_group_kernels_agree_on_the_model(tiny_cfg, tiny_batch):
  inputs = noisy_inputs(tiny_batch, seed=5)
  outs = [randomize_heads(WorldActionModel(dataclasses.replace(tiny_cfg, attention_kernel=k),
                                           rngs=nnx.Rngs(0)))(tiny_batch, *inputs)
          for k in ("dense", "groups")]
  for name in ("video_velocity", "action_velocity", "delta", "descriptor"):
    assert rel_err(getattr(outs[1], name), getattr(outs[0], name)) <= 1e-5, name


def test_outputs_and_taps_have_design_shapes(forward, tiny_cfg, tiny_batch):
  out = forward(tiny_batch, *noisy_inputs(tiny_batch))
  lat = (tiny_cfg.latent_height, tiny_cfg.latent_width, tiny_cfg.latent_channels)
  assert out.video_velocity.shape == (4, 8, *lat)
  assert out.delta.shape == (4, 8, *lat)
  assert out.action_velocity.shape == (4, 32, 80)
  assert out.descriptor.shape == (4, 1430)
  p = tiny_cfg.tokens_per_frame
  assert out.taps["align_source"].shape == out.taps["align_target"].shape == (4, p, tiny_cfg.video_dim)
  assert np.isfinite(np.asarray(out.action_velocity)).all()


def test_vlm_context_padding_holes_and_overflow(tiny_model, tiny_cfg, tiny_batch):
  obs = observation(tiny_batch)
  n = 10
  short = dict(obs, vlm_context=obs["vlm_context"][:, :n], vlm_mask=jnp.ones((4, n), bool))
  padded = dict(obs, vlm_context=obs["vlm_context"].at[:, n:].set(5.0),
                vlm_mask=jnp.arange(tiny_cfg.vlm_len)[None].repeat(4, 0) < n)
  a, b = tiny_model.prefill(short), tiny_model.prefill(padded)
  np.testing.assert_array_equal(a["ctx_len"], 1 + n)
  np.testing.assert_array_equal(b["ctx_len"], 1 + n)
  np.testing.assert_allclose(a["ctx_k"][:, :, :1 + n], b["ctx_k"][:, :, :1 + n], atol=1e-6)
  # Holes in the mask: valid tokens are gathered to the front, so the result equals the
  # same tokens given left-aligned.
  holes = jnp.zeros((4, tiny_cfg.vlm_len), bool).at[:, 3:20:2].set(True)
  scattered = dict(obs, vlm_mask=holes)
  idx = jnp.arange(3, 20, 2)
  aligned = dict(obs, vlm_context=obs["vlm_context"][:, idx], vlm_mask=jnp.ones((4, len(idx)), bool))
  x = jax.random.normal(jax.random.key(0), (4, 32, 80))
  sig = jnp.full((4, 32), 0.5)
  va = tiny_model.action_velocity(tiny_model.prefill(scattered), x, sig)
  vb = tiny_model.action_velocity(tiny_model.prefill(aligned), x, sig)
  np.testing.assert_allclose(va, vb, rtol=1e-5, atol=1e-6)
  vc = tiny_model.action_velocity(tiny_model.prefill(dict(obs, vlm_mask=~holes)), x, sig)
  assert rel_err(vc, va) > 1e-3  # the mask matters
  too_long = dict(obs, vlm_context=jnp.zeros((4, tiny_cfg.vlm_len + 1, tiny_cfg.vlm_dim)),
                  vlm_mask=jnp.ones((4, tiny_cfg.vlm_len + 1), bool))
  with pytest.raises(ValueError, match="never truncated"):
    tiny_model.prefill(too_long)


def test_bf16_compute_tracks_fp32(tiny_cfg, tiny_batch):
  inputs = noisy_inputs(tiny_batch, seed=6)
  f32 = randomize_heads(WorldActionModel(tiny_cfg, rngs=nnx.Rngs(0)))
  bf16 = randomize_heads(WorldActionModel(dataclasses.replace(tiny_cfg, dtype="bfloat16"),
                                          rngs=nnx.Rngs(0)))
  a, b = f32(tiny_batch, *inputs), bf16(tiny_batch, *inputs)
  assert b.action_velocity.dtype == jnp.float32  # heads and residual stream stay fp32
  for name in ("video_velocity", "action_velocity", "delta"):
    err = rel_err(getattr(b, name), getattr(a, name))
    assert 0 < err < 3e-2, (name, err)


def test_batch_validation_names_the_field(tiny_cfg):
  batch = example_batch(tiny_cfg, 2)
  validate(batch, tiny_cfg)
  bad = dict(batch, actions=batch["actions"][:, :16])
  del bad["state"]
  with pytest.raises(ValueError, match=r"missing field 'state'.*actions: shape \(2, 16, 80\)"):
    validate(bad, tiny_cfg)
  with pytest.raises(ValueError, match="latents of shape"):
    WorldActionModel(tiny_cfg, rngs=nnx.Rngs(0)).embed_frames(jnp.zeros((1, 3, 5, 6, 16)))


def test_example_batch_is_realistic(tiny_cfg):
  b = example_batch(tiny_cfg, 6, seed=1)
  assert b["action_mask"].any() and not b["action_mask"].all()
  assert not b["future_valid"].all() and b["future_valid"][:, 0].any()
  assert (b["actions"][~b["action_mask"]] == 0).all()
  assert len(set(b["source"].tolist())) == 4
  assert b["descriptor_valid"].any() and not b["descriptor_valid"].all()
