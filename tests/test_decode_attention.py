"""The Pallas decode-attention kernel (interpreted on CPU) against XLA's attention."""

import ast
import dataclasses
import os
import subprocess
import sys
import textwrap

import numpy as np
import jax
import jax.numpy as jnp
import pytest
from flax import nnx

from conftest import randomize_heads
from wam_jax import attention, configs, decode_attention, inference, rope
from wam_jax.batch import example_batch, observation
from wam_jax.model import WorldActionModel

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _qkv(b=2, l=32, h=3, s=96, d=128, dtype=jnp.float32, seed=0):
  kq, kk, kv = jax.random.split(jax.random.key(seed), 3)
  return (jax.random.normal(kq, (b, l, h, d), dtype), jax.random.normal(kk, (b, s, h, d), dtype),
          jax.random.normal(kv, (b, s, h, d), dtype))


@pytest.mark.parametrize("k_splits", [1, 3])
@pytest.mark.parametrize("lengths", [None, (50, 96)])
def test_kernel_equals_xla_attention(k_splits, lengths):
  q, k, v = _qkv()
  n = None if lengths is None else jnp.array(lengths)
  ref = jax.nn.dot_product_attention(q, k, v, key_value_seq_lengths=n)
  out = decode_attention.attend(q, k, v, n, k_splits=k_splits, interpret=True)
  np.testing.assert_allclose(out, ref, rtol=2e-5, atol=2e-5)
  if n is not None:  # the lengths matter: keys past them are not read
    v2 = v.at[0, 50:].set(1e3)
    np.testing.assert_allclose(decode_attention.attend(q, k, v2, n, k_splits=k_splits,
                                                       interpret=True), out, atol=1e-6)


@pytest.mark.parametrize("how", ["merge_kernel", "last_merge"])
@pytest.mark.parametrize("lengths", [None, (50, 96), (0, 20)])
def test_merge_kernel_equals_xla_merge(lengths, how):
  """The key splits merged by a Pallas kernel of their own, or by the split that finishes
  last (its semaphores at nonzero bases), written straight into [B, L, H, K]: the same as
  XLA's merge, also where whole splits hold no valid key (length 20 leaves two of three
  empty) and where a row has none at all (length 0: zeros)."""
  q, k, v = _qkv()
  n = None if lengths is None else jnp.array(lengths)
  xla = decode_attention.attend(q, k, v, n, k_splits=3, interpret=True)
  out = decode_attention.attend(q, k, v, n, k_splits=3, interpret=True, **{how: True})
  np.testing.assert_allclose(out, xla, rtol=1e-6, atol=1e-6)
  empty = int(lengths is not None and lengths[0] == 0)  # XLA's row would be the mean of v
  if empty:
    np.testing.assert_array_equal(out[0], 0.0)
  ref = jax.nn.dot_product_attention(q, k, v, key_value_seq_lengths=n)
  np.testing.assert_allclose(out[empty:], ref[empty:], rtol=2e-5, atol=2e-5)
  # Split maxima 80 apart: exp(m_j - max) must not overflow or lose the larger split.
  o, m, s = (jax.random.normal(jax.random.key(i), shape, jnp.float32) for i, shape in
             enumerate([(1, 2, 3, 32, 128), (1, 2, 3, 32), (1, 2, 3, 32)]))
  m, s = m + jnp.array([0.0, 80.0, -80.0])[:, None], jnp.abs(s) + 1.0
  kernel = decode_attention.merge(o, m, s, jnp.float32, kernel=True, interpret=True)
  np.testing.assert_allclose(kernel, decode_attention.merge(o, m, s, jnp.float32),
                             rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("splits", [2, 6])
def test_fused_merge_equals_the_merge_by_reductions(splits):
  """XLA's merge unrolled over the splits (one fusion) against the one written with
  reductions over the split axis (two), and both against the softmax over all the keys they
  stand for: split maxima 80 apart, so exp(m_j - max) must neither overflow nor lose the
  largest split; an empty split (s = 0, m = the masked logit) adds nothing."""
  b, h, l, d = 1, 3, 32, 16
  keys = jax.random.normal(jax.random.key(1), (b, h, splits, 8), jnp.float32)
  sign = jnp.where(jnp.arange(splits) % 2, -1.0, 1.0)  # maxima 0, -80, 160, -240, ...
  logits = keys + (80.0 * jnp.arange(splits) * sign)[:, None]
  vals = jax.random.normal(jax.random.key(2), (b, h, splits, 8, d), jnp.float32)
  m = logits.max(-1)
  p = jnp.exp(logits - m[..., None])
  o, s = jnp.einsum("bhjs,bhjsd->bhjd", p, vals), p.sum(-1)
  o, m, s = (jnp.broadcast_to(x[:, :, :, None], x.shape[:3] + (l,) + x.shape[3:])
             for x in (o, m, s))
  m, s = m.at[:, :, 0].set(-0.7 * float(jnp.finfo(jnp.float32).max)), s.at[:, :, 0].set(0.0)
  o = o.at[:, :, 0].set(0.0)
  fused = decode_attention.merge(o, m, s, jnp.float32)
  two = decode_attention.merge(o, m, s, jnp.float32, fused=False)
  np.testing.assert_allclose(fused, two, rtol=1e-6, atol=1e-6)
  w = jax.nn.softmax(logits[:, :, 1:].reshape(b, h, -1), axis=-1)
  want = jnp.einsum("bhs,bhsd->bhd", w, vals[:, :, 1:].reshape(b, h, -1, d))
  np.testing.assert_allclose(fused, jnp.broadcast_to(want[:, None], (b, l, h, d)),
                             rtol=1e-5, atol=1e-5)


SPLITS = [(1, False, "xla"), (3, False, "xla"), (1, True, "xla"), (3, True, "merge_kernel"),
          (3, False, "last_merge"), (3, True, "last_merge")]


@pytest.mark.parametrize("k_splits,own_split,merge", SPLITS)
def test_two_key_sets_equal_attention_over_their_concatenation(k_splits, own_split, merge):
  """Cached prefix + own rows, the own rows given as planes of larger arrays (as the action
  loop passes its rope output and fused q|k|v GEMM output); split, the own set goes whole to
  the last split or (`own_split`) to a program of its own."""
  q, kp, vp = _qkv(s=96)
  _, ko, vo = _qkv(s=32, seed=1)
  qk = jnp.stack([q, ko], axis=2)  # [B, L, 2, H, K]
  y = jnp.stack([ko * 0, ko * 0 + 5.0, vo], axis=2)  # v is plane 2; the others must not leak
  ref = jax.nn.dot_product_attention(q, jnp.concatenate([kp, ko], 1), jnp.concatenate([vp, vo], 1))
  out = decode_attention.attend((qk, 0), kp, vp, extra_kv=((qk, 1), (y, 2)), k_splits=k_splits,
                                own_split=own_split, interpret=True,
                                **({} if merge == "xla" else {merge: True}))
  np.testing.assert_allclose(out, ref, rtol=2e-5, atol=2e-5)
  np.testing.assert_array_equal(decode_attention.unplane((y, 2)), vo)
  with pytest.raises(ValueError, match="plane 3"):
    decode_attention.plane((y, 3))


@pytest.mark.parametrize("k_splits,own_split,merge", SPLITS)
def test_rotary_in_kernel_equals_rotating_first(k_splits, own_split, merge):
  """q and the own keys unrotated with the queries' tables: the kernel rotates them on chip
  (pairs split and joined in registers) and must equal `rope.apply` then attention; the
  cached keys are taken as already rotated. The XLA fallback of `cached_attention` rotates
  the same way."""
  q, kp, vp = _qkv(s=96)
  _, ko, vo = _qkv(s=32, seed=1)
  qk = jnp.stack([q, ko], axis=2)
  cos, sin = rope.tables(np.random.default_rng(0).uniform(0, 9, (32, 3)), 128, 10000.0)
  rq, rk = rope.apply(q, cos, sin), rope.apply(ko, cos, sin)
  ref = jax.nn.dot_product_attention(rq, jnp.concatenate([kp, rk], 1),
                                     jnp.concatenate([vp, vo], 1))
  out = decode_attention.attend((qk, 0), kp, vp, extra_kv=((qk, 1), vo), rope=(cos, sin),
                                k_splits=k_splits, own_split=own_split, interpret=True,
                                **({} if merge == "xla" else {merge: True}))
  np.testing.assert_allclose(out, ref, rtol=2e-5, atol=2e-5)
  xla = attention.cached_attention((qk, 0), (kp, vp), ((qk, 1), vo), "xla", rope=(cos, sin))
  np.testing.assert_allclose(xla, ref, rtol=2e-6, atol=2e-6)
  assert float(jnp.abs(out - attention.cached_attention((qk, 0), (kp, vp), ((qk, 1), vo),
                                                        "xla")).max()) > 1e-2  # rope matters
  assert "one key per query" in decode_attention.supports(q, kp, rope=True)
  x = jax.random.normal(jax.random.key(2), (32, 128))  # the tile rotation: Wan's, bit for bit
  np.testing.assert_array_equal(decode_attention._rotate(x, cos, sin),
                                rope.apply(x[None, :, None], cos, sin)[0, :, 0])


def test_bf16_kernel_stays_within_bf16_tolerance():
  q, k, v = _qkv(b=1, l=32, h=4, s=416, dtype=jnp.bfloat16)
  f32 = lambda x: x.astype(jnp.float32)
  ref = jax.nn.dot_product_attention(f32(q), f32(k), f32(v))
  out = f32(decode_attention.attend(q, k, v, interpret=True))
  assert float(jnp.linalg.norm(out - ref) / jnp.linalg.norm(ref)) < 1e-2


def test_unsupported_shapes_are_named_and_fall_back_to_xla():
  q, k, v = _qkv(l=24)
  q32 = _qkv()[0]
  assert "queries 24" in decode_attention.supports(q, k)
  assert "not a multiple of 16" in decode_attention.supports(*_qkv(s=40)[:2])
  assert "40 keys in 1 splits" in decode_attention.supports(q32, k, _qkv(s=40)[1], k_splits=3)
  assert "grouped heads" in decode_attention.supports(q32, k[:, :, :1])
  with pytest.raises(ValueError, match="queries 24"):
    decode_attention.attend(q, k, v, interpret=True)
  np.testing.assert_array_equal(attention.sdpa(q, k, v, implementation="pallas"),
                                attention.sdpa(q, k, v, implementation="xla"))
  assert any("Pallas: queries 24" in key[-1] for key in attention._FALLBACKS)


def test_action_loop_with_pallas_attention_equals_xla():
  """The whole served action loop (self-attention over the 4P cached prefix and the step's
  own H_a rows, 64 keys; cross-attention over the padded action context) with the kernel in
  place of XLA's attention."""
  base = configs.get("tiny", canvas_width=128)  # 8 tokens per frame: 4P + 32 = 64 keys
  assert 4 * base.tokens_per_frame + base.action_horizon == 64
  model = WorldActionModel(dataclasses.replace(base, action_attention_impl="xla"),
                           rngs=nnx.Rngs(0))
  randomize_heads(model)
  obs = observation(example_batch(base, 2, seed=1))
  actions = {}
  for impl, splits, merge, own in (("xla", (1, 1), "xla", False),
                                   ("pallas", (1, 1), "xla", False),
                                   ("pallas", (2, 1), "xla", False),
                                   ("pallas", (2, 2), "kernel", False),
                                   ("pallas", (2, 2), "kernel", True),
                                   ("pallas", (2, 2), "last", True)):
    model.config = dataclasses.replace(base, action_attention_impl=impl, decode_splits=splits,
                                       decode_merge_kernel=merge == "kernel",
                                       decode_last_merge=merge == "last", decode_own_split=own)
    attention._FALLBACKS.clear()
    planner = inference.Planner(model, 4)
    actions[impl, splits, merge, own] = planner.plan(obs, jax.random.key(2))
    assert not attention._FALLBACKS, attention._FALLBACKS  # every loop call took the kernel
  xla = actions.pop(("xla", (1, 1), "xla", False))
  assert float(jnp.abs(xla).max()) > 0.5
  for out in actions.values():  # unsplit, split (merged by XLA, by the merge kernel, by the
    # last split; own keys in a program of their own)
    np.testing.assert_allclose(out, xla, rtol=1e-4, atol=1e-4)


def test_pallas_action_loop_carries_no_kv_slots():
  """With the kernel, the loop neither pads the cache into 4P + H_a slot buffers nor writes
  its K/V into them: no array of that many key rows exists in the compiled program (outside
  the kernel's CPU interpretation); the XLA path, same shapes, has them."""
  base = configs.get("tiny", canvas_width=128)
  rows = 4 * base.tokens_per_frame + base.action_horizon
  obs = observation(example_batch(base, 1, seed=0))

  def slot_ops(impl):
    cfg = dataclasses.replace(base, action_attention_impl=impl)
    planner = inference.Planner(WorldActionModel(cfg, rngs=nnx.Rngs(0)), 2)
    cache = planner.prefill(obs)
    text = planner._sample.lower(planner.leaves, cache, jax.random.key(0), None,
                                 jnp.int32(0)).compile().as_text()
    ours = [l for l in text.splitlines() if "decode_attention" not in l]
    return cache, [l for l in ours if f"[1,{rows},{base.num_heads},{base.head_dim}]" in l
                   or "dynamic-update-slice(" in l]

  cache, found = slot_ops("pallas")
  assert cache["k"][0].shape[1] == 4 * base.tokens_per_frame  # the prefix alone
  assert not found, found
  assert base.action_kv_slots and slot_ops("xla")[1]


def test_merges_lower_for_an_h100_to_their_kernel_counts_without_a_device():
  """Deviceless (H100 target): the cross-attention shape with 11 key splits is four kernels
  with XLA's merge by reductions, two with it unrolled (the fused merge, the default: the
  attention and one loop fusion) and one with `last_merge` (its semaphores a literal of the
  program, no broadcast or iota kernel to make them)."""
  pytest.importorskip("jax_plugins.xla_cuda12", reason="deviceless lowering needs jax-cuda12-plugin")
  script = textwrap.dedent("""
      import jax, jax.numpy as jnp
      from experiments import kernel_count
      from wam_jax import decode_attention as da
      sh = jax.sharding.NamedSharding(kernel_count.gpu_mesh("h100"), jax.sharding.PartitionSpec())
      S = lambda s, d=jnp.bfloat16: jax.ShapeDtypeStruct(s, d, sharding=sh)
      counts = []
      for how in ({"merge_fused": False}, {}, {"last_merge": True}):
        f = lambda q, k, v, n: da.attend(q, k, v, n, k_splits=11, **how)
        t = jax.jit(f).lower(S((1, 32, 8, 128)), S((1, 704, 8, 128)), S((1, 704, 8, 128)),
                             S((1,), jnp.int32)).compile().as_text()
        entry = t[t.index("ENTRY"):]
        counts.append(sum(" fusion(" in l or "custom-call(" in l for l in entry.splitlines()))
      print(tuple(counts))
  """)
  out = subprocess.run([sys.executable, "-c", script], check=True, capture_output=True,
                       text=True, timeout=300, cwd=ROOT, env=dict(os.environ, JAX_PLATFORMS="cpu"))
  assert ast.literal_eval(out.stdout.strip().splitlines()[-1]) == (4, 2, 1)
