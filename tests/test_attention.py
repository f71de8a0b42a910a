import numpy as np
import jax
import jax.numpy as jnp
import pytest

from wam_jax import attention as attn

LAYOUT = attn.training_layout(96, 8, 32)


def test_dense_mask_is_the_design_table():
  m = attn.dense_mask(LAYOUT, LAYOUT)
  arc, delta, f, act = slice(0, 288), slice(288, 384), slice(384, 1152), slice(1152, 1184)
  allowed = {  # DESIGN §4, rows = queries
      "arc": {"arc"}, "delta": {"arc", "delta"}, "f": {"arc", "delta", "f"},
      "act": {"arc", "delta", "act"}}
  spans = {"arc": arc, "delta": delta, "f": f, "act": act}
  for q, keys in allowed.items():
    for k, sl in spans.items():
      assert m[spans[q], sl].all() == (k in keys) and m[spans[q], sl].any() == (k in keys), (q, k)


def test_group_plan_is_key_prefixes():
  plan = attn.group_plan(LAYOUT, LAYOUT)
  assert plan == (((0, 288), ((0, 288),)), ((288, 384), ((0, 384),)),
                  ((384, 1152), ((0, 1152),)), ((1152, 1184), ((0, 384), (1152, 1184))))
  prefill = attn.prefill_layout(96)
  assert attn.group_plan(prefill, prefill) == (((0, 288), ((0, 288),)), ((288, 384), ((0, 384),)))


def _qkv(layout, seed=0, h=2, k=16):
  n = attn.length(layout)
  keys = jax.random.split(jax.random.key(seed), 3)
  return [jax.random.normal(kk, (2, n, h, k)) for kk in keys]


@pytest.mark.parametrize("tokens", [6, 96])
def test_kernels_agree(tokens):
  layout = attn.training_layout(tokens, 8, 32)
  q, k, v = _qkv(layout)
  dense = attn.directed_attention(q, k, v, layout, layout, "dense")
  groups = attn.directed_attention(q, k, v, layout, layout, "groups")
  np.testing.assert_allclose(groups, dense, rtol=1e-5, atol=1e-6)
  # And both equal a hand-written masked softmax.
  mask = attn.dense_mask(layout, layout)
  logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) / np.sqrt(q.shape[-1])
  ref = jnp.einsum("bhqk,bkhd->bqhd", jax.nn.softmax(jnp.where(mask, logits, -jnp.inf), -1), v)
  np.testing.assert_allclose(dense, ref, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("kernel", ["dense", "groups"])
def test_no_gradient_across_the_directed_boundary(kernel):
  layout = attn.training_layout(6, 8, 32)
  sp = attn.spans(layout)
  q, k, v = _qkv(layout, seed=1)
  f0, f1 = sp["F"]
  a0, a1 = sp["Act"]

  def observed_outputs(k, v):  # A R C Delta and Act rows
    o = attn.directed_attention(q, k, v, layout, layout, kernel)
    return jnp.sum(o[:, :f0] ** 2) + jnp.sum(o[:, a0:a1] ** 2)

  gk, gv = jax.grad(observed_outputs, argnums=(0, 1))(k, v)
  assert float(jnp.max(jnp.abs(gk[:, f0:f1]))) == 0.0
  assert float(jnp.max(jnp.abs(gv[:, f0:f1]))) == 0.0
  assert float(jnp.max(jnp.abs(gk[:, :f0]))) > 0.0  # the test can fail

  def video_outputs(k, v):  # A R C Delta F rows never see Act keys
    return jnp.sum(attn.directed_attention(q, k, v, layout, layout, kernel)[:, :a0] ** 2)

  gk, gv = jax.grad(video_outputs, argnums=(0, 1))(k, v)
  assert float(jnp.max(jnp.abs(gk[:, a0:a1]))) == 0.0
  assert float(jnp.max(jnp.abs(gv[:, a0:a1]))) == 0.0


def test_layout_length_mismatch_is_a_clear_error():
  layout = attn.training_layout(6, 8, 32)
  q, k, v = _qkv(attn.prefill_layout(6))
  with pytest.raises(ValueError, match="do not match layouts"):
    attn.directed_attention(q, k, v, layout, layout)


def test_cudnn_request_falls_back_to_xla_where_rejected(caplog):
  layout = attn.training_layout(6, 8, 32)
  q, k, v = _qkv(layout, seed=2)
  ref = attn.directed_attention(q, k, v, layout, layout, "groups", "xla")
  with caplog.at_level("WARNING"):
    out = attn.directed_attention(q, k, v, layout, layout, "groups", "cudnn")
  np.testing.assert_array_equal(out, ref)
  if jax.default_backend() == "cpu":
    assert "using XLA" in caplog.text


def test_cross_attention_lengths_equal_a_key_mask():
  q, k, v = _qkv((("A", 8),), seed=3)
  k, v = k[:, :6], v[:, :6]
  lengths = jnp.array([2, 6])
  mask = (jnp.arange(6)[None] < lengths[:, None])[:, None, None, :]
  np.testing.assert_allclose(attn.cross_attention(q, k, v, lengths),
                             attn.sdpa(q, k, v, mask=mask), rtol=1e-6, atol=1e-6)
