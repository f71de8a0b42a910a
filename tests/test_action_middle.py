"""The action layer's middle as a persistent kernel: its math, its phases, its refusals."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from wam_jax import action_middle, blocks, configs, decode_attention, layers
from test_residual_norm import _model, velocity_in_both_layouts

M, D, I = 16, 64, 128


def _weights(dtype, seed=0):
  k = jax.random.split(jax.random.key(seed), 8)
  mat = lambda k, i, n: (jax.random.normal(k, (i, n)) / i ** 0.5).astype(dtype)
  vec = lambda k, n, base=0.0: (base + 0.3 * jax.random.normal(k, (n,))).astype(dtype)
  return action_middle.Weights(mat(k[0], I, D), vec(k[1], D), vec(k[2], D, 1.0),
                               vec(k[3], D), mat(k[4], D, D), vec(k[5], D),
                               vec(k[6], D, 1.0), 0.3 * jax.random.normal(k[7], (6, D)))


def _activations(seed=1):
  k = jax.random.split(jax.random.key(seed), 3)
  return (3.0 * jax.random.normal(k[0], (M, D)), jax.random.normal(k[1], (M, I)),
          0.3 * jax.random.normal(k[2], (M, 6, D)))


def test_reference_is_dit_block_attend_context():
  """`reference` is `DiTBlock.attend_context` up to its cross-attention core: the stream
  after the gated o-projection residual, and the normed cross-attention query."""
  block = blocks.DiTBlock(D, 2 * D, I, 16, 1e-6, rngs=nnx.Rngs(0), dtype="float32")
  for v in (block.self_attn.o.bias, block.cross_attn.q.bias, block.norm3.bias):
    v[...] = 0.3 * jax.random.normal(jax.random.key(v.shape[0]), v.shape)
  block.norm3.scale[...] = 1.0 + 0.3 * jax.random.normal(jax.random.key(3), (D,))
  block.cross_attn.norm_q.scale[...] = 1.0 + 0.3 * jax.random.normal(jax.random.key(4), (D,))
  x, o, e0 = _activations()
  mod = block.mod(e0[None])
  want_x = x[None] + layers.gate(block.self_attn.out(o.reshape(1, M, I // 16, 16)), mod[2])
  want_q = block.cross_attn.query(block.norm3(want_x))
  got_x, got_q = action_middle.reference(x, o, block.middle_weights(), e0, block.norm3.eps,
                                         block.cross_attn.norm_q.eps, jnp.float32)
  np.testing.assert_allclose(got_x, want_x[0], rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(got_q, want_q.reshape(M, D), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("programs,split_o,stages,ahead", [(8, False, 1, 0), (4, True, 1, 0),
                                                           (4, True, 3, 0), (8, False, 3, 1)])
def test_phases_equal_the_reference_fp32(programs, split_o, stages, ahead):
  """One item a program a phase, or two; o given merged or as split partials; slabs whole
  or pipelined K loops (after `ahead` chunks loaded early)."""
  w = _weights(jnp.float32)
  x, o, e0 = _activations()
  if split_o:  # a split attention's partials: 8 heads of 16, 2 splits
    k = jax.random.split(jax.random.key(9), 3)
    q = jax.random.normal(k[0], (1, M, 8, 16))
    kv = [jax.random.normal(k[i], (1, 64, 8, 16)) for i in (1, 2)]
    o = decode_attention.attend(q, *kv, k_splits=2, max_block=16, partials=True,
                                interpret=True)
  plan = action_middle.plan_for(D, I, programs=programs, block_n=16, block_k=16,
                                stages=stages, ahead=ahead)
  want = action_middle.reference(x, o, w, e0, 1e-6, 1e-5, jnp.float32)
  x1, q, timeouts = action_middle.middle(x, o, w, e0, 1e-6, 1e-5, plan, dtype=jnp.float32,
                                         fused=False, interpret=True)
  np.testing.assert_allclose(x1, want[0], rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(q, want[1], rtol=1e-5, atol=1e-5)
  assert int(timeouts) == 0 and float(jnp.abs(want[0] - x).max()) > 0.1


def test_phases_bf16_within_rounding():
  w = _weights(jnp.bfloat16, seed=2)
  x, o, e0 = _activations(seed=3)
  plan = action_middle.plan_for(D, I, programs=8, block_n=16, block_k=32)
  want = action_middle.reference(x, o, w, e0, 1e-6, 1e-6)
  x1, q, _ = action_middle.middle(x, o, w, e0, 1e-6, 1e-6, plan, fused=False, interpret=True)
  assert q.dtype == jnp.bfloat16 and x1.dtype == jnp.float32
  assert float(jnp.abs(x1 - want[0]).max()) < 2e-2 * float(jnp.abs(want[0]).max())
  assert float(jnp.abs(q.astype(jnp.float32) - want[1].astype(jnp.float32)).max()) < 5e-2


def test_plan_and_refusals():
  plan = action_middle.plan_for(1024, 3072)
  assert (plan.o.tiles, plan.o.splits, plan.q.tiles, plan.q.splits) == (16, 8, 16, 8)
  w = _weights(jnp.float32)
  x, o, e0 = _activations()
  assert "24 rows" in action_middle.supports(jnp.zeros((24, D)), w, plan)
  with pytest.raises(ValueError, match="cannot run interpreted"):
    action_middle.middle(x, o, w, e0, 1e-6, 1e-6,
                         action_middle.plan_for(D, I, programs=8, block_n=16, block_k=16),
                         interpret=True)


@pytest.mark.parametrize("dtype,impl,tol", [("float32", "xla", 1e-5), ("bfloat16", "pallas", 2e-2)])
def test_action_velocity_with_both_kernels_equals_unfused(dtype, impl, tol):
  """The action expert's velocity with the middle and tail kernels equals the XLA
  composition in the training and serving layouts (the tiny expert fits the tiles: the
  phases run interpreted, not the jnp fallback)."""
  model = _model(dtype, impl)
  cfg = model.config
  first = jax.tree.map(lambda a: a[0], model.blocks.action.middle_weights())  # layer-stacked
  plan = action_middle.plan_for(cfg.action_dim, cfg.attn_dim, programs=8)
  assert action_middle.supports(jnp.zeros((2 * cfg.action_horizon, cfg.action_dim)), first,
                                plan) is None
  # Pallas: the self-attention's keys in 2 splits, so the middle kernel merges them.
  splits = {"decode_splits": (2, 1)} if impl == "pallas" else {}
  velocity_in_both_layouts(model, tol, action_tail_kernel=True, action_middle_kernel=True,
                           action_tail_programs=8, **splits)


def test_middle_kernel_config_is_checked():
  with pytest.raises(ValueError, match="set action_tail_kernel"):
    configs.get("tiny", action_middle_kernel=True)
  with pytest.raises(ValueError, match="action_middle_kernel runs"):
    configs.get("tiny", action_tail_kernel=True, action_middle_kernel=True,
                action_gemm_kernel=("o",))
