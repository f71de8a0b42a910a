"""Run in its own process (fake CPU devices must be set before JAX starts): single-device vs
sharded train steps on fsdp x tensor and data x fsdp meshes. Prints one JSON line."""

import os
import sys

os.environ["XLA_FLAGS"] = (f"--xla_force_host_platform_device_count={sys.argv[1]} "
                           "--xla_backend_optimization_level=0")
os.environ["JAX_PLATFORMS"] = "cpu"

import json  # noqa: E402

import numpy as np  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from flax import nnx  # noqa: E402

from sharding import mesh as mesh_lib, partition  # noqa: E402
from wam_jax import configs, train  # noqa: E402
from wam_jax.batch import example_batch  # noqa: E402
from wam_jax.model import WorldActionModel  # noqa: E402

STEPS = 2
cfg = configs.get("tiny")
loss_cfg = configs.LossConfig(fourd_weight=0.1)
optim = configs.OptimConfig(learning_rate=1e-3, total_steps=10)
batch = jax.tree.map(jnp.asarray, example_batch(cfg, 4, seed=0))


def fresh():
  return train.create_train_state(WorldActionModel(cfg, rngs=nnx.Rngs(0)), optim)


def run(step, state, b):
  losses = []
  for i in range(STEPS):
    state, m = step(state, b, jax.random.key(i))
    losses.append(float(jax.block_until_ready(m["loss/total"])))  # block: CPU collectives
  return state, losses


# Committed to device 0, as a restore places arrays: the one-device restore below then hits
# this executable instead of compiling its own.
one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
ref_step = train.jit_train_step(loss_cfg)
ref_state, ref_losses = run(ref_step, jax.device_put(fresh(), one), jax.device_put(batch, one))
ref_params = [np.asarray(x) for x in jax.tree.leaves(ref_state.params)]
out = {"single": ref_losses}
for shape in ((1, 2, 2), (2, 2, 1)):
  mesh = mesh_lib.make_mesh(*shape)
  state = fresh()
  step, state_sh, batch_sh = partition.jit_train_step(state, batch, mesh, loss_cfg=loss_cfg)
  state, losses = run(step, partition.shard(state, state_sh), partition.shard(batch, batch_sh))
  got = [np.asarray(x) for x in jax.tree.leaves(state.params)]
  # Absolute error: parameters with no true gradient (key biases: softmax ignores them) move
  # by Adam-normalised rounding noise, so a relative error there means nothing.
  err = max(float(np.max(np.abs(a - b))) for a, b in zip(got, ref_params))
  kernel = state.params["blocks"]["video"]["ffn"]["fc1"]["kernel"].get_value()
  out[str(shape)] = {"losses": losses, "param_max_abs_err": err, "fc1_spec": str(kernel.sharding.spec),
                     "fc1_shard": list(kernel.addressable_shards[0].data.shape),
                     "fc1_shape": list(kernel.shape)}

# Restore the last (data x fsdp) state onto other meshes: bit-identical arrays, new layouts,
# and the next step's loss equal to continuing on the original mesh. One device is the
# workstation case: placed there without a mesh, it trains with the plain step.
import tempfile  # noqa: E402

from checkpoints.manager import TrainCheckpointer  # noqa: E402

ckpt = TrainCheckpointer(tempfile.mkdtemp(), async_save=False)
ckpt.save(state, {"seed": 0})
ckpt.wait()
saved = [np.asarray(x) for x in jax.tree.leaves(state)]
_, cont = step(state, partition.shard(batch, batch_sh), jax.random.key(STEPS))
out["restore"] = {"continue_loss": float(cont["loss/total"])}
for shape in ((1, 4, 1), (1, 1, 1)):
  target = fresh()
  if shape == (1, 1, 1):
    step2 = ref_step
    sh2, bsh2 = (jax.tree.map(lambda _: one, t) for t in (target, batch))
  else:
    step2, sh2, bsh2 = partition.jit_train_step(target, batch, mesh_lib.make_mesh(*shape),
                                                loss_cfg=loss_cfg)
  restored, _ = ckpt.restore(target, shardings=sh2)
  exact = all(np.array_equal(np.asarray(a), b) for a, b in zip(jax.tree.leaves(restored), saved))
  kernel = restored.params["blocks"]["video"]["ffn"]["fc1"]["kernel"].get_value()
  fc1_shard = list(kernel.addressable_shards[0].data.shape)
  _, m = step2(restored, partition.shard(batch, bsh2), jax.random.key(STEPS))  # donates
  out["restore"][str(shape)] = {"exact": exact, "loss": float(m["loss/total"]),
                                "fc1_shard": fc1_shard}
print(json.dumps(out))
