"""The training loop: steps, periodic checkpoints, and a hard stop on a non-finite loss.

Each step is blocked on (its loss is read), which both feeds the NaN check and keeps XLA's
CPU collectives from deadlocking when many multi-device steps would otherwise queue up.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax

from checkpoints.manager import TrainCheckpointer


class NonFiniteLoss(RuntimeError):
  pass


def run(state, step_fn, batch_fn: Callable[[int], dict], stop: int, seed: int,
        ckpt: TrainCheckpointer | None = None, save_every: int = 0,
        meta_fn: Callable[[int], dict] = lambda step: {}, log: Callable | None = None):
  """Train from `state.step` to `stop`; returns (state, per-step metrics).

  On a NaN/Inf loss raises NonFiniteLoss naming the step and the loss terms; the state of
  that step is discarded, so the last saved checkpoint is the last good one.
  """
  base = jax.random.key(seed)
  history = []
  step = int(jax.device_get(state.step))
  while step < stop:
    new_state, metrics = step_fn(state, batch_fn(step), base)
    metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
    if not math.isfinite(metrics["loss/total"]):
      terms = ", ".join(f"{k}={v}" for k, v in metrics.items() if k.startswith("loss/"))
      last = ckpt.latest_step() if ckpt else None
      raise NonFiniteLoss(f"non-finite loss at step {step} ({terms}); training stopped, "
                          f"last good checkpoint: {last}")
    state, step = new_state, step + 1
    history.append(metrics)
    if log:
      log(step, metrics)
    if ckpt and save_every and step % save_every == 0:
      ckpt.save(state, dict(meta_fn(step), seed=seed))
  return state, history
