"""Parameters-only orbax checkpoints: the initial state an imported Wan2.2 gives training.

The full training state (optimizer, step, RNG, data iterator, statistics) lives in the
training driver's CheckpointManager; this is the unit that an import produces and an export
consumes, and that the driver initialises from.
"""

from __future__ import annotations

import os

import jax
import orbax.checkpoint as ocp
from flax import nnx

from wam_jax import serving
from wam_jax.configs import ModelConfig
from wam_jax.model import WorldActionModel


def save_params(model: WorldActionModel, path: str) -> str:
  serving.refuse(model, "checkpointed")
  path = os.path.abspath(path)
  with ocp.StandardCheckpointer() as ckpt:
    ckpt.save(path, nnx.to_pure_dict(nnx.state(model, nnx.Param)))
  return path


def restore_model(cfg: ModelConfig, path: str) -> WorldActionModel:
  """A model of `cfg` with parameters restored from `path` (shapes checked by orbax)."""
  abstract = nnx.eval_shape(lambda: WorldActionModel(cfg, rngs=nnx.Rngs(0)))
  graphdef, state = nnx.split(abstract, nnx.Param)
  target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), nnx.to_pure_dict(state))
  with ocp.StandardCheckpointer() as ckpt:
    values = ckpt.restore(os.path.abspath(path), target)
  nnx.replace_by_pure_dict(state, values)
  return nnx.merge(graphdef, state)
