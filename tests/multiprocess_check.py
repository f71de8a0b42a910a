"""One process of a 2-process CPU run (or the 1-process reference): a few tiny train steps.

    python tests/multiprocess_check.py PROCESS_ID NUM_PROCESSES PORT

Each process holds one CPU device and feeds its half of the batch rows; the mesh spans both
devices (fsdp = 2). Prints the losses as JSON (process 0).
"""

import json
import os
import sys

os.environ["JAX_PLATFORMS"] = "cpu"
os.environ["XLA_FLAGS"] = "--xla_backend_optimization_level=0"

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from flax import nnx  # noqa: E402

from sharding import distributed, mesh as mesh_lib, partition  # noqa: E402
from wam_jax import configs, train  # noqa: E402
from wam_jax.batch import example_batch  # noqa: E402
from wam_jax.model import WorldActionModel  # noqa: E402

pid, nproc, port = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
distributed.initialize(f"localhost:{port}", nproc, pid)
assert jax.process_count() == nproc

cfg = configs.get("tiny")
loss_cfg = configs.LossConfig(fourd_weight=0.1)
full = example_batch(cfg, 4, seed=0)
rows = 4 // nproc
local = {k: v[pid * rows:(pid + 1) * rows] for k, v in full.items()}
state = train.create_train_state(WorldActionModel(cfg, rngs=nnx.Rngs(0)),
                                 configs.OptimConfig(learning_rate=1e-3, total_steps=10))
mesh = mesh_lib.make_mesh(1, -1, 1)
step, state_sh, batch_sh = partition.jit_train_step(
    state, jax.tree.map(jnp.asarray, full), mesh, loss_cfg=loss_cfg)
state = partition.shard(state, state_sh)
batch = distributed.global_batch(local, batch_sh)
losses = []
for i in range(3):
  state, m = step(state, batch, jax.random.key(i))
  losses.append(float(jax.device_get(m["loss/total"])))
if pid == 0:
  print(json.dumps({"losses": losses, "devices": jax.device_count()}))
