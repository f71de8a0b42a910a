"""Explicit shardings for the train state and batches, and the sharded train step.

Parameters follow the logical-axis rules; optimizer moments mirror their parameters; scalars
and the step are replicated; a batch is split over its leading axis by the `batch` rule.
The model's activation constraints see the same rules while the step is traced.
"""

from __future__ import annotations


import jax
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from sharding import rules as rules_lib
from wam_jax import axes, train
from wam_jax.configs import LossConfig


def param_shardings(params: nnx.State, mesh: Mesh, rules=rules_lib.DEFAULT_RULES):
  """A tree like `params` (same structure, leaves NamedSharding)."""
  specs = jax.tree.leaves(rules_lib.param_specs(params, rules, mesh.axis_names),
                         is_leaf=lambda x: isinstance(x, PartitionSpec))
  return jax.tree.unflatten(jax.tree.structure(params), [NamedSharding(mesh, s) for s in specs])


def state_shardings(state: train.TrainState, mesh: Mesh, rules=rules_lib.DEFAULT_RULES):
  params = param_shardings(state.params, mesh, rules)
  structure = jax.tree.structure(state.params)
  replicated = NamedSharding(mesh, PartitionSpec())

  def like(tree):
    if jax.tree.structure(tree) == structure:
      return params
    if isinstance(tree, (tuple, list)) and not hasattr(tree, "shape"):
      parts = [like(t) for t in tree]
      return type(tree)(*parts) if hasattr(tree, "_fields") else type(tree)(parts)
    return jax.tree.map(lambda _: replicated, tree)

  return state.replace(step=replicated, params=params, opt_state=like(state.opt_state))


def batch_shardings(batch, mesh: Mesh, rules=rules_lib.DEFAULT_RULES):
  spec = axes.to_spec((axes.BATCH,), dict(rules), mesh.axis_names)
  return jax.tree.map(lambda x: NamedSharding(mesh, PartitionSpec(*spec, *([None] * (x.ndim - 1)))),
                      batch)


def shard(tree, shardings):
  return jax.tree.map(jax.device_put, tree, shardings)


def jit_train_step(state: train.TrainState, batch, mesh: Mesh, rules=rules_lib.DEFAULT_RULES,
                   loss_cfg: LossConfig = LossConfig()):
  """`train_step` with explicit in/out shardings, donation, and activation rules installed."""
  state_sh = state_shardings(state, mesh, rules)
  batch_sh = batch_shardings(batch, mesh, rules)
  replicated = NamedSharding(mesh, PartitionSpec())

  def step(state, batch, rng):
    with axes.axis_rules(mesh, rules):
      return train.train_step(state, batch, rng, loss_cfg)

  jitted = jax.jit(step, in_shardings=(state_sh, batch_sh, replicated),
                   out_shardings=(state_sh, replicated), donate_argnums=(0,))
  return jitted, state_sh, batch_sh
