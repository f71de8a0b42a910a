"""The action loop's FFN up-projection + GELU alone: the Pallas kernel's tilings vs XLA.

    python -m experiments.bench_gelu_gemm --out /tmp/gelu.jsonl   # on the GPU

Shape as served at batch 1: 32 tokens x 1024 -> 4096, bf16 (8 MB of weight a call, 2.9 us at
the H100's ~2.8 TB/s copy rate). XLA's row is GELU(x @ W + b) as `blocks.fused_action_block`
runs it without `action_gelu_kernel` (H100, session 8: a split-K GEMM of 5.4 us and the GELU
kernel of 2.0 us). Time per call from `--chain` dependent calls in one program (each output's
first 1024 columns are the next input), so host dispatch is not in it; random operands, and
every kernel row carries its max error against the jnp reference. Every call reads the same
8 MB weight, L2-hot, unlike the loop: `bench_loop_gemm` times the loop's GEMMs cold.
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import tyro

from experiments import benchlog
from experiments.bench_decode_attention import us_per_call
from wam_jax import layers, row_gemm


@dataclasses.dataclass(frozen=True)
class Args:
  rows: int = 32
  width: int = 1024
  hidden: int = 4096
  chain: int = 50
  calls: int = 20
  block_n: tuple[int, ...] = (16, 32, 64)
  block_k: tuple[int, ...] = (64, 128, 256)
  warps: tuple[int, ...] = (2, 4)
  stages: tuple[int, ...] = (3, 4)
  interpret: bool = False  # the kernel interpreted (CPU smoke run; times mean nothing)
  out: str | None = None


def main(a: Args) -> list[dict]:
  k = jax.random.split(jax.random.key(0), 3)
  x = jax.random.normal(k[0], (a.rows, a.width), jnp.bfloat16)
  w = (jax.random.normal(k[1], (a.width, a.hidden)) / a.width ** 0.5).astype(jnp.bfloat16)
  b = jax.random.normal(k[2], (a.hidden,), jnp.float32)
  ref = row_gemm.gelu_reference(x, w, b, jnp.bfloat16)
  nbytes = 2 * (w.size + x.size + a.rows * a.hidden)
  feed = lambda fn: lambda x, w, b: fn(x, w, b)[:, :a.width]  # the chain's dependency
  xla = lambda x, w, b: layers.gelu_tanh(jnp.dot(x, w) + b.astype(jnp.bfloat16))
  row = lambda **kw: dict(bench="gelu_gemm", rows=a.rows, width=a.width, hidden=a.hidden, **kw)
  time_it = lambda fn: us_per_call(feed(fn), x, w, b, chain=a.chain, calls=a.calls)
  us = time_it(xla)
  rows = [benchlog.emit(row(impl="xla", us=us, gb_s=round(nbytes / us / 1e3, 1)), a.out)]
  for bn, bk, warps, stages in itertools.product(a.block_n, a.block_k, a.warps, a.stages):
    kw = dict(block_n=bn, block_k=bk, num_warps=warps, num_stages=stages)
    fn = lambda x, w, b, kw=kw: row_gemm.gelu_gemm(x, w, b, jnp.bfloat16,
                                                   interpret=a.interpret, **kw)
    try:
      us = time_it(fn)
      err = float(jnp.abs(fn(x, w, b).astype(jnp.float32) - ref.astype(jnp.float32)).max())
      r = row(impl="pallas", **kw, us=us, gb_s=round(nbytes / us / 1e3, 1), max_err=err)
    except Exception as e:  # one tiling Triton rejects must not lose the others
      r = row(impl="pallas", **kw, error=f"{type(e).__name__}: {str(e)[:300]}")
    rows.append(benchlog.emit(r, a.out))
  return rows


if __name__ == "__main__":
  main(tyro.cli(Args))
