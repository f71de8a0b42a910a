"""Logical-axis rules: the model's axis names -> mesh axes, and parameter shardings.

Parameters carry their logical names in the `logical` metadata; the stacked MoT blocks add a
leading `layers` axis that vmap does not name, so it is prepended here from the rank.
"""

from __future__ import annotations

import jax
from flax import nnx

from wam_jax import axes

# DESIGN §8 defaults: batch over (data, fsdp); parameters' embed over fsdp; heads/mlp over tensor.
DEFAULT_RULES: tuple[tuple[str, str | tuple[str, ...] | None], ...] = (
    (axes.BATCH, ("data", "fsdp")),
    (axes.EMBED, "fsdp"),
    (axes.HEADS, "tensor"),
    (axes.MLP, "tensor"),
    (axes.SEQ, None), (axes.HEAD_DIM, None), (axes.CTX, None), (axes.LAYERS, None),
    (axes.VOCAB, None),
)


def logical_names(var: nnx.Variable) -> tuple[str | None, ...]:
  names = tuple(var.get_metadata().get("logical", ()))
  ndim = len(var.get_value().shape)
  if len(names) > ndim:
    raise ValueError(f"parameter of shape {var.get_value().shape} has more logical names than dims: {names}")
  return (axes.LAYERS,) * (ndim - len(names)) + names


def param_specs(state: nnx.State, rules=DEFAULT_RULES, mesh_axes=("data", "fsdp", "tensor")):
  """PartitionSpec per parameter, as a tree like `state` with each Variable replaced."""
  rules = dict(rules)
  return jax.tree.map(lambda v: axes.to_spec(logical_names(v), rules, mesh_axes), state,
                      is_leaf=lambda x: isinstance(x, nnx.Variable))


def with_overrides(overrides, base=DEFAULT_RULES):
  """Rules from config strings "logical=mesh[+mesh]" ("none" replicates), over `base`.

  `("embed=fsdp", "mlp=none", "batch=data+fsdp")` -> the rules tuple `partition` takes.
  """
  rules = dict(base)
  for item in overrides:
    name, sep, target = item.partition("=")
    if not sep or name not in rules:
      raise ValueError(f"sharding rule {item!r}: expected logical=mesh_axis with logical in "
                       f"{sorted(rules)}")
    parts = tuple(t for t in target.split("+") if t)
    bad = [p for p in parts if p not in ("data", "fsdp", "tensor", "none")]
    if bad or ("none" in parts and len(parts) > 1):
      raise ValueError(f"sharding rule {item!r}: mesh axes must be data, fsdp, tensor or none")
    rules[name] = None if parts in ((), ("none",)) else parts[0] if len(parts) == 1 else parts
  return tuple(rules.items())
