"""The decode-step GEMM kernels (GELU; square sums for the norms in the attention kernel),
and the fused action loop that uses them."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wam_jax import configs, decode_attention, layers, row_gemm
from test_residual_norm import _model, velocity_in_both_layouts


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
  got = row_gemm.gelu_gemm(x, w, b, jnp.float32, block_n=32, block_k=64, interpret=True)
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  got16 = row_gemm.gelu_gemm(x, w, b, jnp.bfloat16, block_n=16, block_k=128, interpret=True)
  assert got16.dtype == jnp.bfloat16
  np.testing.assert_allclose(got16.astype(jnp.float32),
                             row_gemm.gelu_reference(x, w, b, jnp.bfloat16).astype(jnp.float32),
                             rtol=2e-2, atol=2e-2)


def test_unsupported_shapes_fall_back_to_jnp():
  x, w, b = _inputs(24, 64, 48)  # 24 rows: not a Triton dot tile
  assert "powers of two" in row_gemm.supports(x, w, 16, 64)
  with pytest.raises(ValueError, match="gelu_gemm: rows 24"):
    row_gemm.gelu_gemm(x, w, b, jnp.float32)
  np.testing.assert_array_equal(row_gemm.gelu(x, w, b, jnp.float32),
                                row_gemm.gelu_reference(x, w, b, jnp.float32))
  assert "kernel of 32 rows" in row_gemm.supports(x[:16], w[:32], 16, 16)
  assert "256 rows" in row_gemm.supports(jnp.zeros((256, 64)), w, 16, 64)
  assert row_gemm.tile(4096, 32) == 32 and row_gemm.tile(48, 128) == 16
  assert row_gemm.tile(64, 128) == 64


def test_the_kernels_need_the_fused_block():
  with pytest.raises(ValueError, match="action_fused_residual"):
    configs.get("tiny", action_gelu_kernel=True)
  with pytest.raises(ValueError, match="action_attention_impl='pallas'"):
    configs.get("tiny", action_fused_residual=True, action_norm_kernel=True)


def test_fused_action_velocity_with_the_kernel_equals_unfused():
  """The action expert's velocity with the GELU kernel in the fused block equals the XLA
  composition (fp32; the tiny model's 64 rows x 64 -> 128 FFN fit the kernel's tiles, so
  the interpreted kernel, not the jnp fallback, runs), in both layouts."""
  model = _model("float32", "xla")
  h = jnp.zeros((2 * model.config.action_horizon, model.config.action_dim))
  fc1 = model.blocks.action.ffn.fc1.kernel[...][0]
  assert row_gemm.supports(h, fc1, row_gemm.tile(fc1.shape[1], 32),
                           row_gemm.tile(fc1.shape[0], 128)) is None
  velocity_in_both_layouts(model, 1e-5, action_fused_residual=True, action_gelu_kernel=True)


def test_norm_gemm_leaves_each_tiles_square_sums_for_the_norm():
  """y = x @ W + b, and per plane and column tile each row's sum of squares: summed by
  `RowNorm`, they give `layers.rms_norm` of the plane (q, k and v of a fused GEMM)."""
  x, w, b = _inputs(32, 128, 3 * 64)
  y, sums = row_gemm.norm_gemm(x, w, b, jnp.float32, 3, block_n=16, block_k=64, interpret=True)
  want_y, want_sums = row_gemm.norm_reference(x, w, b, jnp.float32, 3, block_n=16)
  np.testing.assert_allclose(y, jnp.dot(x, w, precision="highest") + b, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(y, want_y, rtol=1e-5, atol=1e-5)
  assert sums.shape == want_sums.shape == (3, 4, 32)  # 64 / 16 = 4 tiles a plane
  np.testing.assert_allclose(sums, want_sums, rtol=1e-5)
  scales = 1.0 + 0.3 * jax.random.normal(jax.random.key(5), (3, 64))
  for g in range(3):
    plane = y[:, 64 * g:64 * (g + 1)]
    norm = decode_attention.RowNorm(sums, g, 4, scales, 1e-6)
    got = norm.apply(plane.reshape(2, 16, 2, 32))  # [B, L, H, K]
    np.testing.assert_allclose(got.reshape(32, 64), layers.rms_norm(plane, scales[g], 1e-6),
                               rtol=1e-5, atol=1e-6)
  assert row_gemm.padded_tiles(3072, 32) == 128 and row_gemm.padded_tiles(64, 16) == 4
  assert row_gemm.fitting_blocks(x, w, 3) == {"block_n": 32, "block_k": 128}
  assert row_gemm.fitting_blocks(x[:24], w, 3) is None
  assert "3 planes" in row_gemm.supports(x, w[:, :96], 64, 128, planes=3)


def _attend_inputs(b=1, l=16, h=2, d=32, s=64, seed=0):
  k = jax.random.split(jax.random.key(seed), 5)
  y = jax.random.normal(k[0], (b, l, 3, h, d))  # raw q|k|v of the step's rows
  cache = [jax.random.normal(k[i], (b, s, h, d)) for i in (1, 2)]
  sums = jnp.square(y).reshape(b * l, 3, 2, h * d // 2).sum(-1).transpose(1, 2, 0)
  sums = jnp.concatenate([sums, jnp.full_like(sums, jnp.nan)], axis=1)  # unwritten padding
  scales = 1.0 + 0.3 * jax.random.normal(k[3], (2, h * d))
  norms = [decode_attention.RowNorm(sums, g, 2, scales, 1e-6) for g in range(2)]
  return y, cache, norms


@pytest.mark.parametrize("splits", [1, 2])
def test_attention_norms_q_and_own_keys_on_chip(splits):
  """The decode kernel given raw q and own keys with their `RowNorm`s equals it given them
  normed (the padding of the sums is NaN here: masked, not summed)."""
  y, (k_cache, v_cache), (q_norm, k_norm) = _attend_inputs()
  q, k = q_norm.apply(y[:, :, 0]), k_norm.apply(y[:, :, 1])
  want = decode_attention.attend(q, k_cache, v_cache, extra_kv=(k, y[:, :, 2]),
                                 k_splits=splits, max_block=16, interpret=True)
  got = decode_attention.attend((y, 0), k_cache, v_cache, extra_kv=((y, 1), (y, 2)),
                                k_splits=splits, max_block=16, q_norm=q_norm, k_norm=k_norm,
                                interpret=True)
  assert np.isfinite(np.asarray(got)).all()
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  unnormed = decode_attention.attend((y, 0), k_cache, v_cache, extra_kv=((y, 1), (y, 2)),
                                     k_splits=splits, max_block=16, interpret=True)
  assert float(jnp.abs(unnormed - want).max()) > 1e-2
  with pytest.raises(ValueError, match="normed own keys"):
    decode_attention.attend(q, k_cache, v_cache, k_norm=k_norm, interpret=True)


def test_fused_action_velocity_with_the_norm_kernel_equals_unfused():
  """The action velocity with q|k|v and cross q through `norm_gemm` and their norms in the
  Pallas decode kernel equals the XLA composition (fp32), in both layouts (the training
  layout has no fused q|k|v: its self-attention keeps XLA's norm, its cross q does not)."""
  model = _model("float32", "pallas")
  a = model.blocks.action
  for i, v in enumerate((a.self_attn.norm_q.scale, a.self_attn.norm_k.scale,
                         a.cross_attn.norm_q.scale, a.self_attn.q.bias, a.self_attn.k.bias,
                         a.cross_attn.q.bias)):
    v[...] = v[...] + 0.3 * jax.random.normal(jax.random.key(20 + i), v[...].shape)
  served = velocity_in_both_layouts(model, 1e-5, action_fused_residual=True,
                                    action_norm_kernel=True)
  h = jnp.zeros((2 * model.config.action_horizon, model.config.action_dim))
  assert row_gemm.fitting_blocks(h, served.blocks[0].action.self_attn.qkv.kernel[...], 3)


@pytest.mark.parametrize("transposed,splits", [(False, 1), (True, 1), (False, 2), (True, 4)])
def test_linear_gemm_in_both_weight_layouts_and_split(transposed, splits):
  """x @ W + b from [I, N] or [N, I] weights, whole or split over the input width; and a
  wrong layout (the weight not transposed) fails the comparison."""
  x, w, b = _inputs(32, 256, 64)
  want = jnp.dot(x, w, precision="highest") + b
  kernel = w.T if transposed else w
  got = row_gemm.linear_gemm(x, kernel, b, jnp.float32, transposed=transposed, splits=splits,
                             block_n=16, block_k=64, interpret=True)
  assert got.shape == (32, 64) and got.dtype == jnp.float32
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  if transposed:
    sq = jax.random.normal(jax.random.key(3), (64, 64))  # a square weight read the other way
    wrong = row_gemm.linear_gemm(x[:, :64], sq, None, jnp.float32, transposed=True,
                                 block_n=16, block_k=32, interpret=True)
    assert float(jnp.abs(wrong - x[:, :64] @ sq).max()) > 1e-2
  with pytest.raises(ValueError, match="3 splits"):
    row_gemm.linear_gemm(x, kernel, b, jnp.float32, transposed=transposed, splits=3,
                         block_n=16, block_k=64, interpret=True)


def test_linear_is_linears_math_and_falls_back_where_tiles_do_not_fit():
  """`row_gemm.linear` over [B, L, I] equals x @ W + b (split where N is narrow: 64 / 16
  columns give 4 programs, so 256 / 64 splits it 4 ways); 256 rows fall back to `Linear`'s
  jnp math exactly."""
  x, w, b = _inputs(32, 256, 64)
  assert row_gemm.splits_for(256, 64, 16, 64, programs=16) == 4
  assert row_gemm.splits_for(256, 64, 16, 64, programs=0) == 1
  got = row_gemm.linear(x.reshape(2, 16, 256), w, b, jnp.float32, block_n=16, block_k=64,
                        programs=16)
  assert got.shape == (2, 16, 64)
  np.testing.assert_allclose(got.reshape(32, 64), jnp.dot(x, w, precision="highest") + b,
                             rtol=1e-5, atol=1e-5)
  tall = jnp.tile(x, (8, 1))
  np.testing.assert_array_equal(row_gemm.linear(tall, w, b, jnp.float32),
                                layers.affine(tall, w, b, "float32"))


def test_the_gemm_kernel_names_the_loops_gemms():
  with pytest.raises(ValueError, match="names \\['fc9'\\]"):
    configs.get("tiny", action_gemm_kernel=("qkv", "fc9"))
  with pytest.raises(ValueError, match="unfused action block"):
    configs.get("tiny", action_gemm_kernel=("qkv",), action_fused_residual=True)


def test_action_velocity_with_the_gemm_kernel_equals_xlas():
  """Every loop GEMM through `row_gemm.linear` (interpreted; the tiny model's 64 rows fit
  its tiles, o's 128 -> 64 splits in two): the action velocity equals the XLA composition
  (fp32) in both layouts."""
  model = _model("float32", "pallas")
  h = jnp.zeros((2 * model.config.action_horizon, model.config.action_dim))
  assert row_gemm.fitting_blocks(h, model.blocks.action.ffn.fc1.kernel[...][0], 1, 32, 64)
  velocity_in_both_layouts(model, 1e-5, action_gemm_kernel=configs.ACTION_GEMMS)
