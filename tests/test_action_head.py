"""The action layer's head as a persistent kernel: its math, its phases, its refusals."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from wam_jax import action_head, blocks, configs, inference, layers, persistent, serving
from wam_jax.model import WorldActionModel
from test_residual_norm import _model, velocity_in_both_layouts

M, D, I = 16, 64, 96  # I = 3 x 32: the norm phase's rows come in chunks, as 3072 does
EPS = (1e-6, 0.1)  # apart enough that a plane normed with the other eps fails


def _weights(dtype, seed=0):
  k = jax.random.split(jax.random.key(seed), 4)
  return action_head.Weights(
      (jax.random.normal(k[0], (D, 3 * I)) / D ** 0.5).astype(dtype),
      (0.3 * jax.random.normal(k[1], (3 * I,))).astype(dtype),
      (1.0 + 0.3 * jax.random.normal(k[2], (2, I))).astype(dtype),
      0.3 * jax.random.normal(k[3], (6, D)))


def _activations(seed=1):
  k = jax.random.split(jax.random.key(seed), 2)
  return 3.0 * jax.random.normal(k[0], (M, D)), 0.3 * jax.random.normal(k[1], (M, 6, D))


def test_reference_is_dit_block_qkv_before_rotation():
  """`reference` is `DiTBlock.qkv` of the serving layout without RoPE: adaLN 1, the fused
  q|k|v with its bias, q and k normed by their own scales and eps, v as projected."""
  block = blocks.DiTBlock(D, 2 * D, I, 16, 1e-6, rngs=nnx.Rngs(0), dtype="float32")
  attn = block.self_attn
  for v in (attn.q.bias, attn.k.bias, attn.v.bias):
    v[...] = 0.3 * jax.random.normal(jax.random.key(v.shape[0]), v.shape)
  attn.norm_q.scale[...] = 1.0 + 0.3 * jax.random.normal(jax.random.key(3), (I,))
  attn.norm_k.scale[...] = 1.0 + 0.3 * jax.random.normal(jax.random.key(4), (I,))
  attn.norm_k.eps = 1e-5
  q_eps = attn.norm_q.eps
  block.fuse()
  x, e0 = _activations()
  mod = block.mod(e0[None])
  q, k, v = attn.query_key_value(layers.adaln(x[None], mod[0], mod[1], block.eps))
  want = jnp.concatenate([a.reshape(M, I) for a in (q, k, v)], axis=1)
  eps = tuple(float(e[0]) for e in attn.norm_qk.eps)
  assert eps == (q_eps, 1e-5) and q_eps != 1e-5
  got = action_head.reference(x, block.head_weights(), e0, block.eps, eps, jnp.float32)
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("programs,stages,ahead", [(8, 1, 0), (5, 1, 0), (5, 3, 0), (8, 3, 2)])
def test_phases_equal_the_reference_fp32(programs, stages, ahead):
  """18 column tiles over 8 programs (2-3 each, the first prefetched: whole, or `ahead` of
  its 4 chunks where pipelined) or 5 (4 each: rows and tiles dealt unevenly); the norm
  phase over three 32-wide chunks a plane."""
  w = _weights(jnp.float32)
  x, e0 = _activations()
  plan = action_head.plan_for(D, I, programs=programs, block_n=16, block_k=16, stages=stages,
                              ahead=ahead)
  assert plan.qkv.tiles == 18 and plan.qkv.splits == 1
  want = action_head.reference(x, w, e0, 1e-6, EPS, jnp.float32)
  y, timeouts = action_head.head(x, w, e0, 1e-6, EPS, plan, dtype=jnp.float32, fused=False,
                                 interpret=True)
  np.testing.assert_allclose(y, want, rtol=1e-5, atol=1e-5)
  rms = jnp.sqrt(jnp.mean(jnp.square(y[:, :2 * I].reshape(M, 2, I) / w.qk_scale), -1))
  np.testing.assert_allclose(rms[:, 0], 1.0, rtol=1e-4)  # q normed (k: its eps is large)
  assert int(timeouts) == 0 and float(jnp.abs(y[:, 2 * I:]).max()) > 2.0


def test_phases_bf16_within_rounding():
  w = _weights(jnp.bfloat16, seed=2)
  x, e0 = _activations(seed=3)
  plan = action_head.plan_for(D, I, programs=8, block_n=16, block_k=32)
  want = action_head.reference(x, w, e0, 1e-6, EPS).astype(jnp.float32)
  y, _ = action_head.head(x, w, e0, 1e-6, EPS, plan, fused=False, interpret=True)
  assert y.dtype == jnp.bfloat16
  err = float(jnp.abs(y.astype(jnp.float32) - want).max())
  assert err < 2e-2 * float(jnp.abs(want).max()), err


def test_plan_and_refusals():
  plan = action_head.plan_for(1024, 3072)
  assert (plan.qkv.tiles, plan.qkv.splits, plan.qkv.items) == (144, 1, 144)
  w = _weights(jnp.float32)
  x, e0 = _activations()
  small = action_head.plan_for(D, I, programs=8, block_n=16, block_k=16)
  assert "24 rows" in action_head.supports(jnp.zeros((24, D)), w, small)
  assert "width 96" in action_head.supports(jnp.zeros((M, 96)), w, small)
  with pytest.raises(ValueError, match="cannot run interpreted"):
    action_head.head(x, w, e0, 1e-6, EPS, small, interpret=True)


@pytest.mark.parametrize("dtype,tol", [("float32", 1e-5), ("bfloat16", 2e-2)])
def test_action_velocity_with_all_three_kernels_equals_unfused(dtype, tol):
  """The action expert's velocity with the head, middle and tail kernels equals the XLA
  composition: in the serving layout the head kernel runs (its phases interpreted), in the
  training layout (q, k, v unfused) the layer falls back to XLA's head."""
  model = _model(dtype, "pallas")
  cfg = model.config
  served = velocity_in_both_layouts(model, tol, action_tail_kernel=True,
                                    action_middle_kernel=True, action_head_kernel=True,
                                    action_tail_programs=8)
  first = served.blocks[0].action
  plan = action_head.plan_for(cfg.action_dim, cfg.attn_dim, programs=8)
  assert action_head.supports(jnp.zeros((2 * cfg.action_horizon, cfg.action_dim)),
                              first.head_weights(), plan) is None


def test_head_kernel_config_is_checked():
  with pytest.raises(ValueError, match="set action_tail_kernel"):
    configs.get("tiny", action_head_kernel=True, action_attention_impl="pallas")
  with pytest.raises(ValueError, match="set action_tail_kernel"):  # K/V slots: no Pallas loop
    configs.get("tiny", action_head_kernel=True, action_tail_kernel=True)
  with pytest.raises(ValueError, match="action_head_kernel runs"):
    configs.get("tiny", action_head_kernel=True, action_tail_kernel=True,
                action_attention_impl="pallas", action_gemm_kernel=("qkv",))
  with pytest.raises(ValueError, match="action_kernel_tiling"):
    configs.get("tiny", action_kernel_tiling=(48, 128, 4, 0))
  with pytest.raises(ValueError, match="action_kernel_tiling"):
    configs.get("tiny", action_kernel_tiling=(64, 128, 0, 0))
  with pytest.raises(ValueError, match="action_kernel_tiling"):
    configs.get("tiny", action_kernel_tiling=(64, 128, 4))
  with pytest.raises(ValueError, match="action_tail_per_sm=0"):
    configs.get("tiny", action_tail_per_sm=0)


def test_kernel_vectors_are_one_buffer_a_layer():
  """With the kernels on, `serving.prepare` copies each action block's kernel vectors into
  one buffer, read back as views equal to the leaves (dtype kept), and the Planner hands the
  kernels one buffer a layer instead of nine (the leaves themselves stacked, as without the
  kernels)."""
  on = configs.get("tiny", action_attention_impl="pallas", action_tail_kernel=True,
                   action_middle_kernel=True, action_head_kernel=True, action_tail_programs=8)
  off = dataclasses.replace(on, action_tail_kernel=False, action_middle_kernel=False,
                            action_head_kernel=False)
  served = serving.prepare(WorldActionModel(on, rngs=nnx.Rngs(0)))
  block = served.blocks[1].action
  packed = block.packed_vectors()
  assert set(packed) == set(blocks.KERNEL_VECTORS)
  assert len({id(view.flat) for view in packed.values()}) == 1  # one kernel input for all
  for path, view in packed.items():
    leaf = block._vector(path)[...]
    assert view.offset % blocks.VECTOR_ALIGN == 0 and view.dtype == leaf.dtype
    np.testing.assert_array_equal(persistent.value(view), leaf)
  assert isinstance(block.tail_weights().up_bias, persistent.Packed)
  assert not isinstance(persistent.values(block.tail_weights()).up_bias, persistent.Packed)
  buffers = lambda cfg: len(inference.Planner(WorldActionModel(cfg, rngs=nnx.Rngs(0)), 2).leaves)
  assert buffers(on) == buffers(off) + on.num_layers
  block.kernel_vectors = nnx.Param(jnp.zeros(8))
  with pytest.raises(ValueError, match="pack_vectors again"):
    block.packed_vectors()
