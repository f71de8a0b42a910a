"""Strict filling of model parameters from a `key -> array` source: one routine for every
importer (Wan DiT, VAE, UMT5, the PyTorch reference).

A mapping entry says where a source tensor goes: (our parameter path, layer index into a
stacked parameter or None, layout transform). Everything is checked before anything is
written — every source key used once, every mapped parameter filled, shapes equal — and one
error lists all problems. Writing goes one parameter at a time, so at most one target
parameter sits on the host beside the model.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping

import numpy as np
import jax.numpy as jnp
from flax import nnx

Entry = tuple[tuple, "int | None", Callable[[np.ndarray], np.ndarray]]


def get_path(tree, path: tuple):
  for p in path:
    tree = tree[p]
  return tree


def fill_params(model, mapping: Mapping[str, Entry], source, what: str,
                ignore: Iterable[str] = ()):
  state = nnx.state(model, nnx.Param)
  keys = set(source.keys()) - set(ignore)
  problems = [f"missing {k}" for k in sorted(set(mapping) - keys)]
  problems += [f"unexpected {k}" for k in sorted(keys - set(mapping))]
  shape_of = getattr(source, "shape", None) or (lambda k: np.shape(source[k]))
  by_path: dict[tuple, list] = {}
  for key, (path, layer, fn) in mapping.items():
    by_path.setdefault(tuple(path), []).append((key, layer, fn))
  for path, entries in by_path.items():
    full = get_path(state, path).get_value().shape
    for key, layer, fn in entries:
      if key in keys:
        got = fn(np.empty(shape_of(key), np.float32)).shape
        want = tuple(full[1:] if layer is not None else full)
        if got != want:
          problems.append(f"shape of {key}: {tuple(shape_of(key))} -> ours {want}")
  if problems:
    raise ValueError(f"{what}: " + "; ".join(problems))
  for path, entries in by_path.items():
    var = get_path(state, path)
    value = np.empty(var.get_value().shape, np.float32)
    for key, layer, fn in entries:
      w = fn(np.asarray(source[key], np.float32))
      if layer is None:
        value[...] = w
      else:
        value[layer] = w
    var.set_value(jnp.asarray(value, var.get_value().dtype))
  nnx.update(model, state)
  return model
