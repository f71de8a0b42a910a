"""The action loop's two attention shapes alone, Pallas decode kernel settings vs XLA.

    python -m experiments.bench_decode_attention --out /tmp/decode.jsonl   # on the GPU

Why (H100, session 7): in the served loop the kernel's two calls took 13.1 and 3.6 us each
(300 of each per 10 steps), and the trace cannot say which is which. Rows here: self-attention
(32 queries, 24 heads, 384 cached prefix keys + the step's 32 own) with its operands as the
model passes them (q and own k unrotated as planes of the q|k norm's output, rotated on chip;
own v a plane of the q|k|v GEMM's) and as plain rotated arrays; cross-attention (8 heads, 704 context keys, 641 valid); each against
XLA's attention, over `num_warps` x `num_stages` x the largest key tile x key splits (of the
prefix for self-attention; its own 32 rows go to the last split or, `own_split`, to a
program of their own) x how the splits merge (XLA, or `last_merge`). Time per call
comes from `--chain` dependent calls in one program, so host dispatch is not in it; the
inputs are random, and every kernel row carries its max error against XLA's output.
"""

from __future__ import annotations

import dataclasses
import itertools
import time

import jax
import jax.numpy as jnp
import tyro

from experiments import benchlog
from wam_jax import configs
from wam_jax import decode_attention as da
from wam_jax import rope


@dataclasses.dataclass(frozen=True)
class Args:
  chain: int = 50  # dependent calls per timed program
  calls: int = 20  # timed programs (median)
  warps: tuple[int, ...] = (4, 8)
  stages: tuple[int, ...] = (2, 3)
  splits: tuple[int, ...] = (1, 4, 11)  # cross-attention key splits (704 = 11 x 64)
  self_splits: tuple[int, ...] = (1, 3, 6)  # splits of the 384 prefix keys (own rows: last)
  own_splits: tuple[bool, ...] = (False, True)  # the own rows in a program of their own
  last_merges: tuple[bool, ...] = (False, True)  # split rows merged by the last split, not XLA
  planes: tuple[bool, ...] = (True, False)  # self-attention's operands as the loop's planes
  max_blocks: tuple[int, ...] = (64, 128)  # largest key tile per online-softmax step
  interpret: bool = False  # the kernel interpreted (CPU smoke run; times mean nothing)
  out: str | None = None


def us_per_call(fn, q, *args, chain: int, calls: int) -> float:
  """Median over `calls` programs of `chain` calls, each feeding its output in as q."""
  def many(q, *args):
    for _ in range(chain):
      q = fn(q, *args).astype(q.dtype)
    return q
  program = jax.jit(many).lower(q, *args).compile()
  jax.block_until_ready(program(q, *args))
  times = []
  for _ in range(calls):
    t0 = time.perf_counter(); jax.block_until_ready(program(q, *args))
    times.append(time.perf_counter() - t0)
  return round(1e6 * sorted(times)[len(times) // 2] / chain, 2)


def main(a: Args) -> list[dict]:
  keys = iter(jax.random.split(jax.random.key(0), 8))
  r = lambda *shape: jax.random.normal(next(keys), shape, jnp.bfloat16)
  qk_BL2HK, y_BL3HK, kp, vp = r(1, 32, 2, 24, 128), r(1, 32, 3, 24, 128), r(1, 384, 24, 128), \
      r(1, 384, 24, 128)
  qc, kc, vc, n = r(1, 32, 8, 128), r(1, 704, 8, 128), r(1, 704, 8, 128), jnp.array([641])
  cos, sin = rope.tables(rope.action_positions(configs.get("wam-5b")), 128, 10000.0)
  time_it = lambda fn, *xs: us_per_call(fn, *xs, chain=a.chain, calls=a.calls)
  err = lambda x, y: float(jnp.abs(x.astype(jnp.float32) - y.astype(jnp.float32)).max())

  # Self: q replaces plane 0 of the q|k norm output each call (the chain's dependency); XLA
  # as the XLA loop runs it (rotate q and own k, concatenate, attend).
  def self_xla(q, kp, vp):
    q, k_own = (rope.apply(x, cos, sin) for x in (q, qk_BL2HK[:, :, 1]))
    k = jnp.concatenate([kp, k_own], 1)
    v = jnp.concatenate([vp, y_BL3HK[:, :, 2]], 1)
    return jax.nn.dot_product_attention(q, k, v, implementation="xla")

  def self_kernel(planes, **kw):  # q0 is plane 0 of the norm output, as in the loop
    def fn(q, kp, vp):
      if planes:
        qk = qk_BL2HK.at[:, :, 0].set(q)
        return da.attend((qk, 0), kp, vp, extra_kv=((qk, 1), (y_BL3HK, 2)), rope=(cos, sin),
                         **kw)
      q, k_own = (rope.apply(x, cos, sin) for x in (q, qk_BL2HK[:, :, 1]))
      return da.attend(q, kp, vp, extra_kv=(k_own, y_BL3HK[:, :, 2]), **kw)
    return fn

  cross_xla = lambda q, k, v, n: jax.nn.dot_product_attention(
      q, k, v, key_value_seq_lengths=n, implementation="xla")
  q0 = qk_BL2HK[:, :, 0]
  ref_self, ref_cross = self_xla(q0, kp, vp), cross_xla(qc, kc, vc, n)
  emit = lambda row: benchlog.emit(dict(row, bench="decode_attention"), a.out)  # as measured
  rows = [emit({"shape": "self", "impl": "xla", "us": time_it(self_xla, q0, kp, vp)}),
          emit({"shape": "cross", "impl": "xla", "us": time_it(cross_xla, qc, kc, vc, n)})]
  def measure(row, fn, ref, *xs):
    try:
      row = dict(row, us=time_it(fn, *xs), max_err=err(fn(*xs), ref))
    except Exception as e:  # one setting Triton rejects must not lose the others
      row = dict(row, error=f"{type(e).__name__}: {str(e)[:300]}")
    return emit(row)

  for warps, stages, block in itertools.product(a.warps, a.stages, a.max_blocks):
    kw = dict(num_warps=warps, num_stages=stages, max_block=block, interpret=a.interpret)
    for planes, splits, own, last in itertools.product(a.planes, a.self_splits,
                                                       a.own_splits, a.last_merges):
      if last and splits == 1 and not own:
        continue  # one program a head: nothing to merge
      rows.append(measure({"shape": "self", "impl": "pallas", "planes": planes,
                           "k_splits": splits, "own_split": own, "last_merge": last, **kw},
                          self_kernel(planes, k_splits=splits, own_split=own, last_merge=last,
                                      **kw), ref_self, q0, kp, vp))
    for splits, last in itertools.product(a.splits, a.last_merges):
      if last and splits == 1:
        continue
      fn = lambda q, k, v, n, s=splits, m=last: da.attend(q, k, v, n, k_splits=s, last_merge=m,
                                                           **kw)
      rows.append(measure({"shape": "cross", "impl": "pallas", "k_splits": splits,
                           "last_merge": last, **kw}, fn, ref_cross, qc, kc, vc, n))
  return rows


if __name__ == "__main__":
  main(tyro.cli(Args))
