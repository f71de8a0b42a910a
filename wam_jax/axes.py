"""Logical axis names and activation sharding constraints.

Model code names axes only (`batch`, `seq`, `embed`, ...). Which mesh axes they map to is
the experiment's business: `sharding/` installs a mesh and rules with `axis_rules(...)`;
without them `constrain` is the identity, so the model runs unchanged on one device.
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Sequence

import jax
from jax.sharding import NamedSharding, PartitionSpec

BATCH = "batch"
SEQ = "seq"
EMBED = "embed"
HEADS = "heads"
HEAD_DIM = "head_dim"
MLP = "mlp"
CTX = "ctx"
LAYERS = "layers"
VOCAB = "vocab"  # small input/output feature dims (patch, canonical action, descriptor)

Rules = Sequence[tuple[str, str | tuple[str, ...] | None]]

_ACTIVE: contextvars.ContextVar[tuple[jax.sharding.Mesh, dict] | None] = (
    contextvars.ContextVar("wam_axis_rules", default=None))


@contextlib.contextmanager
def axis_rules(mesh: jax.sharding.Mesh, rules: Rules):
  """Activate logical->mesh rules for `constrain` while tracing the model."""
  token = _ACTIVE.set((mesh, dict(rules)))
  try:
    yield
  finally:
    _ACTIVE.reset(token)


def to_spec(names: Sequence[str | None], rules: dict, mesh_axes: Sequence[str]) -> PartitionSpec:
  """Map logical names to a PartitionSpec; each mesh axis is used at most once."""
  used: set[str] = set()
  out = []
  for name in names:
    target = rules.get(name) if name is not None else None
    if target is None:
      out.append(None)
      continue
    targets = (target,) if isinstance(target, str) else tuple(target)
    targets = tuple(t for t in targets if t in mesh_axes and t not in used)
    used.update(targets)
    out.append(targets[0] if len(targets) == 1 else (targets or None))
  return PartitionSpec(*out)


def constrain(x: jax.Array, names: Sequence[str | None]) -> jax.Array:
  """`with_sharding_constraint` by logical names under the active rules; else identity."""
  active = _ACTIVE.get()
  if active is None:
    return x
  mesh, rules = active
  if len(names) != x.ndim:
    raise ValueError(f"constraint names {tuple(names)} do not match rank of shape {x.shape}")
  spec = to_spec(names, rules, mesh.axis_names)
  return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))
