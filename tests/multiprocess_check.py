"""One process of a 2-process CPU run: a few tiny train steps; and their 1-device reference.

    python tests/multiprocess_check.py PROCESS_ID NUM_PROCESSES PORT

Each process holds one CPU device and feeds its half of the batch rows; the mesh spans both
devices (fsdp = 2). Prints the losses as JSON (process 0). `reference_losses` runs the same
steps unsharded, in the caller's process (the test's: no third process to start).
"""

import json
import os
import sys

if __name__ == "__main__":  # before JAX starts
  os.environ["JAX_PLATFORMS"] = "cpu"
  os.environ["XLA_FLAGS"] = "--xla_backend_optimization_level=0"

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from flax import nnx  # noqa: E402

from sharding import distributed, mesh as mesh_lib, partition  # noqa: E402
from wam_jax import configs, train  # noqa: E402
from wam_jax.batch import example_batch  # noqa: E402
from wam_jax.model import WorldActionModel  # noqa: E402

STEPS = 3
LOSS = configs.LossConfig(fourd_weight=0.1)


def setup():
  cfg = configs.get("tiny")
  state = train.create_train_state(WorldActionModel(cfg, rngs=nnx.Rngs(0)),
                                   configs.OptimConfig(learning_rate=1e-3, total_steps=10))
  return state, example_batch(cfg, 4, seed=0)


def run(step, state, batch) -> list[float]:
  losses = []
  for i in range(STEPS):
    state, m = step(state, batch, jax.random.key(i))
    losses.append(float(jax.device_get(m["loss/total"])))  # blocks: CPU collectives
  return losses


def reference_losses() -> list[float]:
  state, full = setup()
  return run(train.jit_train_step(LOSS), state, jax.tree.map(jnp.asarray, full))


def main(pid: int, nproc: int, port: str):
  distributed.initialize(f"localhost:{port}", nproc, pid)
  assert jax.process_count() == nproc
  state, full = setup()
  rows = len(full["actions"]) // nproc
  local = {k: v[pid * rows:(pid + 1) * rows] for k, v in full.items()}
  step, state_sh, batch_sh = partition.jit_train_step(
      state, jax.tree.map(jnp.asarray, full), mesh_lib.make_mesh(1, -1, 1), loss_cfg=LOSS)
  losses = run(step, partition.shard(state, state_sh), distributed.global_batch(local, batch_sh))
  if pid == 0:
    print(json.dumps({"losses": losses, "devices": jax.device_count()}))


if __name__ == "__main__":
  main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3])
