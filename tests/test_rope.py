import numpy as np
import jax.numpy as jnp

from wam_jax import configs, rope


def wan_table(dim: int, theta=10000.0):
  """Wan's `rope_params(1024, dim)` angle table, float64."""
  return np.outer(np.arange(1024), 1.0 / np.power(theta, np.arange(0, dim, 2) / dim))


def test_axis_split_matches_wan():
  assert rope.axis_dims(128) == (44, 42, 42)


def test_integer_positions_reproduce_wan_lookup():
  cfg = configs.get("wam-5b")
  pos = rope.frame_positions(cfg, [0, 1, 2, 2, 3])
  cos, sin = rope.tables(pos, 128, cfg.rope_theta)
  ft, fh, fw = (wan_table(d) for d in rope.axis_dims(128))
  f, h, w = pos.astype(int).T
  angle = np.concatenate([ft[f], fh[h], fw[w]], -1)
  np.testing.assert_array_equal(cos, np.cos(angle).astype(np.float32))
  np.testing.assert_array_equal(sin, np.sin(angle).astype(np.float32))
  # Delta shares C's positions.
  p = cfg.tokens_per_frame
  np.testing.assert_array_equal(cos[2 * p:3 * p], cos[3 * p:4 * p])


def test_action_positions_fractional_between_frames():
  cfg = configs.get("wam-5b")
  pos = rope.action_positions(cfg)
  np.testing.assert_allclose(pos[:, 0], 2 + (np.arange(32) + 1) / 4)
  np.testing.assert_allclose(pos[:, 1:], np.broadcast_to([3.5, 5.5], (32, 2)))


def test_rotation_is_relative_and_norm_preserving():
  rng = np.random.default_rng(0)
  q = jnp.asarray(rng.standard_normal((1, 1, 1, 32)), jnp.float32)
  k = jnp.asarray(rng.standard_normal((1, 1, 1, 32)), jnp.float32)
  def score(pq, pk):
    cq, sq = rope.tables(np.array([pq], np.float64), 32, 10000.0)
    ck, sk = rope.tables(np.array([pk], np.float64), 32, 10000.0)
    return float(jnp.sum(rope.apply(q, cq, sq) * rope.apply(k, ck, sk)))
  a = score([1.25, 2, 3], [0.5, 1, 1])
  b = score([3.25, 5, 7], [2.5, 4, 5])  # same offsets
  assert abs(a - b) < 1e-4
  assert abs(a - score([1.5, 2, 3], [0.5, 1, 1])) > 1e-3
  c, s = rope.tables(np.array([[0.7, 1.3, 2.9]]), 32, 10000.0)
  np.testing.assert_allclose(jnp.linalg.norm(rope.apply(q, c, s)), jnp.linalg.norm(q), rtol=1e-6)


def test_apply_is_wans_complex_rotation_bit_for_bit():
  """Wan rotates (x_2i + i x_2i+1) by e^{i angle}; the pair-reversal form must give the same
  fp32 products and sums, so the serving kernel fusion changes no bit."""
  rng = np.random.default_rng(1)
  x = rng.standard_normal((2, 5, 3, 2, 16)).astype(np.float32)  # [B, L, q|k.., H, K]
  cos, sin = rope.tables(rng.uniform(0, 9, (5, 3)), 16, 10000.0)
  x0, x1 = x[..., 0::2], x[..., 1::2]
  c, s = cos[None, :, None, None], sin[None, :, None, None]
  want = np.stack([x0 * c - x1 * s, x0 * s + x1 * c], -1).reshape(x.shape)
  np.testing.assert_array_equal(np.asarray(rope.apply(jnp.asarray(x), cos, sin)), want)
