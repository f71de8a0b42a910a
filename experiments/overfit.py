"""Overfit the tiny model on one fixed batch, then sample its chunk with the cached action loop.

    python -m experiments.overfit            # ~1.5 min on 2 CPU cores
    python -m experiments.overfit --out r.json --steps 1000   # the result as JSON too

Prints every loss term as it falls (total >= 10x lower by the end) and the RMSE of the
action loop's chunk against the batch's chunk. It exercises the whole model path: the
directed MoT train step, Causal Imprint, 4D student, prefill + Euler action loop.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import jax
import jax.numpy as jnp
import tyro
from flax import nnx

from wam_jax import configs, inference, train
from wam_jax.batch import example_batch, observation
from wam_jax.model import WorldActionModel


@dataclasses.dataclass(frozen=True)
class Args:
  steps: int = 500
  learning_rate: float = 1e-2
  batch_size: int = 4
  seed: int = 0
  flow_steps: int = 10
  log_every: int = 50
  out: str = ""               # a JSON file for the result (sweeps, the test); "": none


def main(args: Args) -> dict[str, float]:
  cfg = configs.get("tiny")
  batch = jax.tree.map(jnp.asarray, example_batch(cfg, args.batch_size, seed=args.seed))
  batch["source"] = jnp.zeros(args.batch_size, jnp.int32)  # robot: full action weight
  model = WorldActionModel(cfg, rngs=nnx.Rngs(args.seed))
  state = train.create_train_state(model, configs.OptimConfig(
      learning_rate=args.learning_rate, total_steps=args.steps, weight_decay=0.0))
  step = train.jit_train_step(configs.LossConfig(fourd_weight=0.1))
  history, t0 = [], time.time()
  for i in range(args.steps):
    state, metrics = step(state, batch, jax.random.key(i))
    history.append({k: float(v) for k, v in metrics.items()})
    if i % args.log_every == 0 or i == args.steps - 1:
      terms = "  ".join(f"{k.split('/')[1]} {v:.4f}" for k, v in history[-1].items()
                        if k.startswith("loss/"))
      print(f"step {i:4d}  {terms}  ({time.time() - t0:.0f}s)", flush=True)
  first = np.mean([h["loss/total"] for h in history[:20]])
  last = np.mean([h["loss/total"] for h in history[-20:]])

  model = state.model()
  cache = inference.prefill(model, observation(batch))
  pred = inference.sample_actions(model, cache, jax.random.key(10_000), args.flow_steps)
  mask = batch["action_mask"]
  rmse = float(jnp.sqrt(jnp.sum(jnp.square(pred - batch["actions"]) * mask) / jnp.sum(mask)))
  rms = float(jnp.sqrt(jnp.sum(jnp.square(batch["actions"]) * mask) / jnp.sum(mask)))
  print(f"total loss {first:.3f} -> {last:.4f} ({first / last:.1f}x lower)")
  print(f"action loop ({args.flow_steps} Euler steps): RMSE {rmse:.4f} against chunk RMS {rms:.3f}")
  result = {"loss_first": float(first), "loss_last": float(last), "rmse": rmse, "rms": rms}
  if args.out:
    Path(args.out).write_text(json.dumps(result, indent=1))
  return result


if __name__ == "__main__":
  main(tyro.cli(Args))
