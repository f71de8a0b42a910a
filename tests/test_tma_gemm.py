"""The Mosaic GPU GEMM and FFN kernels (`tma_gemm`, `tma_ffn`): their plans and jnp
references on the CPU, and their lowering for an H100 (deviceless: needs jax-cuda12-plugin).
The kernels' numbers are checked on the GPU by `bench_loop_gemm`'s `tma` rows against XLA."""

import ast
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from wam_jax import layers, tma_ffn, tma_gemm

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _data(k, n, m=32, seed=0):
  kx, kw, kb = jax.random.split(jax.random.key(seed), 3)
  x = jax.random.normal(kx, (m, k), jnp.float32).astype(jnp.bfloat16)
  w = (jax.random.normal(kw, (k, n), jnp.float32) / k ** 0.5).astype(jnp.bfloat16)
  return x, w, jax.random.normal(kb, (n,), jnp.float32)


def test_reference_is_the_transposed_linear_and_reads_the_first_rows():
  x, w, b = _data(256, 128)
  want = (jnp.dot(x, w, preferred_element_type=jnp.float32) + b).astype(jnp.bfloat16)
  np.testing.assert_array_equal(tma_gemm.reference_t(x.T, w, b), want.T)
  # A taller xT (q|k|v's rows, o reading the first third): only its first K rows count.
  tall = jnp.concatenate([x.T, jnp.full((512, 32), 1e4, jnp.bfloat16)])
  np.testing.assert_array_equal(tma_gemm.reference_t(tall, w, b), want.T)


def test_supports_names_what_the_kernel_cannot_take():
  x, w, _ = _data(256, 128)
  t = tma_gemm.TmaTiling(tile_k=128, splits=2)
  assert tma_gemm.supports(x.T, w, t) is None
  assert "rows" in tma_gemm.supports(x.T[:128], w, t)
  assert "multiples of 32" in tma_gemm.supports(x.T[:, :16], w, t)
  assert "multiple of 64" in tma_gemm.supports(x.T, w[:, :96], t)
  assert "splits" in tma_gemm.supports(x.T, w, tma_gemm.TmaTiling(tile_k=256, splits=2))
  assert "bf16" in tma_gemm.supports(x.T.astype(jnp.float32), w.astype(jnp.float32), t)
  with pytest.raises(ValueError, match="tma_gemm: input width"):
    tma_gemm.gemm_t(x.T[:128], w, None, t)


@pytest.mark.parametrize("k,n,tile_k,want", [
    (1024, 9216, 128, 1),  # q|k|v: 144 tiles of 64
    (3072, 1024, 128, 8),  # o: 16 tiles
    (1024, 4096, 128, 2),  # FFN up: 64 tiles
    (1024, 1024, 256, 4),  # a split may not be narrower than tile_k
])
def test_splits_reach_the_ctas_within_tile_k(k, n, tile_k, want):
  assert tma_gemm.splits_for(k, n, tile_k, 128) == want


def test_ffn_plan_and_reference():
  assert tma_ffn.plan(1024, 4096, 1024, 128, 128) == (2, 8)
  # wam-5b's action FFN: 128 CTAs of 220 KB at batch 1; batch 2 (64 rows) fits no grid.
  assert tma_ffn.fit(32, 1024, 4096, 1024) == (128, 128)
  assert tma_ffn.smem_bytes(32, 1024, 4096, 1024, 128) == 225_536
  assert tma_ffn.fit(64, 1024, 4096, 1024) is None and tma_ffn.fit(16, 1024, 4096, 1024) is None
  with pytest.raises(ValueError, match="down GEMM of width 4096"):
    tma_ffn.plan(2048, 4096, 1024, 128, 1024)
  with pytest.raises(ValueError, match="up GEMM"):
    tma_ffn.plan(1024, 4096, 1024, 96, 128)
  x, w1, b1 = _data(128, 256)
  _, w2, b2 = _data(256, 128, seed=1)
  v = jnp.linspace(-6, 6, 101)
  np.testing.assert_allclose(tma_ffn._gelu_tanh(v), layers.gelu_tanh(v), atol=1e-6)
  h = layers.gelu_tanh(jnp.dot(x, w1, preferred_element_type=jnp.float32) + b1)
  want = jnp.dot(h.astype(jnp.bfloat16), w2, preferred_element_type=jnp.float32) + b2
  got = tma_ffn.reference_t(x.T, w1, b1, w2, b2, out_dtype=jnp.float32)
  np.testing.assert_allclose(got, want.T, rtol=1e-5, atol=1e-5)
  linear = tma_ffn.reference_t(x.T, w1, b1, w2, b2, gelu=False, out_dtype=jnp.float32)
  assert float(jnp.abs(linear - got).max()) > 0.1  # the switch is not a no-op


@pytest.mark.timeout(600)
def test_kernels_lower_for_an_h100_without_a_device():
  """Mosaic GPU lowers and XLA:GPU compiles both kernels at the loop's shapes for an H100
  target on this CPU: one Mosaic custom call each, the split sums as XLA fusions, no cast
  kernel for a bf16 bias."""
  pytest.importorskip("jax_plugins.xla_cuda12", reason="deviceless lowering needs jax-cuda12-plugin")
  script = textwrap.dedent("""
      import jax, jax.numpy as jnp
      from experiments import kernel_count
      from wam_jax import tma_ffn, tma_gemm
      sh = jax.sharding.NamedSharding(kernel_count.gpu_mesh("h100"), jax.sharding.PartitionSpec())
      S = lambda s, d=jnp.bfloat16: jax.ShapeDtypeStruct(s, d, sharding=sh)
      def count(f, *args):
        t = jax.jit(f).lower(*args).compile().as_text()
        return t.count('custom_call_target="mosaic'), t.count(" fusion(")
      t = tma_gemm.TmaTiling(tile_k=128, steps=4, splits=8)
      print(count(lambda x, w, b: tma_gemm.linear_t(x, w, b, t), S((3072, 32)),
                  S((3072, 1024)), S((1024,), jnp.float32)))
      print(count(lambda x, w, b: tma_gemm.linear_t(x, w, b), S((1024, 32)),
                  S((1024, 9216)), S((9216,))))  # a bf16 bias, read as stored
      print(count(lambda *a: tma_ffn.ffn_t(*a, extra_barriers=1), S((1024, 32)),
                  S((1024, 4096)), S((4096,), jnp.float32), S((4096, 1024)),
                  S((1024,), jnp.float32)))
      print(count(tma_ffn.ffn, S((32, 1024)), S((1024, 4096)), S((4096,)), S((4096, 1024)),
                  S((1024,))))  # the model's rows and bf16 biases
  """)
  out = subprocess.run([sys.executable, "-c", script], check=True, capture_output=True,
                       text=True, timeout=540, cwd=ROOT, env=dict(os.environ, JAX_PLATFORMS="cpu"))
  split, whole, ffn_t, ffn = map(ast.literal_eval, out.stdout.strip().splitlines()[-4:])
  assert split == (1, 1) and whole == (1, 0) and ffn_t[0] == 1
  # The Mosaic call and one fusion (split sum, b2, transpose back to rows); the other
  # fusion zeroes the semaphores.
  assert ffn == (1, 2)


def test_action_velocity_with_the_ffn_kernel_equals_xla():
  """`action_ffn_kernel` in both layouts: the tiny bf16 expert's FFN fits the kernel (2
  CTAs, tile_k 64; off CUDA its jnp reference runs, the dispatch and weights as on the
  GPU) and the velocity equals XLA's composition to bf16 rounding; the served Planner keeps
  the up-projection's bias whole."""
  from test_residual_norm import _model, velocity_in_both_layouts
  from wam_jax import configs, inference
  model = _model("bfloat16", "pallas")
  cfg = model.config
  assert tma_ffn.fit(2 * cfg.action_horizon, cfg.action_dim, cfg.action_ffn_dim,
                     cfg.action_dim) == (2, 64)
  served = velocity_in_both_layouts(model, 2e-2, action_ffn_kernel=True)
  planner = inference.Planner(served, num_steps=1)
  names = inference._names(nnx.split(served)[1])
  kept = {n for n, slot in zip(names, planner.packing.slots)
          if slot.index is None and slot.offset is None}
  biases = {n for n in names if n.endswith("action/ffn/fc1/bias")}
  assert biases and biases <= kept
  with pytest.raises(ValueError, match="action_ffn_kernel"):
    configs.get("tiny", action_ffn_kernel=True, action_gemm_kernel=("ffn_up",))
