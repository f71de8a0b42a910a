"""Do the fast attention paths change results? Full-width forward under each kernel choice.

    python -m experiments.check_kernels --layers 2

Builds `wam-5b` at full width with `--layers` blocks, runs the training forward once per
(kernel, impl) choice on the same random batch and reports each output's relative error
against the reference (`dense` mask, XLA, fp32 compute). The bar is bf16 tolerance: the
same bf16 path with XLA attention differs from fp32 by about as much.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from flax import nnx

from experiments import benchlog
from wam_jax import configs, losses
from wam_jax.batch import example_batch, observation
from wam_jax.model import WorldActionModel


@dataclasses.dataclass(frozen=True)
class Args:
  layers: int = 2
  batch: int = 2
  preset: str = "wam-5b"
  out: str | None = None
  choices: tuple[str, ...] = ("dense:xla:bfloat16", "groups:xla:bfloat16",
                              "groups:cudnn:bfloat16", "dense:cudnn:bfloat16")


def rel(a, b) -> float:
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def fill_zeros(state):
  """Zero-initialised heads would make every output 0 and every comparison vacuous."""
  leaves, treedef = jax.tree.flatten(state)
  keys = jax.random.split(jax.random.key(7), len(leaves))
  leaves = [jnp.where(jnp.all(x == 0), 0.02 * jax.random.normal(k, x.shape, x.dtype), x)
            for x, k in zip(leaves, keys)]
  return jax.tree.unflatten(treedef, leaves)


def forward(cfg: configs.ModelConfig, state, batch, noisy):
  graphdef, _ = nnx.split(nnx.eval_shape(lambda: WorldActionModel(cfg, rngs=nnx.Rngs(0))))

  @jax.jit
  def run(state, batch, n):
    model = nnx.merge(graphdef, state)
    out = model(observation(batch), n["future"], n["future_sigma"], n["actions"],
                n["action_sigma"])
    return {"video": out.video_velocity, "action": out.action_velocity, "delta": out.delta,
            "descriptor": out.descriptor}

  return jax.device_get(run(state, batch, noisy))


def main(a: Args) -> list[dict]:
  base = configs.with_layers(configs.get(a.preset, remat="none"), a.layers)
  _, state = nnx.split(nnx.jit(lambda: WorldActionModel(base, rngs=nnx.Rngs(0)))())
  state = fill_zeros(state)
  batch = jax.tree.map(jnp.asarray, example_batch(base, a.batch, seed=0))
  noisy = losses.noise_batch(batch, jax.random.key(1), configs.LossConfig())
  ref = forward(dataclasses.replace(base, attention_kernel="dense", attention_impl="xla",
                                    dtype="float32"), state, batch, noisy)
  results = []
  for choice in a.choices:
    kernel, impl, dtype = choice.split(":")
    cfg = dataclasses.replace(base, attention_kernel=kernel, attention_impl=impl, dtype=dtype)
    out = forward(cfg, state, batch, noisy)
    res = {"check": "kernels", "layers": a.layers, "kernel": kernel, "impl": impl,
           "dtype": dtype, **{f"rel_{k}": round(rel(out[k], ref[k]), 5) for k in ref}}
    results.append(benchlog.emit(res, a.out))
  return results


if __name__ == "__main__":
  main(tyro.cli(Args))
