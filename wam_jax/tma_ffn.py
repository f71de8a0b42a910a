"""The action loop's FFN (up, GELU, down) as one Mosaic GPU kernel: both weights in flight
from its first instruction.

Why: at 32 rows each GEMM is a weight stream, and as separate kernels (XLA's four: up,
split sum + GELU, down, split sum) every one pays its launch, its ramp to full bandwidth and
its tail (session 33: ~2.5 us of each GEMM's time is fixed). Here each of `ctas` CTAs (all
resident: one per SM) issues the TMA copies of its slabs of both W1 and W2 at entry, 128 KB
a CTA, 16 MB in flight in all, so the second GEMM's weights land while the first computes;
the phases meet at grid barriers (two global semaphores: an arrival count and a flag,
zeroed by the lowering before every call: a tiny XLA kernel of its own). The products are
transposed as in `tma_gemm` (wgmma's M is the weights' 64 columns a tile); the input is xT
[K, M] (`ffn_t`, a transposed chain) or the model's x [M, K] (`ffn`, its chunks read
transposed by wgmma).

Phases, CTA c of C:
  1. up: output tile c // S1 of F / 64, K split c % S1: fp32 partial to `part1` [S1, F, M].
  2. barrier; c < F / 64: sum the S1 partials of tile c, + b1, GELU -> hT [F, M] bf16.
  3. barrier; down: output tile c // S2 of N / 64, split c % S2 of F: fp32 `part2` [S2, N, M].
The caller (`ffn_t`, `ffn`) sums part2 and adds b2 in one XLA fusion.

Measured (session 39, H100, `bench_loop_gemm`, one process): the loop's six GEMMs 40.44 us a
layer in XLA, 40.97 as TMA GEMMs, 43.85 with this kernel for the FFN: slower than its two
GEMMs. With 4 empty barriers more, 49.28: a grid barrier costs 1.36 us, as much as the
kernel boundary it replaces, so a kernel of phases saves no launch cost here. `plan` with
it (`action_ffn_kernel`) 32.95 ms against 31.62.

Letters: M rows, K model width, F hidden width, N output width, S splits, C CTAs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import mosaic_gpu as plgpu

from wam_jax.tma_gemm import TILE_N, smem_transforms

_GELU_C = 0.7978845608028654  # sqrt(2 / pi)


def _gelu_tanh(v):
  """GELU (tanh form) without integer_pow, which this backend does not lower."""
  return 0.5 * v * (1.0 + jnp.tanh(_GELU_C * (v + 0.044715 * v * v * v)))


def plan(k: int, f: int, n: int, ctas: int, tile_k: int) -> tuple[int, int]:
  """(S1, S2): the K splits that give each GEMM exactly `ctas` work items."""
  s1, s2 = ctas * TILE_N // f, ctas * TILE_N // n
  for name, width, tiles, s in (("up", k, f // TILE_N, s1), ("down", f, n // TILE_N, s2)):
    if s < 1 or tiles * s != ctas or width % (s * tile_k):
      raise ValueError(f"tma_ffn: {name} GEMM of width {width} and {tiles} tiles of "
                       f"{TILE_N} cannot be split into {ctas} items of tile_k {tile_k} rows")
  return s1, s2


SMEM_BYTES = 227 * 1024  # an H100's or H200's shared memory a CTA at most


def smem_bytes(m: int, k: int, f: int, n: int, ctas: int) -> int:
  """Shared memory a CTA holds: its W1, x, W2 and hT slabs whole, the staging tiles."""
  s1, s2 = ctas * TILE_N // f, ctas * TILE_N // n
  slabs = 2 * (k // s1 + f // s2) * (TILE_N + m)
  return slabs + (4 + 4 * s1 + 2) * TILE_N * m + 4 * TILE_N


def fit(m: int, k: int, f: int, n: int, max_ctas: int = 128) -> tuple[int, int] | None:
  """(CTAs, tile_k) for an FFN of x [m, k] in the model's layout (`ffn`): the most CTAs
  (<= `max_ctas`, all resident) that `plan` gives both GEMMs within `SMEM_BYTES`, at
  tile_k 128 or else 64; None where the kernel cannot take these widths (wam-5b's FFN at
  batch 1 takes 128 CTAs and 220 KB; at batch 2 nothing fits)."""
  if m % 32 or m > 256 or f % TILE_N or n % TILE_N:
    return None
  for tile_k in (128, 64):
    for ctas in range(max_ctas, 0, -1):
      try:
        plan(k, f, n, ctas, tile_k)
      except ValueError:
        continue
      if smem_bytes(m, k, f, n, ctas) <= SMEM_BYTES:
        return ctas, tile_k
  return None


def ffn_partials(x, w1_KF, b1_F, w2_FN, *, rows: bool = False, ctas: int = 128,
                 tile_k: int = 128, gelu: bool = True, extra_barriers: int = 0):
  """part2 [S2, N, M] fp32: the FFN's down-projection partials (no b2) of x, xT [K, M] or,
  `rows`, the model's own x [M, K] (wgmma reads its chunks transposed: no copy). `gelu`
  False leaves the hidden layer linear (the GEMM bench's chain); `extra_barriers` empty
  grid barriers at the end time one barrier (the difference over their count)."""
  act = _gelu_tanh if gelu else (lambda v: v)
  (m, k), f, n = (x.shape if rows else x.shape[::-1]), w1_KF.shape[1], w2_FN.shape[1]
  s1, s2 = plan(k, f, n, ctas, tile_k)
  k1, k2 = k // s1, f // s2
  c1, c2 = k1 // tile_k, k2 // tile_k
  if rows and tile_k < 64:
    raise ValueError(f"tma_ffn: x's rows are read in chunks of tile_k {tile_k}: 64 at least")
  # wgmma's rule: one swizzle for both operands, set by the B operand's row: x's chunk
  # (tile_k wide, `rows`) or xT's (m wide); hT's is m wide.
  x_tf = smem_transforms(tile_k if rows else min(m, TILE_N))
  w1_tf = smem_transforms(min(tile_k, TILE_N) if rows else min(m, TILE_N))
  h_tf = w2_tf = smem_transforms(min(m, TILE_N))
  x_block = (m, tile_k) if rows else (tile_k, m)
  bf16, f32 = jnp.bfloat16, jnp.float32

  def body(x_g, w1, b1, w2, part1, hT, part2,
           w1_s, x_s, w2_s, h_s, acc_s, red_s, hout_s, b1_s,
           w1_bar, x_bar, w2_bar, h_bar, red_bar, b1_bar):
    c = lax.axis_index("c")
    arrive = pl.get_global(plgpu.SemaphoreType.REGULAR)
    release = pl.get_global(plgpu.SemaphoreType.REGULAR)
    t1, q1 = c // s1, c % s1
    t2, q2 = c // s2, c % s2
    # Every weight byte this CTA will read, requested now.
    for j in range(c1):
      span = pl.ds(q1 * k1 + j * tile_k, tile_k)
      plgpu.copy_gmem_to_smem(w1.at[span, pl.ds(t1 * TILE_N, TILE_N)], w1_s.at[j], w1_bar.at[j])
      plgpu.copy_gmem_to_smem(x_g.at[:, span] if rows else x_g.at[span], x_s.at[j], x_bar.at[j])
    for j in range(c2):
      span = pl.ds(q2 * k2 + j * tile_k, tile_k)
      plgpu.copy_gmem_to_smem(w2.at[span, pl.ds(t2 * TILE_N, TILE_N)], w2_s.at[j], w2_bar.at[j])

    def grid_barrier(i: int):
      """CTA 0 alone waits for the i-th round of arrivals, then raises the flag to i + 1,
      which the others only read. (Not every CTA taking a count back down: 128 CTAs'
      compare-and-swaps on one semaphore serialize, session 38: +75 us for two barriers.)
      The counts only grow: the lowering zeroes the semaphores before every call."""
      plgpu.semaphore_signal(arrive, 1, memory_scope="gpu")

      @pl.when(c == 0)
      def _():
        plgpu.semaphore_wait(arrive, ctas * (i + 1), decrement=False, memory_scope="gpu")
        plgpu.semaphore_signal(release, 1, memory_scope="gpu")

      plgpu.semaphore_wait(release, i + 1, decrement=False, memory_scope="gpu")

    def gemm(a_s, a_bar, b_s, b_bar, chunks, out_ref, b_rows=False):
      def run(acc_ref):
        for j in range(chunks):
          plgpu.barrier_wait(a_bar.at[j])
          plgpu.barrier_wait(b_bar.at[j])
          b_j = plgpu.transpose_ref(b_s.at[j], (1, 0)) if b_rows else b_s.at[j]
          plgpu.wgmma(acc_ref, plgpu.transpose_ref(a_s.at[j], (1, 0)), b_j)
        plgpu.wgmma_wait(0)
        return acc_ref[...]

      acc_s[...] = pl.run_scoped(run, plgpu.ACC((TILE_N, m), f32))
      plgpu.commit_smem()
      plgpu.copy_smem_to_gmem(acc_s, out_ref)
      plgpu.wait_smem_to_gmem(0)

    gemm(w1_s, w1_bar, x_s, x_bar, c1, part1.at[q1, pl.ds(t1 * TILE_N, TILE_N)], rows)
    grid_barrier(0)

    @pl.when(c < f // TILE_N)
    def _():
      tile = pl.ds(c * TILE_N, TILE_N)
      plgpu.copy_gmem_to_smem(part1.at[:, tile], red_s, red_bar)
      plgpu.copy_gmem_to_smem(b1.at[tile], b1_s, b1_bar)
      plgpu.barrier_wait(red_bar)
      plgpu.barrier_wait(b1_bar)
      # (8 KB a partial: the unoptimized, bank-conflicting load is good enough)
      part = lambda s: plgpu.load(red_s.at[s], (), layout=plgpu.Layout.WGMMA, optimized=False)
      v = part(0)
      for s in range(1, s1):
        v = v + part(s)
      bias = plgpu.load(b1_s, (), layout=plgpu.Layout.WGMMA.reduce(1)).astype(f32)
      hout_s[...] = act(v + lax.broadcast_in_dim(bias, v.shape, [0])).astype(bf16)
      plgpu.commit_smem()
      plgpu.copy_smem_to_gmem(hout_s, hT.at[tile])
      plgpu.wait_smem_to_gmem(0)

    grid_barrier(1)
    for j in range(c2):
      plgpu.copy_gmem_to_smem(hT.at[pl.ds(q2 * k2 + j * tile_k, tile_k)], h_s.at[j], h_bar.at[j])
    gemm(w2_s, w2_bar, h_s, h_bar, c2, part2.at[q2, pl.ds(t2 * TILE_N, TILE_N)])
    for i in range(extra_barriers):
      grid_barrier(2 + i)

  _, _, part2 = plgpu.kernel(
      body,
      out_type=(jax.ShapeDtypeStruct((s1, f, m), f32), jax.ShapeDtypeStruct((f, m), bf16),
                jax.ShapeDtypeStruct((s2, n, m), f32)),
      scratch_types=[
          plgpu.SMEM((c1, tile_k, TILE_N), bf16, transforms=w1_tf),
          plgpu.SMEM((c1, *x_block), bf16, transforms=x_tf),
          plgpu.SMEM((c2, tile_k, TILE_N), bf16, transforms=w2_tf),
          plgpu.SMEM((c2, tile_k, m), bf16, transforms=h_tf),
          plgpu.SMEM((TILE_N, m), f32),
          plgpu.SMEM((s1, TILE_N, m), f32),
          plgpu.SMEM((TILE_N, m), bf16),
          plgpu.SMEM((TILE_N,), b1_F.dtype),  # as stored: a cast would be a kernel a call
          plgpu.Barrier(num_barriers=c1), plgpu.Barrier(num_barriers=c1),
          plgpu.Barrier(num_barriers=c2), plgpu.Barrier(num_barriers=c2),
          plgpu.Barrier(), plgpu.Barrier(),
      ],
      grid=(ctas,), grid_names=("c",),
      kernel_name="tma_ffn_t",
  )(x, w1_KF, b1_F, w2_FN)
  return part2


def ffn_t(xT_KM, w1_KF, b1_F, w2_FN, b2_N, *, ctas: int = 128, tile_k: int = 128,
          gelu: bool = True, extra_barriers: int = 0, out_dtype=jnp.bfloat16):
  """yT [N, M] = (GELU(x W1 + b1) W2 + b2)^T."""
  part2 = ffn_partials(xT_KM, w1_KF, b1_F, w2_FN, ctas=ctas, tile_k=tile_k, gelu=gelu,
                       extra_barriers=extra_barriers)
  return _sum_t(part2, b2_N).astype(out_dtype)


def ffn(x_MK, w1_KF, b1_F, w2_FN, b2_N, *, ctas: int = 128, tile_k: int = 128,
        out_dtype=jnp.bfloat16):
  """y [M, N] = GELU(x W1 + b1) W2 + b2 in the model's layout: the split sum, the bias and
  the transpose back to rows are one XLA fusion."""
  part2 = ffn_partials(x_MK, w1_KF, b1_F, w2_FN, rows=True, ctas=ctas, tile_k=tile_k)
  return _sum_t(part2, b2_N).T.astype(out_dtype)


def _sum_t(part2, b2_N) -> jax.Array:
  """yT [N, M] fp32: the down-projection's split partials summed, b2 added."""
  return part2.sum(0) + b2_N.astype(jnp.float32)[:, None]


def reference(x_MK, w1_KF, b1_F, w2_FN, b2_N, out_dtype=jnp.bfloat16):
  """`ffn`'s math in jnp (the model's layout)."""
  return reference_t(x_MK.T, w1_KF, b1_F, w2_FN, b2_N, out_dtype=out_dtype).T


def reference_t(xT_KM, w1_KF, b1_F, w2_FN, b2_N, gelu: bool = True, out_dtype=jnp.bfloat16):
  """`ffn_t`'s math in jnp: h rounded to bf16 between the GEMMs, as the kernel does."""
  h = jnp.dot(w1_KF.T, xT_KM, preferred_element_type=jnp.float32) + b1_F[:, None]
  h = (_gelu_tanh(h) if gelu else h).astype(jnp.bfloat16)
  y = jnp.dot(w2_FN.T, h, preferred_element_type=jnp.float32) + b2_N[:, None]
  return y.astype(out_dtype)
