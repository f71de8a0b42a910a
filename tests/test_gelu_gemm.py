"""The FFN up-projection + GELU kernel, and the fused action loop that uses it."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wam_jax import configs, gelu_gemm, inference, layers, serving
from wam_jax.batch import example_batch, observation
from test_residual_norm import _model


def _inputs(m, i, n, seed=0):
  k = jax.random.split(jax.random.key(seed), 3)
  return (jax.random.normal(k[0], (m, i)), jax.random.normal(k[1], (i, n)) / i ** 0.5,
          jax.random.normal(k[2], (n,)))


@pytest.mark.parametrize("bias", [True, False])
def test_kernel_equals_the_unfused_math(bias):
  """Several output programs and input steps (block_k < I): GELU(x @ W + b) as `layers`
  writes it, in fp32 and to bf16 rounding in bf16."""
  x, w, b = _inputs(32, 256, 128)
  b = b if bias else None
  want = layers.gelu_tanh(jnp.dot(x, w, precision="highest") + (0.0 if b is None else b))
  assert float(jnp.abs(want).max()) > 1.0
  got = gelu_gemm.gelu_gemm(x, w, b, jnp.float32, block_n=32, block_k=64, interpret=True)
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  got16 = gelu_gemm.gelu_gemm(x, w, b, jnp.bfloat16, block_n=16, block_k=128, interpret=True)
  assert got16.dtype == jnp.bfloat16
  np.testing.assert_allclose(got16.astype(jnp.float32),
                             gelu_gemm.reference(x, w, b, jnp.bfloat16).astype(jnp.float32),
                             rtol=2e-2, atol=2e-2)


def test_unsupported_shapes_fall_back_to_jnp():
  x, w, b = _inputs(24, 64, 48)  # 24 rows: not a Triton dot tile
  assert "powers of two" in gelu_gemm.supports(x, w, 16, 64)
  with pytest.raises(ValueError, match="gelu_gemm: rows 24"):
    gelu_gemm.gelu_gemm(x, w, b, jnp.float32)
  np.testing.assert_array_equal(gelu_gemm.apply(x, w, b, jnp.float32),
                                gelu_gemm.reference(x, w, b, jnp.float32))
  assert "kernel of 32 rows" in gelu_gemm.supports(x[:16], w[:32], 16, 16)
  assert "256 rows" in gelu_gemm.supports(jnp.zeros((256, 64)), w, 16, 64)
  assert gelu_gemm.tile(4096, 32) == 32 and gelu_gemm.tile(48, 128) == 16
  assert gelu_gemm.tile(64, 128) == 64


def test_the_kernel_needs_the_fused_block():
  with pytest.raises(ValueError, match="action_fused_residual"):
    configs.get("tiny", action_gelu_kernel=True)


def test_fused_action_velocity_with_the_kernel_equals_unfused():
  """The action expert's velocity with the GELU kernel in the fused block equals the XLA
  composition (fp32; the tiny model's 64 rows x 64 -> 128 FFN fit the kernel's tiles, so
  the interpreted kernel, not the jnp fallback, runs), in both layouts."""
  model = _model("float32", "xla")
  base = model.config
  obs = observation(example_batch(base, 2, seed=1))
  cache = inference.prefill(model, obs)
  x = jax.random.normal(jax.random.key(0), cache["action_mask"].shape)
  sigma = jnp.broadcast_to(jnp.linspace(0.1, 0.9, base.action_horizon), x.shape[:2])
  h = jnp.zeros((2 * base.action_horizon, base.action_dim))
  fc1 = model.blocks.action.ffn.fc1.kernel[...][0]
  assert gelu_gemm.supports(h, fc1, gelu_gemm.tile(fc1.shape[1], 32),
                            gelu_gemm.tile(fc1.shape[0], 128)) is None
  ref = model.action_velocity(cache, x, sigma)
  model.config = dataclasses.replace(base, action_fused_residual=True, action_gelu_kernel=True)
  served = serving.prepare(model)
  for m, c in ((model, cache), (served, inference.prefill(served, obs))):
    got = m.action_velocity(c, x, sigma)
    err = float(jnp.abs(got - ref).max() / jnp.abs(ref).max())
    assert err < 1e-5, err
