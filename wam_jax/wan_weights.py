"""Wan2.2-TI2V DiT weights <-> the video expert, from both public namings.

Namings: the official Wan2.2 checkpoint (`blocks.0.self_attn.q.weight`, ...) and diffusers'
`WanTransformer3DModel` (`blocks.0.attn1.to_q.weight`, ...). Loading is strict — every source
tensor used once, every target filled, shapes checked — and streams tensor by tensor into
preallocated host arrays, so a 5B checkpoint never exists twice in memory.
"""

from __future__ import annotations

import functools
import glob
import os
from collections.abc import Iterable, Mapping

import numpy as np
from flax import nnx

from wam_jax import param_io

# Per-block source suffix -> path under blocks.video (official, diffusers).
_BLOCK = [
    ("modulation", "scale_shift_table", ("modulation",), "table"),
    *[(f"self_attn.{o}.{w}", f"attn1.{d}.{w}", ("self_attn", o, t), k)
      for o, d in (("q", "to_q"), ("k", "to_k"), ("v", "to_v"), ("o", "to_out.0"))
      for w, t, k in (("weight", "kernel", "linear"), ("bias", "bias", "vector"))],
    *[(f"cross_attn.{o}.{w}", f"attn2.{d}.{w}", ("cross_attn", o, t), k)
      for o, d in (("q", "to_q"), ("k", "to_k"), ("v", "to_v"), ("o", "to_out.0"))
      for w, t, k in (("weight", "kernel", "linear"), ("bias", "bias", "vector"))],
    *[(f"{a}.norm_{n}.weight", f"{b}.norm_{n}.weight", (a, f"norm_{n}", "scale"), "vector")
      for a, b in (("self_attn", "attn1"), ("cross_attn", "attn2")) for n in ("q", "k")],
    ("norm3.weight", "norm2.weight", ("norm3", "scale"), "vector"),
    ("norm3.bias", "norm2.bias", ("norm3", "bias"), "vector"),
    ("ffn.0.weight", "ffn.net.0.proj.weight", ("ffn", "fc1", "kernel"), "linear"),
    ("ffn.0.bias", "ffn.net.0.proj.bias", ("ffn", "fc1", "bias"), "vector"),
    ("ffn.2.weight", "ffn.net.2.weight", ("ffn", "fc2", "kernel"), "linear"),
    ("ffn.2.bias", "ffn.net.2.bias", ("ffn", "fc2", "bias"), "vector"),
]
_GLOBAL = [
    ("patch_embedding.weight", "patch_embedding.weight", ("patch_embedding", "kernel"), "patch"),
    ("patch_embedding.bias", "patch_embedding.bias", ("patch_embedding", "bias"), "vector"),
    *[(f"{o}.{w}", f"{d}.{w}", p + (t,), k)
      for o, d, p in (
          ("time_embedding.0", "condition_embedder.time_embedder.linear_1", ("time_embedding", "embed", "fc1")),
          ("time_embedding.2", "condition_embedder.time_embedder.linear_2", ("time_embedding", "embed", "fc2")),
          ("time_projection.1", "condition_embedder.time_proj", ("time_embedding", "project")),
          ("text_embedding.0", "condition_embedder.text_embedder.linear_1", ("text_embedding", "fc1")),
          ("text_embedding.2", "condition_embedder.text_embedder.linear_2", ("text_embedding", "fc2")),
          ("head.head", "proj_out", ("head", "head")))
      for w, t, k in (("weight", "kernel", "linear"), ("bias", "bias", "vector"))],
    ("head.modulation", "scale_shift_table", ("head", "modulation"), "table"),
]
NAMINGS = ("official", "diffusers")


def key_map(num_layers: int, naming: str) -> dict[str, tuple[tuple, int | None, str]]:
  """source key -> (our path, layer index or None, transform kind)."""
  col = NAMINGS.index(naming)
  out = {row[col]: (row[2], None, row[3]) for row in _GLOBAL}
  for i in range(num_layers):
    for row in _BLOCK:
      out[f"blocks.{i}.{row[col]}"] = (("blocks", "video") + row[2], i, row[3])
  return out


def detect_naming(keys: Iterable[str]) -> str:
  keys = set(keys)
  if "condition_embedder.time_proj.weight" in keys:
    return "diffusers"
  if "time_projection.1.weight" in keys:
    return "official"
  raise ValueError("not a Wan2.2 DiT state dict: neither 'time_projection.1.weight' (official) "
                   "nor 'condition_embedder.time_proj.weight' (diffusers) is present")


def to_ours(kind: str, w: np.ndarray) -> np.ndarray:
  if kind == "linear":
    return w.T
  if kind == "patch":  # Conv3d [D, C, 1, kh, kw] -> Linear [(kh, kw, C), D]
    return w[:, :, 0].transpose(2, 3, 1, 0).reshape(-1, w.shape[0])
  if kind == "table":  # [1, n, D] -> [n, D]
    return w[0]
  return w


def to_torch_layout(kind: str, w: np.ndarray, channels: int) -> np.ndarray:
  if kind == "linear":
    return w.T
  if kind == "patch":
    p = int(round((w.shape[0] // channels) ** 0.5))
    return w.reshape(p, p, channels, -1).transpose(3, 2, 0, 1)[:, :, None]
  if kind == "table":
    return w[None]
  return w


class SafetensorsDir:
  """Tensor-by-tensor reader over one file or a directory of sharded `.safetensors`."""

  def __init__(self, path: str):
    from safetensors import safe_open
    files = sorted(glob.glob(os.path.join(path, "*.safetensors"))) if os.path.isdir(path) else [path]
    if not files:
      raise FileNotFoundError(f"no .safetensors files in {path}")
    self._handles = [safe_open(f, framework="flax") for f in files]
    self._where = {}
    for h, f in zip(self._handles, files):
      for k in h.keys():
        name = k.removeprefix("model.diffusion_model.")
        if name in self._where:
          raise ValueError(f"tensor {name!r} appears in two shards ({f})")
        self._where[name] = (h, k)

  def keys(self):
    return self._where.keys()

  def __getitem__(self, key: str) -> np.ndarray:
    h, k = self._where[key]
    return np.asarray(h.get_tensor(k).astype(np.float32))

  def shape(self, key: str) -> tuple[int, ...]:
    h, k = self._where[key]
    return tuple(h.get_slice(k).get_shape())


def load_video_expert(model, source: Mapping[str, np.ndarray], naming: str | None = None):
  """Fill the video expert of `model` (in place) from a Wan2.2 state dict; returns model.

  `source` maps keys to arrays (a dict, or `SafetensorsDir`); strict (see `param_io`).
  """
  naming = naming or detect_naming(source.keys())
  mapping = {k: (path, layer, functools.partial(to_ours, kind))
             for k, (path, layer, kind) in key_map(model.config.num_layers, naming).items()}
  return param_io.fill_params(model, mapping, source,
                              f"Wan2.2 ({naming}) -> wam_jax video expert")


def export_video_expert(model, naming: str = "diffusers") -> dict[str, np.ndarray]:
  """The video expert as a PyTorch-layout state dict in either naming (float32 numpy).

  Arrays whose layout and dtype need no change are read-only views of the model's buffers
  (no second copy of the weights): copy them before `torch.from_numpy`.
  """
  cfg = model.config
  state = nnx.state(model, nnx.Param)
  out = {}
  for key, (path, layer, kind) in key_map(cfg.num_layers, naming).items():
    w = np.asarray(param_io.get_path(state, path).get_value(), np.float32)
    out[key] = np.ascontiguousarray(to_torch_layout(kind, w if layer is None else w[layer],
                                                    cfg.latent_channels))
  return out
