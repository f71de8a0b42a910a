"""The action layer's tail as a persistent kernel: its math, its phases, its refusals."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from wam_jax import action_tail, attention, blocks, configs, decode_attention, layers, persistent
from test_residual_norm import _model, velocity_in_both_layouts

M, D, F = 16, 64, 128


def _weights(dtype, seed=0, d=D, f=F):
  k = jax.random.split(jax.random.key(seed), 7)
  mat = lambda k, i, n: (jax.random.normal(k, (i, n)) / i ** 0.5).astype(dtype)
  vec = lambda k, n: (0.3 * jax.random.normal(k, (n,))).astype(dtype)
  return action_tail.Weights(mat(k[0], d, d), vec(k[1], d), mat(k[2], d, f), vec(k[3], f),
                             mat(k[4], f, d), vec(k[5], d), 0.3 * jax.random.normal(k[6], (6, d)))


def _activations(m=M, d=D, seed=1):
  k = jax.random.split(jax.random.key(seed), 3)
  return (3.0 * jax.random.normal(k[0], (m, d)), jax.random.normal(k[1], (m, d)),
          0.3 * jax.random.normal(k[2], (m, 6, d)))


def test_reference_is_dit_block_finish():
  """`reference` is the rest of `DiTBlock.finish` once the cross-attention core has run
  (one time segment per token, as in the action stream)."""
  block = blocks.DiTBlock(D, F, 2 * D, 16, 1e-6, rngs=nnx.Rngs(0), dtype="float32")
  for lin in (block.self_attn.o, block.cross_attn.o, block.ffn.fc1, block.ffn.fc2):
    lin.bias[...] = 0.3 * jax.random.normal(jax.random.key(lin.bias.shape[0]), lin.bias.shape)
  x, ctx, e0 = _activations()
  o = jax.random.normal(jax.random.key(5), (1, M, 8, 16))
  mod = block.mod(e0[None])
  k, v = block.context_kv(ctx[None])
  want = block.finish(x[None], o, mod, k, v, jnp.array([M]), "xla")[0]
  # the same up to the cross-attention output, by hand
  x1 = x[None] + layers.gate(block.self_attn.out(o), mod[2])
  q = block.cross_attn.query(block.norm3(x1))
  c = attention.cross_attention(q, k, v, jnp.array([M]), "xla").reshape(M, D)
  w = action_tail.Weights(block.cross_attn.o.kernel[...], block.cross_attn.o.bias[...],
                          block.ffn.fc1.kernel[...], block.ffn.fc1.bias[...],
                          block.ffn.fc2.kernel[...], block.ffn.fc2.bias[...],
                          block.modulation[...])
  got = action_tail.reference(x1[0], c, w, e0, 1e-6, jnp.float32)
  assert float(jnp.abs(got - x1[0]).max()) > 0.1  # the tail moved the stream
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


# One item a program a phase, or two (rounds); slabs whole (stages 1) or K loops (3), after
# `ahead` chunks loaded early.
@pytest.mark.parametrize("programs,stages,ahead", [(8, 1, 0), (4, 1, 0), (8, 3, 0), (4, 3, 1)])
def test_phases_equal_the_reference_fp32(programs, stages, ahead):
  w = _weights(jnp.float32)
  x, c, e0 = _activations()
  plan = action_tail.plan_for(D, F, programs=programs, block_n=16, block_k=16, stages=stages,
                              ahead=ahead)
  assert plan.up.items == 8 and plan.cross_o.splits * plan.cross_o.tiles >= programs
  want = action_tail.reference(x, c, w, e0, 1e-6, jnp.float32)
  got, timeouts = action_tail.tail(x, c, w, e0, 1e-6, plan, dtype=jnp.float32, fused=False,
                                   interpret=True)
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  assert int(timeouts) == 0
  assert float(jnp.abs(want - x).max()) > 0.5


def test_phases_bf16_within_rounding():
  """bf16 weights and compute: a rounding step or so from the reference (split-K sums in
  another order before each rounding), never more."""
  w = _weights(jnp.bfloat16, seed=3)
  x, c, e0 = _activations(seed=4)
  plan = action_tail.plan_for(D, F, programs=8, block_n=16, block_k=32)
  want = action_tail.reference(x, c, w, e0, 1e-6)
  got, _ = action_tail.tail(x, c, w, e0, 1e-6, plan, fused=False, interpret=True)
  err = float(jnp.abs(got - want).max())
  assert err < 2e-2 * float(jnp.abs(want).max()), err
  assert got.dtype == jnp.float32


def test_plan_deals_one_item_a_program_at_wam_5b_widths():
  plan = action_tail.plan_for(1024, 4096)
  assert (plan.cross_o.tiles, plan.cross_o.splits) == (16, 8)
  assert (plan.up.tiles, plan.up.splits, plan.up.block_n) == (128, 1, 32)  # GELU: unsplit
  assert (plan.down.tiles, plan.down.splits) == (16, 8)
  assert {t.items for t in (plan.cross_o, plan.up, plan.down)} == {plan.programs}
  assert {t.stages for t in (plan.cross_o, plan.up, plan.down)} == {persistent.TILING[2]}
  assert configs.ModelConfig().action_kernel_tiling == persistent.TILING


def test_an_epilogue_gemm_refuses_partial_sums():
  """A split tiling handed to a GEMM phase whose epilogue needs whole sums (the FFN's
  GELU) is refused at trace time, not run into wrong numbers."""
  split = persistent.tiling(128, 64, programs=16, block_n=16, block_k=16)
  assert split.splits == 2
  with pytest.raises(ValueError, match="split=False"):
    persistent.gemm(None, None, split, 16, lambda *a: None)


def test_refusals_name_the_problem():
  w = _weights(jnp.float32)
  x, c, e0 = _activations()
  plan = action_tail.plan_for(D, F, programs=8, block_n=16, block_k=16)
  with pytest.raises(ValueError, match="24 rows"):
    action_tail.tail(x[:12].repeat(2, 0), c[:12].repeat(2, 0), w, e0[:12].repeat(2, 0), 1e-6,
                     plan, fused=False, interpret=True)
  with pytest.raises(ValueError, match="cannot run interpreted"):
    action_tail.tail(x, c, w, e0, 1e-6, plan, interpret=True)
  bad = action_tail.plan_for(D, F, programs=8, block_n=16, block_k=16)
  bad = action_tail.Plan(8, persistent.Tiling(64, 64, 24, 16), bad.up, bad.down)
  assert "powers of two" in action_tail.supports(x, w, bad)


@pytest.mark.parametrize("dtype,impl,tol", [("float32", "xla", 1e-5), ("bfloat16", "pallas", 2e-2)])
def test_action_velocity_with_the_tail_kernel_equals_unfused(dtype, impl, tol):
  """The action expert's velocity with `action_tail_kernel` equals the XLA composition in
  the training and serving layouts (the tiny expert's rows and widths fit the kernel's tiles,
  so its phases run interpreted, not the jnp fallback)."""
  model = _model(dtype, impl)
  cfg = model.config
  rows = 2 * cfg.action_horizon  # velocity_in_both_layouts' batch of 2
  plan = action_tail.plan_for(cfg.action_dim, cfg.action_ffn_dim, programs=8)
  first = jax.tree.map(lambda a: a[0], model.blocks.action.tail_weights())  # layer-stacked
  assert action_tail.supports(jnp.zeros((rows, cfg.action_dim)), first, plan) is None
  velocity_in_both_layouts(model, tol, action_tail_kernel=True, action_tail_programs=8)


def test_tail_kernel_config_is_checked():
  with pytest.raises(ValueError, match="action_tail_kernel"):
    configs.get("tiny", action_tail_kernel=True, action_fused_residual=True)
  with pytest.raises(ValueError, match="action_tail_kernel"):
    configs.get("tiny", action_tail_kernel=True, action_gemm_kernel=("ffn_up",))


def test_split_attention_partials_are_merged_in_the_kernel():
  """c as the cross-attention's unmerged key splits (`decode_attention.Partials`): the
  kernel's merge phase gives the tail of the merged output."""
  k = jax.random.split(jax.random.key(7), 3)
  q = jax.random.normal(k[0], (1, M, 4, 16))
  ctx = [jax.random.normal(k[i], (1, 64, 4, 16)) for i in (1, 2)]
  parts = decode_attention.attend(q, *ctx, jnp.array([48]), k_splits=2, max_block=16,
                                  partials=True, interpret=True)
  assert isinstance(parts, decode_attention.Partials) and parts.o.shape == (1, 4, 2, M, 16)
  merged = decode_attention.attend(q, *ctx, jnp.array([48]), k_splits=2, max_block=16,
                                   interpret=True).reshape(M, D)
  np.testing.assert_allclose(parts.merged(jnp.float32).reshape(M, D), merged, rtol=1e-6)
  w = _weights(jnp.float32)
  x, _, e0 = _activations()
  plan = action_tail.plan_for(D, F, programs=8, block_n=16, block_k=16)
  want = action_tail.reference(x, merged, w, e0, 1e-6, jnp.float32)
  np.testing.assert_allclose(action_tail.reference(x, parts, w, e0, 1e-6, jnp.float32), want,
                             rtol=1e-6, atol=1e-6)
  got, _ = action_tail.tail(x, parts, w, e0, 1e-6, plan, dtype=jnp.float32, fused=False,
                            interpret=True)
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
