"""Checkpoints: bitwise kill-and-resume, keep policy, interrupted saves, NaN stop."""

import os
import subprocess
import sys

import numpy as np
import jax
import jax.numpy as jnp
import pytest
from flax import nnx

from checkpoints.manager import TrainCheckpointer
from experiments import loop
from wam_jax import configs, train
from wam_jax.batch import example_batch
from wam_jax.model import WorldActionModel

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OPTIM = configs.OptimConfig(learning_rate=1e-3, total_steps=20)


def fresh(cfg, seed=0):
  return train.create_train_state(WorldActionModel(cfg, rngs=nnx.Rngs(seed)), OPTIM)


@pytest.fixture(scope="module")
def step_fn():
  return train.jit_train_step(configs.LossConfig(fourd_weight=0.1))


def batches(cfg):
  data = [jax.tree.map(jnp.asarray, example_batch(cfg, 2, seed=i)) for i in range(3)]
  return lambda step: data[step % 3]


def leaves(state):
  return [np.asarray(x) for x in jax.tree.leaves(state)]


def test_kill_and_resume_is_bitwise(tiny_cfg, step_fn, tmp_path):
  straight, hist = loop.run(fresh(tiny_cfg), step_fn, batches(tiny_cfg), 6, seed=7)
  ckpt = TrainCheckpointer(str(tmp_path / "ckpt"))
  _, first = loop.run(fresh(tiny_cfg), step_fn, batches(tiny_cfg), 3, seed=7, ckpt=ckpt,
                      save_every=3, meta_fn=lambda s: {"data": {"next_index": 2 * s}})
  ckpt.close()
  del ckpt  # "killed": nothing survives but the directory
  ckpt = TrainCheckpointer(str(tmp_path / "ckpt"))
  state, meta = ckpt.restore(fresh(tiny_cfg, seed=123))
  assert int(state.step) == 3 and meta == {"data": {"next_index": 6}, "seed": 7}
  resumed, second = loop.run(state, step_fn, batches(tiny_cfg), 6, seed=meta["seed"])
  assert [h["loss/total"] for h in first + second] == [h["loss/total"] for h in hist]
  for a, b in zip(leaves(resumed), leaves(straight)):
    np.testing.assert_array_equal(a, b)


def test_keep_policy(tiny_cfg, step_fn, tmp_path):
  ckpt = TrainCheckpointer(str(tmp_path / "ckpt"), max_to_keep=2)
  loop.run(fresh(tiny_cfg), step_fn, batches(tiny_cfg), 4, seed=0, ckpt=ckpt, save_every=1)
  ckpt.wait()
  assert ckpt.all_steps() == [3, 4]
  ckpt.close()


def test_nan_loss_stops_with_last_good_checkpoint_intact(tiny_cfg, step_fn, tmp_path):
  good = batches(tiny_cfg)

  def poisoned(step):
    b = good(step)
    return dict(b, actions=b["actions"] * jnp.nan) if step == 2 else b

  ckpt = TrainCheckpointer(str(tmp_path / "ckpt"))
  with pytest.raises(loop.NonFiniteLoss, match="non-finite loss at step 2.*last good checkpoint: 2"):
    loop.run(fresh(tiny_cfg), step_fn, poisoned, 5, seed=0, ckpt=ckpt, save_every=1)
  ckpt.wait()
  state, _ = ckpt.restore(fresh(tiny_cfg, seed=5))
  assert int(state.step) == 2
  assert all(np.isfinite(x).all() for x in leaves(state))
  ckpt.close()


KILL_DURING_SAVE = r"""
import os, signal, sys
import jax, jax.numpy as jnp
from checkpoints.manager import TrainCheckpointer
from wam_jax import configs, train
from wam_jax.model import WorldActionModel
from flax import nnx
cfg = configs.get("tiny", video_dim=512, video_ffn_dim=2048, num_heads=16)  # ~100 MB of state
state = train.create_train_state(WorldActionModel(cfg, rngs=nnx.Rngs(0)), configs.OptimConfig())
ckpt = TrainCheckpointer(sys.argv[1])
ckpt.save(state, {"n": 1}); ckpt.wait()
ckpt.save(state.replace(step=state.step + 1), {"n": 2})   # async: returns before the commit
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_save_killed_before_commit_leaves_previous_restorable(tmp_path):
  d = str(tmp_path / "ckpt")
  r = subprocess.run([sys.executable, "-c", KILL_DURING_SAVE, d], cwd=ROOT, timeout=300,
                     env=dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu"),
                     capture_output=True, text=True)
  assert r.returncode == -9, r.stderr[-2000:]
  ckpt = TrainCheckpointer(d)
  assert ckpt.latest_step() == 0
  cfg = configs.get("tiny", video_dim=512, video_ffn_dim=2048, num_heads=16)
  target = nnx.eval_shape(lambda: train.create_train_state(
      WorldActionModel(cfg, rngs=nnx.Rngs(1)), configs.OptimConfig()))
  state, meta = ckpt.restore(target)
  assert meta["n"] == 1 and int(state.step) == 0
