import json

import chex
import numpy as np
import jax
import jax.numpy as jnp
import optax
import pytest
from flax import nnx

from conftest import randomize_heads, run_module
from wam_jax import configs, train
from wam_jax.batch import example_batch
from wam_jax.model import WorldActionModel


def test_schedule_warmup_then_cosine():
  cfg = configs.OptimConfig(learning_rate=1e-3, total_steps=1000)
  s = train.learning_rate_schedule(cfg)
  np.testing.assert_allclose(s(0), 0.0)
  np.testing.assert_allclose(s(25), 5e-4, rtol=1e-5)   # linear warm-up over 5% = 50 steps
  np.testing.assert_allclose(s(50), 1e-3, rtol=1e-5)
  np.testing.assert_allclose(s(525), 5e-4, rtol=1e-3)  # cosine midpoint
  np.testing.assert_allclose(s(1000), 0.0, atol=1e-9)


def test_defaults_are_the_papers():
  cfg = configs.OptimConfig()
  assert (cfg.learning_rate, cfg.weight_decay, cfg.warmup_fraction) == (5e-5, 1e-2, 0.05)


def test_weight_decay_only_on_kernels(tiny_model):
  from flax import nnx as _nnx
  mask = train._decay_mask(_nnx.state(tiny_model, _nnx.Param))
  flat = {jax.tree_util.keystr(p): v for p, v in jax.tree_util.tree_flatten_with_path(mask)[0]}
  assert all(v for k, v in flat.items() if "kernel" in k)
  assert not any(v for k, v in flat.items() if "kernel" not in k)
  assert any("bias" in k for k in flat) and any("modulation" in k for k in flat)


def test_clipping_bounds_the_update():
  tx = train.make_optimizer(configs.OptimConfig(learning_rate=1.0, total_steps=20, clip_norm=1.0,
                                                weight_decay=0.0))
  params = {"w": jnp.ones((8, 8))}
  clipped = optax.clip_by_global_norm(1.0).update({"w": 1e6 * jnp.ones((8, 8))}, None)[0]
  np.testing.assert_allclose(optax.tree.norm(clipped), 1.0, rtol=1e-5)
  state = tx.init(params)
  upd, _ = tx.update({"w": 1e6 * jnp.ones((8, 8))}, state, params)
  assert np.isfinite(np.asarray(upd["w"])).all()


@pytest.fixture(scope="module")
def state_and_step(tiny_cfg):
  model = randomize_heads(WorldActionModel(tiny_cfg, rngs=nnx.Rngs(0)))
  st = train.create_train_state(model, configs.OptimConfig(learning_rate=1e-3, total_steps=100))
  loss_cfg = configs.LossConfig(fourd_weight=0.1)
  counted = chex.assert_max_traces(lambda s, b, r: train.train_step(s, b, r, loss_cfg), n=1)
  return st, jax.jit(counted, donate_argnums=(0,))


def test_train_step_updates_donates_and_never_retraces(state_and_step, tiny_batch):
  st, step = state_and_step
  before = jax.tree.map(np.array, st.params)  # copies: a zero-copy view blocks donation
  leaf = jax.tree.leaves(st.params)[0]
  st, m0 = step(st, tiny_batch, jax.random.key(0))
  assert leaf.is_deleted()  # the old state's buffers were donated
  for i in range(3):  # new batch values and rngs, same shapes: no retrace (chex would raise)
    batch = jax.tree.map(jnp.asarray, example_batch(configs.get("tiny"), 4, seed=i + 1))
    st, m = step(st, batch, jax.random.key(i + 1))
    jax.block_until_ready(m)
  assert int(st.step) == 4
  for k in ("loss/total", "loss/video", "loss/action", "loss/delta", "loss/align", "loss/4d",
            "grad_norm", "learning_rate"):
    assert np.isfinite(float(m[k])), k
  changed = jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - b).max()), st.params, before)
  assert min(jax.tree.leaves(changed)) > 0  # every parameter, student included, is trained


@pytest.mark.slow
def test_tiny_model_overfits_one_batch_and_reproduces_its_chunk(tmp_path):
  """500 steps on one batch, then the cached action loop: `python -m experiments.overfit`."""
  run_module("experiments.overfit", "--out", str(tmp_path / "r.json"), timeout=800)
  r = json.loads((tmp_path / "r.json").read_text())
  print(f"overfit: total loss {r['loss_first']:.3f} -> {r['loss_last']:.4f} "
        f"({r['loss_first'] / r['loss_last']:.1f}x); action-loop RMSE {r['rmse']:.4f} "
        f"vs chunk RMS {r['rms']:.3f}")
  assert r["loss_first"] / r["loss_last"] >= 10
  assert r["rmse"] < 0.25 * r["rms"]  # measured 0.10-0.13 vs RMS 0.63 at 500 steps
