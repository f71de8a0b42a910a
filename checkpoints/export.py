"""JAX parameters <-> the PyTorch reference's state dict; export directories.

An export directory holds `model.safetensors` (the PyTorch reference's state dict, fp32),
`config.json` (the ModelConfig fields) and, when given, `normalization.json` (the
per-embodiment statistics that travel with a checkpoint). `load_torch(dir)` rebuilds the
reference model and loads it strictly; `video_expert.safetensors` (diffusers naming) loads
into `WanTransformer3DModel`.
"""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
from flax import nnx

from wam_jax import configs, param_io, serving, wan_weights
from wam_jax.configs import ModelConfig


def _torch_name(path: tuple) -> tuple[str, bool]:
  """Our param path -> (torch key, transpose?)."""
  names = [str(p) for p in path]
  leaf = names[-1]
  if leaf == "kernel":
    names[-1] = "weight"
  elif leaf == "scale":  # RMSNorm / affine LayerNorm scale
    names[-1] = "weight"
  return ".".join(names), leaf == "kernel"


def _torch_entries(model):
  """(torch key, transpose?, variable, layer or None) for every parameter of `model`."""
  serving.refuse(model, "exported")
  for path, var in nnx.to_flat_state(nnx.state(model, nnx.Param)):
    if path[0] == "blocks":
      for i in range(var.get_value().shape[0]):
        yield (*_torch_name(("blocks", i) + tuple(path[1:])), var, i)
    else:
      yield (*_torch_name(path), var, None)


def torch_shapes(model) -> dict[str, tuple[int, ...]]:
  """Shapes of the PyTorch state dict; works on an `nnx.eval_shape` model (no allocation)."""
  out = {}
  for key, t, var, layer in _torch_entries(model):
    shape = tuple(var.get_value().shape[1:] if layer is not None else var.get_value().shape)
    out[key] = shape[::-1] if t else shape
  return out


def torch_state_dict(model) -> dict[str, np.ndarray]:
  """The PyTorch reference's state dict for `model` (stacked blocks split per layer).

  As in `wan_weights.export_video_expert`, untransposed float32 arrays are read-only views
  of the model's buffers: copy them before `torch.from_numpy`.
  """
  out = {}
  for key, t, var, layer in _torch_entries(model):
    w = np.asarray(var.get_value(), np.float32)
    w = w if layer is None else w[layer]
    out[key] = np.ascontiguousarray(w.T if t else w)
  return out


def load_torch_state_dict(model, source) -> None:
  """Strict inverse of `torch_state_dict`: fills `model` in place."""
  mapping = {}
  for path, var in nnx.to_flat_state(nnx.state(model, nnx.Param)):
    layers = range(var.get_value().shape[0]) if path[0] == "blocks" else [None]
    for i in layers:
      key, t = _torch_name(tuple(path) if i is None else ("blocks", i) + tuple(path[1:]))
      mapping[key] = (tuple(path), i, np.transpose if t else (lambda w: w))
  param_io.fill_params(model, mapping, source, "PyTorch state dict -> wam_jax")


def export(model, out_dir: str, normalization: dict | None = None) -> str:
  from safetensors.numpy import save_file
  os.makedirs(out_dir, exist_ok=True)
  save_file(torch_state_dict(model), os.path.join(out_dir, "model.safetensors"))
  save_file(wan_weights.export_video_expert(model, "diffusers"),
            os.path.join(out_dir, "video_expert.safetensors"))
  with open(os.path.join(out_dir, "config.json"), "w") as f:
    json.dump(dataclasses.asdict(model.config), f, indent=1)
  if normalization is not None:
    with open(os.path.join(out_dir, "normalization.json"), "w") as f:
      json.dump(normalization, f, indent=1)
  return out_dir


def load_config(out_dir: str) -> ModelConfig:
  with open(os.path.join(out_dir, "config.json")) as f:
    fields = json.load(f)
  known = {f.name for f in dataclasses.fields(ModelConfig)}
  return ModelConfig(**configs.json_tuples({k: v for k, v in fields.items() if k in known}))


def load_torch(out_dir: str):
  """The PyTorch reference model of an export, loaded strictly (eval mode)."""
  import torch
  from safetensors.torch import load_file
  from checkpoints.torch_model import WorldActionModel as TorchWAM
  with open(os.path.join(out_dir, "config.json")) as f:
    config = json.load(f)
  model = TorchWAM(config)
  model.load_state_dict(load_file(os.path.join(out_dir, "model.safetensors")), strict=True)
  return model.eval().to(torch.float32)
