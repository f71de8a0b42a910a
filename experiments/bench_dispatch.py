"""Host cost of one inference call, apart from the device work: what a control loop pays per
chunk in Python and dispatch. Runs the `tiny` widths at the full model's 30 layers (the same
weight buffers as `wam-5b` in the serving layout: 1,299, each row records the count), where
device work is small.

    python -m experiments.bench_dispatch            # CPU is enough

Rows: a jitted no-op over the weights passed as an nnx.State vs as a flat list (the pytree
flatten alone: jit hands the executable only the one buffer it reads), the same no-op handed
all the buffers and 100 of them (the runtime's cost a buffer), the compiled no-op called
directly and through the runtime's executable alone (jax's share of that cost); then the
two-call path (prefill, then loop) vs `Planner.plan` (one call) over the leaves as they are,
`plan` from each packing of `Planner(pack_weights=...)` ("vectors", the default; "layers";
"small": at these widths every weight is small; "stack"), and the `inference.prefill` +
`sample_actions` wrappers, which split the model on every call.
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
from wam_jax import configs, direct_call, inference, serving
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


def direct_ms(jitted, args: list, calls: int) -> dict:
  """The no-op called as `Planner.plan` calls its program (`direct_call`: the runtime
  executable alone, past jax's per-argument checks; `noop_all_buffers_direct_ms`): against
  `noop_all_buffers_aot_ms` it splits the host cost a buffer between jax and the runtime
  (H100, session 43: 0.78 against 1.43 ms for 1,299 buffers). Where this jax has no direct
  path, the row says why instead."""
  call = direct_call.DirectCall(jitted)
  ms = median_ms(lambda: call(args), calls)
  if call.why_not is not None:
    return {"noop_all_buffers_direct_error": call.why_not}
  return {"noop_all_buffers_direct_ms": ms}


def main(a: Args) -> list[dict]:
  """Two rows: the no-ops (one small compile each: they come back even where the device call
  ends before the plans have compiled), then the plans."""
  cfg = dataclasses.replace(configs.get("tiny"), num_layers=a.layers)
  served = serving.prepare(WorldActionModel(cfg, rngs=nnx.Rngs(0)))
  obs = jax.tree.map(jnp.asarray, observation(example_batch(cfg, 1, seed=0)))
  plain = inference.Planner(served, a.steps, pack_weights="none")
  state = nnx.split(served)[1]
  first = jax.jit(lambda w: jax.tree.leaves(w)[0].sum())
  # jit prunes unused arguments, so `first` hands the executable one buffer; kept, all of
  # them: the difference is what the runtime spends a buffer per call (the plan passes all).
  kept = jax.jit(lambda w: jax.tree.leaves(w)[0].sum(), keep_unused=True)
  kept_c = kept.lower(plain.leaves).compile()
  noop = benchlog.emit({
      "bench": "dispatch_noop", "layers": a.layers, "weight_buffers": len(plain.leaves),
      "noop_state_ms": median_ms(lambda: first(state), a.calls),
      "noop_list_ms": median_ms(lambda: first(plain.leaves), a.calls),
      "noop_all_buffers_ms": median_ms(lambda: kept(plain.leaves), a.calls),
      "noop_100_buffers_ms": median_ms(lambda: kept(plain.leaves[:100]), a.calls),
      "noop_all_buffers_aot_ms": median_ms(lambda: kept_c(plain.leaves), a.calls),
      **direct_ms(kept, plain.leaves, a.calls)}, a.out)
  ins = plain.instruction(obs["t5_embedding"])
  key = jax.random.key(0)
  row = {"bench": "dispatch_plan", "layers": a.layers, "weight_buffers": len(plain.leaves),
         "two_calls_ms": median_ms(lambda: plain.sample(plain.prefill(obs, ins), key), a.calls),
         "plan_ms": median_ms(lambda: plain.plan(obs, key, ins), a.calls)}
  for packing in ("vectors", "layers", "small", "stack"):
    planner = inference.Planner(served, a.steps, pack_weights=packing)
    row[f"{packing}_buffers"] = len(planner.leaves)
    row[f"plan_{packing}_ms"] = median_ms(lambda: planner.plan(obs, key, ins), a.calls)
  row["wrappers_ms"] = median_ms(lambda: inference.sample_actions(
      served, inference.prefill(served, obs, ins), key, a.steps), max(a.calls // 5, 3))
  return [noop, benchlog.emit(row, a.out)]


if __name__ == "__main__":
  main(tyro.cli(Args))
