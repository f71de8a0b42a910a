import fnmatch

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from conftest import rel_err
from wam_jax import inference, serving
from wam_jax.batch import observation
from wam_jax.weight_pack import ALIGN, WeightPack


def test_small_weights_pack_per_dtype_and_slice_back_exactly():
  """Big leaves stay whole and in order; small ones share one aligned buffer per dtype, and
  the program's slices give back every value bit for bit."""
  keys = jax.random.split(jax.random.key(0), 5)
  leaves = [jax.random.normal(keys[0], (3,)),
            jax.random.normal(keys[1], (5, 7)).astype(jnp.bfloat16),
            jax.random.normal(keys[2], (300, 300)),  # 90,000 elements: over the limit
            jnp.arange(2, dtype=jnp.int32),
            jax.random.normal(keys[3], (1, 6, 11))]
  packing = WeightPack.plan(leaves)
  assert packing.num_buffers == 4  # the big leaf, then f32, bf16 and int32 packs
  assert packing.slots[2].buffer == 0 and packing.slots[2].offset is None
  assert [s.offset for s in packing.slots if s.offset is not None] == [0, 0, 0, ALIGN]
  packed = jax.jit(packing.pack)(leaves)
  assert [p.shape for p in packed] == [(300, 300), (3 * ALIGN,), (ALIGN,), (ALIGN,)]  # 3, 66
  back = jax.jit(packing.unpack)(packed)
  for got, want in zip(back, leaves, strict=True):
    assert got.dtype == want.dtype
    np.testing.assert_array_equal(got, want)
  with pytest.raises(ValueError, match="expected 4 packed buffers, got 3"):
    packing.unpack(packed[:3])


def test_weights_stack_per_shape_and_index_back_exactly():
  """Leaves sharing a shape and dtype become the rows of one stack, in leaf order; a leaf
  alone in its shape or dtype stays whole; indexing gives back every value bit for bit."""
  keys = jax.random.split(jax.random.key(0), 6)
  leaves = [jax.random.normal(keys[0], (4, 3)),
            jax.random.normal(keys[1], (5,)),
            jax.random.normal(keys[2], (4, 3)),
            jax.random.normal(keys[3], (4, 3)).astype(jnp.bfloat16),  # alone in its dtype
            jax.random.normal(keys[4], (5,)),
            jax.random.normal(keys[5], (4, 3))]
  packing = WeightPack.stack(leaves)
  assert packing.num_buffers == 3  # the bf16 leaf, then the (4, 3) and (5,) stacks
  assert [(s.buffer, s.index) for s in packing.slots] == [(1, 0), (2, 0), (1, 1), (0, None),
                                                           (2, 1), (1, 2)]
  packed = jax.jit(packing.pack)(leaves)
  assert [p.shape for p in packed] == [(4, 3), (3, 4, 3), (2, 5)]
  back = jax.jit(packing.unpack)(packed)
  for got, want in zip(back, leaves, strict=True):
    assert got.dtype == want.dtype
    np.testing.assert_array_equal(got, want)
  kept = WeightPack.stack(leaves, keep=[False] * 5 + [True])  # marked: whole, in leaf order
  assert [(s.buffer, s.index) for s in kept.slots] == [(2, 0), (3, 0), (2, 1), (0, None),
                                                        (3, 1), (1, None)]
  np.testing.assert_array_equal(kept.unpack(kept.pack(leaves))[5], leaves[5])
  # Groups: stacks form within a group only; the (5,) pair is split up, so both stay whole.
  grouped = WeightPack.stack(leaves, groups=["a", "a", "a", "a", "b", "b"])
  assert [(s.buffer, s.index) for s in grouped.slots] == [(4, 0), (0, None), (4, 1), (1, None),
                                                           (2, None), (3, None)]
  for got, want in zip(grouped.unpack(grouped.pack(leaves)), leaves, strict=True):
    np.testing.assert_array_equal(got, want)


def test_packed_planner_passes_fewer_buffers_and_plans_the_same(tiny_model, tiny_batch):
  """Every packing plans what the plain Planner plans, from fewer buffers; the chunk still
  follows the observation; an unknown packing is refused by name."""
  obs = observation(tiny_batch)
  plain = inference.Planner(tiny_model, num_steps=3, pack_weights="none")
  packed = inference.Planner(tiny_model, num_steps=3, pack_weights="small")
  norms = inference.Planner(tiny_model, num_steps=3, pack_weights="norms")
  assert len(packed.leaves) < len(plain.leaves) // 10  # tiny widths: every weight is small
  assert len(packed.leaves) < len(norms.leaves) < len(plain.leaves)  # norms keeps the biases
  ins = plain.instruction(obs["t5_embedding"])
  want = plain.plan(obs, jax.random.key(1), ins)
  got = packed.plan(obs, jax.random.key(1), packed.instruction(obs["t5_embedding"]))
  assert rel_err(got, want) < 1e-6
  np.testing.assert_array_equal(norms.plan(obs, jax.random.key(1), ins),
                                packed.plan(obs, jax.random.key(1), ins))
  stacked = inference.Planner(tiny_model, num_steps=3, pack_weights="stack")
  assert len(stacked.leaves) < len(plain.leaves) // 5  # a layer's shapes repeat per layer
  np.testing.assert_array_equal(stacked.plan(obs, jax.random.key(1), ins), got)
  qkv = inference.Planner(tiny_model, num_steps=3, pack_weights="stack",
                          pack_keep=("*/self_attn/qkv/bias",))
  layers = tiny_model.config.num_layers
  # Each layer's two q|k|v biases come out of stacks that other vectors of their shapes keep.
  assert len(qkv.leaves) == len(stacked.leaves) + 2 * layers
  np.testing.assert_array_equal(qkv.plan(obs, jax.random.key(1), ins), got)
  # Every pattern of the serving default names weights of the serving layout, one a layer
  # and expert at least (a renamed module would leave a pattern keeping nothing).
  names = inference._names(nnx.split(serving.prepare(tiny_model))[1])
  for pattern in inference.STACK_KEEP:
    assert sum(fnmatch.fnmatchcase(n, pattern) for n in names) >= 2 * layers, pattern
  # The default stacks the vectors only: every GEMM matrix and STACK_KEEP weight is handed
  # over whole, as its own buffer.
  default = inference.Planner(tiny_model, num_steps=3)
  slots = default.packing.slots
  for n, slot in zip(names, slots, strict=True):
    if n.endswith(("/kernel", "/qkv/bias", "/norm_qk/scale")):
      assert slot.index is None, n
  assert sum(s.index is not None for s in slots) > len(slots) // 2  # tiny: most are vectors
  kept = [any(fnmatch.fnmatchcase(n, p) for p in inference.STACK_KEEP + inference.MATRICES)
          for n in names]
  shapes = {(x.shape, x.dtype) for x, k in zip(plain.leaves, kept, strict=True) if not k}
  assert sum(kept) < len(default.leaves) <= sum(kept) + len(shapes) < len(plain.leaves)
  np.testing.assert_array_equal(default.plan(obs, jax.random.key(1), ins), got)
  # "layers": the same, but each stack within one block, and every block's rows alike.
  layered = inference.Planner(tiny_model, num_steps=3, pack_weights="layers")
  assert len(default.leaves) < len(layered.leaves) < len(plain.leaves)
  members = {}
  for n, slot in zip(names, layered.packing.slots, strict=True):
    members.setdefault(slot.buffer, set()).add(inference._layer(n))
  assert all(len(m) == 1 for m in members.values())
  rows = lambda b: [(n[len(f"blocks/{b}/"):], s.index) for n, s in
                    zip(names, layered.packing.slots) if n.startswith(f"blocks/{b}/")]
  assert rows(0) == rows(layers - 1) and any(i is not None for _, i in rows(0))
  np.testing.assert_array_equal(layered.plan(obs, jax.random.key(1), ins), got)
  moved = packed.plan(dict(obs, state=obs["state"] + 1), jax.random.key(1), ins)
  assert rel_err(moved, got) > 1e-3
  with pytest.raises(ValueError, match="pack_weights='all'"):
    inference.Planner(tiny_model, num_steps=3, pack_weights="all")
  with pytest.raises(ValueError, match="pack_keep=.*needs a pack_weights"):
    inference.Planner(tiny_model, num_steps=3, pack_weights="none", pack_keep=("*/bias",))
