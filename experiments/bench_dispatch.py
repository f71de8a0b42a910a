"""Host cost of one inference call, apart from the device work: what a control loop pays per
chunk in Python and dispatch. Runs the `tiny` widths at the full model's 30 layers (the same
weight buffers as `wam-5b` in the serving layout: 1,299, each row records the count), where
device work is small.

    python -m experiments.bench_dispatch            # CPU is enough

Rows: a jitted no-op over the weights passed as an nnx.State vs as a flat list (the pytree
flatten alone: jit hands the executable only the one buffer it reads), the same no-op handed
all the buffers and 100 of them (the runtime's cost a buffer), the two-call path (prefill,
then loop) vs `Planner.plan` (one call), `plan` with the small weights packed
(`Planner(pack_weights="small")`; at these widths every weight is small) or stacked per
shape (`pack_weights="stack"`, `pack_keep=inference.STACK_KEEP`), and the
`inference.prefill` + `sample_actions` wrappers, which split the model on every call.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from flax import nnx

from experiments import benchlog
from wam_jax import configs, inference, serving
from wam_jax.batch import example_batch, observation
from wam_jax.model import WorldActionModel


@dataclasses.dataclass(frozen=True)
class Args:
  layers: int = 30
  steps: int = 10
  calls: int = 30
  out: str | None = None


def median_ms(fn, calls: int) -> float:
  jax.block_until_ready(fn())
  times = []
  for _ in range(calls):
    t0 = time.perf_counter(); jax.block_until_ready(fn()); times.append(time.perf_counter() - t0)
  return round(1e3 * float(np.median(times)), 3)


def main(a: Args) -> dict:
  cfg = dataclasses.replace(configs.get("tiny"), num_layers=a.layers)
  model = WorldActionModel(cfg, rngs=nnx.Rngs(0))
  served = serving.prepare(model)
  obs = jax.tree.map(jnp.asarray, observation(example_batch(cfg, 1, seed=0)))
  planner = inference.Planner(served, a.steps)
  packed = inference.Planner(served, a.steps, pack_weights="small")
  stacked = inference.Planner(served, a.steps, pack_weights="stack",
                              pack_keep=inference.STACK_KEEP)
  state = nnx.split(served)[1]
  ins = planner.instruction(obs["t5_embedding"])
  key = jax.random.key(0)
  first = jax.jit(lambda w: jax.tree.leaves(w)[0].sum())
  # jit prunes unused arguments, so `first` hands the executable one buffer; kept, all of
  # them: the difference is what the runtime spends a buffer per call (the plan passes all).
  kept = jax.jit(lambda w: jax.tree.leaves(w)[0].sum(), keep_unused=True)
  row = {"bench": "dispatch", "layers": a.layers, "weight_buffers": len(planner.leaves),
         "noop_state_ms": median_ms(lambda: first(state), a.calls),
         "noop_list_ms": median_ms(lambda: first(planner.leaves), a.calls),
         "noop_all_buffers_ms": median_ms(lambda: kept(planner.leaves), a.calls),
         "noop_100_buffers_ms": median_ms(lambda: kept(planner.leaves[:100]), a.calls),
         "two_calls_ms": median_ms(lambda: planner.sample(planner.prefill(obs, ins), key), a.calls),
         "plan_ms": median_ms(lambda: planner.plan(obs, key, ins), a.calls),
         "packed_buffers": len(packed.leaves),
         "plan_packed_ms": median_ms(lambda: packed.plan(obs, key, ins), a.calls),
         "stacked_buffers": len(stacked.leaves),
         "plan_stacked_ms": median_ms(lambda: stacked.plan(obs, key, ins), a.calls),
         "wrappers_ms": median_ms(lambda: inference.sample_actions(
             served, inference.prefill(served, obs, ins), key, a.steps), max(a.calls // 5, 3))}
  return benchlog.emit(row, a.out)


if __name__ == "__main__":
  main(tyro.cli(Args))
