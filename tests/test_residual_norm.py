"""The fused residual-add + norm kernel and the action loop built on it."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from conftest import randomize_heads
from wam_jax import configs, inference, layers, residual_norm, serving
from wam_jax.batch import example_batch, observation
from wam_jax.model import WorldActionModel

Rows = residual_norm.Rows


def _inputs(j, m, d, seed=0):
  k = jax.random.split(jax.random.key(seed), 6)
  return (jax.random.normal(k[0], (j, m, d)), jax.random.normal(k[1], (d,)).astype(jnp.bfloat16),
          3.0 * jax.random.normal(k[2], (m, d)), jax.random.normal(k[3], (m, 6, d)),
          jax.random.normal(k[4], (6, d)).astype(jnp.bfloat16), jax.random.normal(k[5], (2, d)))


def test_reference_is_the_unfused_math():
  """reference = residual + gate * (projection + bias), then adaLN or affine LayerNorm, as
  `layers` writes them (one time segment per token)."""
  p, bias, x, e0, mod, wb = _inputs(8, 32, 64)
  table = mod.astype(jnp.float32)[None] + e0  # DiTBlock.mod, per token
  y = x + (p.sum(0) + bias.astype(jnp.float32)) * table[:, 2]
  ada = layers.adaln(y[None], table[None, :, 0], table[None, :, 1], 1e-6)[0]
  got_y, got_h = residual_norm.reference(p, bias, x, Rows(mod, 2, e0), Rows(mod, 1, e0, True),
                                         Rows(mod, 0, e0), 1e-6, jnp.float32)
  np.testing.assert_allclose(got_y, y, rtol=1e-6, atol=1e-5)
  np.testing.assert_allclose(got_h, ada, rtol=1e-5, atol=1e-5)
  norm = layers.LayerNorm(64, 1e-6, rngs=nnx.Rngs(0))
  norm.scale[...], norm.bias[...] = wb[0], wb[1]
  y2 = x + p.sum(0) + bias.astype(jnp.float32)
  got_y, got_h = residual_norm.reference(p, bias, x, None, Rows(wb[0]), Rows(wb[1]), 1e-6,
                                         jnp.float32)
  np.testing.assert_allclose(got_y, y2, rtol=1e-6, atol=1e-5)
  np.testing.assert_allclose(got_h, norm(y2), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("j,m,d", [(8, 32, 256), (16, 4, 64), (1, 8, 32)])
def test_kernel_equals_reference(j, m, d):
  p, bias, x, e0, mod, wb = _inputs(j, m, d, seed=j)
  for args in ((Rows(mod, 5, e0), Rows(mod, 1, e0, True), Rows(mod, 0, e0)),
               (None, Rows(wb[0]), Rows(wb[1]))):
    ref = residual_norm.reference(p, bias, x, *args, 1e-6, jnp.bfloat16)
    got = residual_norm.residual_norm(p, bias, x, *args, 1e-6, jnp.bfloat16, interpret=True)
    np.testing.assert_allclose(got[0], ref[0], rtol=1e-6, atol=1e-5)
    assert got[1].dtype == jnp.bfloat16
    # bf16 outputs: at most a rounding step apart (the kernel sums in another order)
    np.testing.assert_allclose(np.asarray(got[1], np.float32), np.asarray(ref[1], np.float32),
                               rtol=8e-3, atol=8e-3)


def test_unsupported_widths_fall_back_to_jnp():
  p, bias, x, e0, mod, _ = _inputs(8, 4, 48)
  assert residual_norm.supports(p) is not None
  args = (Rows(mod, 2, e0), Rows(mod, 1, e0, True), Rows(mod, 0, e0), 1e-6, jnp.float32)
  with pytest.raises(ValueError, match="powers of two"):
    residual_norm.residual_norm(p, bias, x, *args)
  np.testing.assert_array_equal(residual_norm.apply(p, bias, x, *args)[1],
                                residual_norm.reference(p, bias, x, *args)[1])


def test_partials_sum_to_the_product():
  k = jax.random.split(jax.random.key(1), 2)
  x, w = jax.random.normal(k[0], (32, 40)), jax.random.normal(k[1], (40, 64))
  j = residual_norm.splits_for(40, 16)
  assert j == 8 and residual_norm.splits_for(3072, 8) == 8  # largest power of two <= 16 dividing 40
  p = residual_norm.partials(x, w, j, jnp.float32)
  assert p.shape == (8, 32, 64)
  np.testing.assert_allclose(p[3], x[:, 15:20] @ w[15:20], rtol=1e-5, atol=1e-4)
  np.testing.assert_allclose(p.sum(0), jnp.dot(x, w, precision="highest"), rtol=1e-5, atol=1e-3)


def _model(dtype: str, impl: str) -> WorldActionModel:
  """Tiny, heads and the action expert's biases and norm3 affine made non-trivial (zeros
  and ones at init would hide a dropped term)."""
  cfg = configs.get("tiny", canvas_width=128, dtype=dtype, action_attention_impl=impl)
  model = randomize_heads(WorldActionModel(cfg, rngs=nnx.Rngs(0)))
  a = model.blocks.action
  for i, v in enumerate((a.self_attn.o.bias, a.cross_attn.o.bias, a.ffn.fc2.bias, a.norm3.scale,
                         a.norm3.bias, a.ffn.fc1.bias)):
    v[...] = v[...] + 0.2 * jax.random.normal(jax.random.key(10 + i), v[...].shape)
  return model


def velocity_in_both_layouts(model: WorldActionModel, tol: float, **overrides):
  """Asserts the action velocity with config `overrides` equals `model`'s as it is, in the
  training layout (a layer scan) and in the serving layout (per-layer weights), to `tol` of
  the largest value; returns the served model."""
  base = model.config
  obs = observation(example_batch(base, 2, seed=1))
  cache = inference.prefill(model, obs)
  x = jax.random.normal(jax.random.key(0), cache["action_mask"].shape)
  sigma = jnp.broadcast_to(jnp.linspace(0.1, 0.9, base.action_horizon), x.shape[:2])
  ref = model.action_velocity(cache, x, sigma)
  assert float(jnp.abs(ref).max()) > 1.0
  model.config = dataclasses.replace(base, **overrides)
  served = serving.prepare(model)
  for m, c in ((model, cache), (served, inference.prefill(served, obs))):
    got = m.action_velocity(c, x, sigma)
    err = float(jnp.abs(got - ref).max() / jnp.abs(ref).max())
    assert err < tol, err
  return served


@pytest.mark.parametrize("dtype,impl", [("float32", "xla"), ("bfloat16", "pallas")])
def test_fused_action_velocity_equals_unfused(dtype, impl):
  """The action expert's velocity with the fused kernels equals the XLA composition in both
  layouts: to fp32 rounding in fp32, to bf16 rounding in bf16 (the unfused path rounds each
  projection)."""
  velocity_in_both_layouts(_model(dtype, impl), 1e-5 if dtype == "float32" else 2e-2,
                           action_fused_residual=True)


def test_fused_planner_is_traced_once_and_matches():
  """A served Planner with the fused loop: the chunk equals the unfused planner's (fp32), and
  a second call with new inputs reuses the compiled program."""
  model = _model("float32", "xla")
  obs = observation(example_batch(model.config, 1, seed=2))
  ref = inference.Planner(model, 3).plan(obs, jax.random.key(4))
  model.config = dataclasses.replace(model.config, action_fused_residual=True)
  planner = inference.Planner(model, 3)
  got = planner.plan(obs, jax.random.key(4))
  np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-4)
  planner.plan(observation(example_batch(model.config, 1, seed=3)), jax.random.key(5))
  assert planner.plan_programs == 1
