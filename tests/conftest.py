"""Test-wide settings: fast XLA CPU compiles, shared tiny fp32 model and batch."""

import os

# LLVM optimisation barely matters for test-size programs but halves compile time on 2 cores.
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0")

import jax
import jax.numpy as jnp
import pytest
from flax import nnx

from wam_jax import configs
from wam_jax.batch import example_batch
from wam_jax.model import WorldActionModel


def randomize_heads(model: WorldActionModel, seed: int = 1) -> WorldActionModel:
  """Wan zero-initialises its output heads; tests need non-trivial outputs to compare."""
  rng = jax.random.key(seed)
  for i, head in enumerate((model.head, model.delta_head, model.action_head)):
    k = head.head.kernel
    k[...] = 0.3 * jax.random.normal(jax.random.fold_in(rng, i), k[...].shape)
  return model


@pytest.fixture(scope="session")
def tiny_cfg():
  return configs.get("tiny")


@pytest.fixture(scope="session")
def tiny_model(tiny_cfg):
  return randomize_heads(WorldActionModel(tiny_cfg, rngs=nnx.Rngs(0)))


@pytest.fixture(scope="session")
def tiny_batch(tiny_cfg):
  return jax.tree.map(jnp.asarray, example_batch(tiny_cfg, 4, seed=0))


def rel_err(a, b) -> float:
  a, b = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
  return float(jnp.max(jnp.abs(a - b)) / (jnp.max(jnp.abs(b)) + 1e-12))


@pytest.fixture(scope="session")
def embedded_root(tmp_path_factory):
  """The README main job's embedded dataset (Meta-World demos + generated), built once."""
  from experiments import embedded
  cfg = configs.get("tiny")
  root = tmp_path_factory.mktemp("embedded")
  embedded.build(root, cfg.canvas_height, cfg.canvas_width, cfg.latent_channels, cfg.vae_stride,
                 progress=False)
  return str(root)
