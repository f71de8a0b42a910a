"""The restorable training unit on orbax: state arrays + JSON metadata, async, kept by policy.

One checkpoint holds the train state's arrays (step, parameters, optimizer state), and JSON
for everything that is not an array: the base RNG seed (the step's RNG is
`fold_in(seed, step)`, so the seed is enough), the data iterator state, normalisation
statistics and the resolved config. Arrays are saved as a flat leaf list and restored into
the caller's target state, so a checkpoint restores onto any mesh: the target's shardings
decide the placement.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import orbax.checkpoint as ocp

from wam_jax import train


class TrainCheckpointer:
  def __init__(self, directory: str, max_to_keep: int = 3, async_save: bool = True):
    self.directory = os.path.abspath(directory)
    self._mngr = ocp.CheckpointManager(
        self.directory, item_names=("state", "meta"),
        options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep,
                                             enable_async_checkpointing=async_save))

  def save(self, state: train.TrainState, meta: dict[str, Any]) -> int:
    step = int(jax.device_get(state.step))
    self._mngr.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(jax.tree.leaves(state)),
        meta=ocp.args.JsonSave(meta)))
    return step

  def wait(self) -> None:
    self._mngr.wait_until_finished()

  def latest_step(self) -> int | None:
    return self._mngr.latest_step()

  def all_steps(self) -> list[int]:
    return list(self._mngr.all_steps())

  def restore(self, target: train.TrainState, step: int | None = None,
              shardings: train.TrainState | None = None) -> tuple[train.TrainState, dict]:
    """`target` gives structure, shapes and dtypes (an abstract state works); `shardings`
    (a state-shaped tree of NamedSharding) the placement, e.g. on a different mesh."""
    step = self.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no committed checkpoint in {self.directory}")
    leaves, treedef = jax.tree.flatten(target)
    shard_leaves = jax.tree.leaves(shardings) if shardings is not None else [None] * len(leaves)
    abstract = [jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s)
                for x, s in zip(leaves, shard_leaves)]
    out = self._mngr.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()))
    return jax.tree.unflatten(treedef, list(out["state"])), dict(out["meta"])

  def read_meta(self, step: int | None = None) -> dict:
    """The JSON metadata alone (config, statistics, data state): what a target state needs."""
    step = self.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no committed checkpoint in {self.directory}")
    out = self._mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
    return dict(out["meta"])

  def close(self) -> None:
    self._mngr.wait_until_finished()
    self._mngr.close()
