"""`l2_prefetch`: its boxes cover every weight once, its calls sit where the action loop
needs them, it changes no value, and it lowers for an H100 as one Mosaic call and no XLA copy
(deviceless: needs jax-cuda12-plugin). What it buys is timed on the GPU (`bench_loop_gemm`
`xla:pf=N` rows, `bench_infer` key `pf=1`)."""

import ast
import dataclasses
import os
import subprocess
import sys
import textwrap

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

from wam_jax import inference, l2_prefetch, serving
from wam_jax.batch import example_batch, observation

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("rows,ctas", [((73728, 24576, 8192, 8192, 32768, 32768), 132),
                                       ((1000, 256, 40), 3), ((255,), 4), ((512, 768), 1)])
def test_boxes_cover_every_row_once_and_balance_the_ctas(rows, ctas):
  base, taken = 0, {}
  per_cta = np.zeros(ctas, int)
  for w, n in enumerate(rows):
    for c in range(ctas):
      for ok, start, length in l2_prefetch.boxes_of(c, n, base, ctas):
        if ok:
          assert 0 < length <= l2_prefetch.BOX_ROWS and start + length <= n
          assert (w, start) not in taken
          taken[(w, start)] = length
          per_cta[c] += 1
    assert sum(v for (i, _), v in taken.items() if i == w) == n  # whole, no overlap
    base += -(-n // l2_prefetch.BOX_ROWS)
  assert per_cta.max() - per_cta.min() <= 1  # one numbering over all weights: dealt evenly


def _prefetches(jaxpr) -> list[tuple]:
  """The `l2_prefetch` kernels of a jaxpr (nested ones too), as their weights' viewed
  shapes, in program order (`plgpu.kernel` traces to `mpmd_map`)."""
  found = []
  for eqn in jaxpr.eqns:
    if eqn.primitive.name == "mpmd_map" and eqn.params.get("name") == "l2_prefetch":
      found.append(tuple(tuple(v.aval.shape) for v in eqn.invars[1:]))
    for sub in jax.extend.core.jaxprs_in_params(eqn.params):
      found += _prefetches(sub)
  return found


def test_served_action_loop_prefetches_each_layers_later_weights_and_the_next_qkv():
  """With `action_l2_prefetch`, each served layer issues two prefetches: its o, cross q / o
  and FFN matrices (after q|k|v), then the next layer's q|k|v (before the FFN; the last
  layer: layer 0's); off CUDA they are no-ops, so the velocity is bit for bit the same."""
  from test_residual_norm import _model
  model = _model("bfloat16", "pallas")
  base = model.config
  obs = observation(example_batch(base, 1, seed=1))
  served = serving.prepare(model)
  cache = inference.prefill(served, obs)
  x = jax.random.normal(jax.random.key(0), cache["action_mask"].shape)
  sigma = jnp.broadcast_to(jnp.linspace(0.1, 0.9, base.action_horizon), x.shape[:2])
  ref = served.action_velocity(cache, x, sigma)
  served.config = dataclasses.replace(base, action_l2_prefetch=True)
  got = served.action_velocity(cache, x, sigma)
  np.testing.assert_array_equal(np.asarray(got, np.float32), np.asarray(ref, np.float32))

  calls = _prefetches(jax.make_jaxpr(served.action_velocity)(cache, x, sigma).jaxpr)
  view = lambda *ws: tuple((w.size // l2_prefetch.LANES, l2_prefetch.LANES) for w in ws)
  layers = list(served.blocks)
  assert len(calls) == 2 * len(layers)
  for i, blk in enumerate(layers):
    assert calls[2 * i] == view(*blk.action.later_weights())
    assert calls[2 * i + 1] == view(*layers[(i + 1) % len(layers)].action.qkv_weights())
  # The training layout (a layer scan) prefetches nothing: a weight slice handed to a kernel
  # would be copied out of its stack.
  model.config = served.config
  stacked = inference.prefill(model, obs)
  assert _prefetches(jax.make_jaxpr(model.action_velocity)(stacked, x, sigma).jaxpr) == []
  a = layers[0].action
  assert [w.shape for w in a.later_weights()] == [
      a.self_attn.o.kernel.shape, a.cross_attn.q.kernel.shape, a.cross_attn.o.kernel.shape,
      a.ffn.fc1.kernel.shape, a.ffn.fc2.kernel.shape]


def test_prefetch_config_refuses_the_fused_blocks():
  from wam_jax import configs
  with pytest.raises(ValueError, match="action_l2_prefetch"):
    configs.get("tiny", action_l2_prefetch=True, action_fused_residual=True)


def test_prefetch_lowers_for_an_h100_as_one_call_without_a_device():
  """Mosaic GPU lowers the prefetch at the loop's widths for an H100 target on this CPU: one
  custom call (it copies its operand through itself: no copy kernel of XLA's), placed
  between the GEMM that made its operand and the GEMM that reads its output."""
  pytest.importorskip("jax_plugins.xla_cuda12", reason="deviceless lowering needs jax-cuda12-plugin")
  script = textwrap.dedent("""
      import jax, jax.numpy as jnp
      from experiments import kernel_count
      from wam_jax import l2_prefetch
      sh = jax.sharding.NamedSharding(kernel_count.gpu_mesh("h100"), jax.sharding.PartitionSpec())
      S = lambda s: jax.ShapeDtypeStruct(s, jnp.bfloat16, sharding=sh)
      def f(x, w_qkv, w_o, w_up):
        y = l2_prefetch.prefetch(jnp.dot(x, w_qkv), w_o, w_up)
        return jnp.dot(y[:, :3072], w_o)
      t = jax.jit(f).lower(S((32, 1024)), S((1024, 9216)), S((3072, 1024)),
                           S((1000, 128))).compile().as_text()
      entry = t[t.index("ENTRY"):]
      call = [l for l in entry.splitlines() if 'custom_call_target="mosaic' in l]
      print((len(call), t.count(" copy("), entry.index("mosaic") < entry.rindex("fusion(")))
  """)
  out = subprocess.run([sys.executable, "-c", script], check=True, capture_output=True,
                       text=True, timeout=300, cwd=ROOT, env=dict(os.environ, JAX_PLATFORMS="cpu"))
  assert ast.literal_eval(out.stdout.strip().splitlines()[-1]) == (1, 0, True)
