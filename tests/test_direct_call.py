"""`direct_call.DirectCall`: the runtime executable called directly equals jax's call, and
falls back to it where it cannot be used."""

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from wam_jax import configs, direct_call, inference
from wam_jax.batch import example_batch, observation
from wam_jax.model import WorldActionModel


def _fn(weights, x, key, scale):
  """Some weights unused (jit prunes them: the kept indices matter), a key, a dict."""
  return {"y": weights[0] @ x["a"] * scale + weights[2].sum(),
          "noise": jax.random.normal(key, (3,))}


def test_planner_plan_is_called_directly_and_equals_jit():
  cfg = configs.get("tiny")
  model = WorldActionModel(cfg, rngs=nnx.Rngs(0))
  fast, slow = inference.Planner(model, 2), inference.Planner(model, 2, direct=False)
  obs = [jax.tree.map(jnp.asarray, observation(example_batch(cfg, 1, seed=s))) for s in (0, 1)]
  ins = fast.instruction(obs[0]["t5_embedding"])
  for i in range(4):
    got = fast.plan(obs[i % 2], jax.random.key(i), ins, prefix_len=i % 2)
    want = slow.plan(obs[i % 2], jax.random.key(i), ins, prefix_len=i % 2)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
  assert fast.direct.why_not is None and fast.direct.direct_calls == 3  # the first checked
  # An int prefix length is one cached device scalar a value; arrays pass as they are.
  assert fast._length(1) is fast._length(np.int64(1)) and fast._length(0) is not fast._length(1)
  assert int(fast._length(1)) == 1 and fast._length(jnp.array([0, 2])).dtype == jnp.int32


def test_direct_call_follows_signatures_and_weights():
  call = direct_call.DirectCall(jax.jit(_fn))
  w = [jnp.arange(12.0).reshape(3, 4), jnp.ones(5), jnp.full((2,), 3.0)]
  args = lambda n: ({"a": jnp.ones((4, n))}, jax.random.key(n), jnp.float32(2.0))
  for n in (1, 1, 2, 2):  # a new shape: a program of its own, checked at its first call
    got = call(w, *args(n))
    jax.tree.map(np.testing.assert_array_equal, got, _fn(w, *args(n)))
  assert call.why_not is None and call.direct_calls == 2
  w2 = [2 * w[0], w[1], w[2]]  # a new list: its arrays are the ones read
  got = call(w2, *args(2))
  np.testing.assert_array_equal(got["y"], _fn(w2, *args(2))["y"])
  assert not np.array_equal(got["y"], _fn(w, *args(2))["y"])
  call(w2, *args(2))
  assert call.direct_calls == 3
  host = ({"a": np.ones((4, 2), np.float32)}, jax.random.key(2), np.float32(2.0))
  for calls in (4, 5):  # numpy: put on the weights' device, then the same program
    np.testing.assert_array_equal(call(w2, *host)["y"], got["y"])
    assert call.direct_calls == calls
  assert call.num_programs == 2 and call.why_not is None  # n = 1 and 2


def test_direct_call_falls_back_on_effects():
  def noisy(weights, x):
    jax.debug.callback(lambda v: None, x)
    return weights[0] * x

  call = direct_call.DirectCall(jax.jit(noisy))
  w, x = [jnp.arange(3.0)], jnp.ones(3)
  for _ in range(2):
    np.testing.assert_array_equal(call(w, x), jnp.arange(3.0))
  assert "effects" in call.why_not and call.direct_calls == 0
