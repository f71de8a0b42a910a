"""Host cost per kernel of a program, split into what XLA pays per *static* thunk and per
*executed* kernel: the probe for the 3-5 ms stall at the start of every serving program.

    python -m experiments.bench_thunks                 # ~30 s on a GPU; CPU runs it too
    XLA_FLAGS=--xla_gpu_enable_command_buffer= python -m experiments.bench_thunks

Why (session 8 traces, H100): every serving program idles the GPU 3-5 ms right after its
first kernels, on every call, also op by op under the profiler. `GpuExecutable` walks all
thunks twice per execution before running them (`Thunks::Prepare`, `Thunks::Initialize`),
so a cost per static thunk would grow with the ~2,000 thunks of `plan` (30 unrolled layers
in the prefill and in the Euler step) but not with the 10 Euler iterations. Each program is
a chain of tiny dependent kernels (a reduction per link, so XLA cannot fuse the links),
timed as `straight` (n links, all static thunks) and as `looped` (n / trips links in a loop
of `trips`: about as many kernels run, a tenth of the thunks). The slope of straight minus
looped over the static thunks is the host cost per thunk; `fresh` feeds alternating input
buffers, as a control loop does (graphs that read the input must be updated).
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from experiments import benchlog, kernel_count


@dataclasses.dataclass(frozen=True)
class Args:
  links: tuple[int, ...] = (100, 400)  # chain links run per call (a few kernels each)
  trips: int = 10  # loop trips of the `looped` programs
  calls: int = 30
  out: str | None = None


def chain(x: jax.Array, n: int) -> jax.Array:
  """n dependent kernels: each link reduces the previous one's output, and XLA fuses no
  two reductions in sequence into one kernel."""
  for _ in range(n):
    x = x * 0.999 + 1e-3 * jnp.mean(x)
  return x


def programs(n: int, trips: int):
  straight = jax.jit(lambda x: chain(x, n))
  looped = jax.jit(lambda x: jax.lax.fori_loop(0, trips, lambda _, y: chain(y, n // trips), x))
  return straight, looped


def kernels_in(compiled) -> int:
  """Static kernel thunks: the launches of the entry computation and of each loop body,
  counted once (both programs run about the same number of kernels per call)."""
  comps = kernel_count.computations(compiled.as_text())
  return sum(sum(kernel_count.launches(comps[name]).values())
             for name in ("ENTRY", *kernel_count.loop_bodies(comps)))


def median_ms(fn, inputs: list[jax.Array], calls: int) -> float:
  jax.block_until_ready(fn(inputs[0]))
  times = []
  for i in range(calls):
    x = inputs[i % len(inputs)]
    t0 = time.perf_counter(); jax.block_until_ready(fn(x)); times.append(time.perf_counter() - t0)
  return 1e3 * float(np.median(times))


def main(a: Args) -> list[dict]:
  same = [jnp.ones((8, 128), jnp.float32)]
  fresh = [jnp.full((8, 128), 1.0 + i, jnp.float32) for i in range(2)]  # addresses alternate
  rows = []
  for n in a.links:
    compiled = {name: fn.lower(same[0]).compile()
                for name, fn in zip(("straight", "looped"), programs(n, a.trips))}
    row = {"bench": "thunks", "links": n, "trips": a.trips,
           **{f"thunks_{name}": kernels_in(c) for name, c in compiled.items()}}
    for name, fn in compiled.items():
      row[f"{name}_ms"] = round(median_ms(fn, same, a.calls), 3)
      row[f"{name}_fresh_ms"] = round(median_ms(fn, fresh, a.calls), 3)
    rows.append(row)
  if len(rows) > 1:  # per-thunk host cost: the straight-minus-looped slope over n
    dn = rows[-1]["thunks_straight"] - rows[-1]["thunks_looped"] - (
        rows[0]["thunks_straight"] - rows[0]["thunks_looped"])
    for key in ("", "_fresh"):
      d = lambda r: r[f"straight{key}_ms"] - r[f"looped{key}_ms"]
      slope = 1e3 * (d(rows[-1]) - d(rows[0])) / max(dn, 1)
      rows[-1][f"us_per_static_thunk{key}"] = round(slope, 3)
  return [benchlog.emit(r, a.out) for r in rows]


if __name__ == "__main__":
  main(tyro.cli(Args))
