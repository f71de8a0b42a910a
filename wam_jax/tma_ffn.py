"""The action loop's FFN (up, GELU, down) as one Mosaic GPU kernel: both weights in flight
from its first instruction.

Why: at 32 rows each GEMM is a weight stream, and as separate kernels (XLA's four: up,
split sum + GELU, down, split sum) every one pays its launch, its ramp to full bandwidth and
its tail (session 33: ~2.5 us of each GEMM's time is fixed). Here each of `ctas` CTAs (all
resident: one per SM) issues the TMA copies of its slabs of both W1 and W2 at entry, 128 KB
a CTA, 16 MB in flight in all, so the second GEMM's weights land while the first computes;
the phases meet at grid barriers (two global semaphores and one release semaphore a
barrier; all return to zero, so the kernel can run again). Activations are transposed as
in `tma_gemm` (xT [K, M]: wgmma's M is the weights' 64 columns a tile).

Phases, CTA c of C:
  1. up: output tile c // S1 of F / 64, K split c % S1: fp32 partial to `part1` [S1, F, M].
  2. barrier; c < F / 64: sum the S1 partials of tile c, + b1, GELU -> hT [F, M] bf16.
  3. barrier; down: output tile c // S2 of N / 64, split c % S2 of F: fp32 `part2` [S2, N, M].
The caller (`ffn_t`) sums part2 and adds b2 in one XLA fusion.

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


def ffn_partials(xT_KM, w1_KF, b1_F, w2_FN, *, ctas: int = 128, tile_k: int = 128,
                 gelu: bool = True):
  """part2 [S2, N, M] fp32: the FFN's down-projection partials (no b2); `gelu` False
  leaves the hidden layer linear (the GEMM bench's chain)."""
  act = _gelu_tanh if gelu else (lambda v: v)
  (k, m), f, n = xT_KM.shape, w1_KF.shape[1], w2_FN.shape[1]
  s1, s2 = plan(k, f, n, ctas, tile_k)
  k1, k2 = k // s1, f // s2
  c1, c2 = k1 // tile_k, k2 // tile_k
  x_tf = w_tf = smem_transforms(min(m, TILE_N))  # one swizzle for both (wgmma's rule)
  bf16, f32 = jnp.bfloat16, jnp.float32

  def body(xT, w1, b1, w2, part1, hT, part2,
           w1_s, x_s, w2_s, h_s, acc_s, red_s, hout_s, b1_s,
           w1_bar, x_bar, w2_bar, h_bar, red_bar, b1_bar):
    c = lax.axis_index("c")
    arrive = pl.get_global(plgpu.SemaphoreType.REGULAR)
    release = [pl.get_global(plgpu.SemaphoreType.REGULAR) for _ in range(2)]
    t1, q1 = c // s1, c % s1
    t2, q2 = c // s2, c % s2
    # Every weight byte this CTA will read, requested now.
    for j in range(c1):
      rows = pl.ds(q1 * k1 + j * tile_k, tile_k)
      plgpu.copy_gmem_to_smem(w1.at[rows, pl.ds(t1 * TILE_N, TILE_N)], w1_s.at[j], w1_bar.at[j])
      plgpu.copy_gmem_to_smem(xT.at[rows], x_s.at[j], x_bar.at[j])
    for j in range(c2):
      rows = pl.ds(q2 * k2 + j * tile_k, tile_k)
      plgpu.copy_gmem_to_smem(w2.at[rows, pl.ds(t2 * TILE_N, TILE_N)], w2_s.at[j], w2_bar.at[j])

    def grid_barrier(i: int):
      plgpu.semaphore_signal(arrive, 1, memory_scope="gpu")

      @pl.when(c == 0)
      def _():
        pl.semaphore_wait(arrive, ctas)  # back to 0 for the next barrier
        plgpu.semaphore_signal(release[i], ctas, memory_scope="gpu")

      pl.semaphore_wait(release[i], 1)  # each CTA takes one: 0 once all have left

    def gemm(a_s, a_bar, b_s, b_bar, chunks, out_ref):
      def run(acc_ref):
        for j in range(chunks):
          plgpu.barrier_wait(a_bar.at[j])
          plgpu.barrier_wait(b_bar.at[j])
          plgpu.wgmma(acc_ref, plgpu.transpose_ref(a_s.at[j], (1, 0)), b_s.at[j])
        plgpu.wgmma_wait(0)
        return acc_ref[...]

      acc_s[...] = pl.run_scoped(run, plgpu.ACC((TILE_N, m), f32))
      plgpu.commit_smem()
      plgpu.copy_smem_to_gmem(acc_s, out_ref)
      plgpu.wait_smem_to_gmem(0)

    gemm(w1_s, w1_bar, x_s, x_bar, c1, part1.at[q1, pl.ds(t1 * TILE_N, TILE_N)])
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
      bias = plgpu.load(b1_s, (), layout=plgpu.Layout.WGMMA.reduce(1))
      hout_s[...] = act(v + lax.broadcast_in_dim(bias, v.shape, [0])).astype(bf16)
      plgpu.commit_smem()
      plgpu.copy_smem_to_gmem(hout_s, hT.at[tile])
      plgpu.wait_smem_to_gmem(0)

    grid_barrier(1)
    for j in range(c2):
      plgpu.copy_gmem_to_smem(hT.at[pl.ds(q2 * k2 + j * tile_k, tile_k)], h_s.at[j], h_bar.at[j])
    gemm(w2_s, w2_bar, h_s, h_bar, c2, part2.at[q2, pl.ds(t2 * TILE_N, TILE_N)])

  _, _, part2 = plgpu.kernel(
      body,
      out_type=(jax.ShapeDtypeStruct((s1, f, m), f32), jax.ShapeDtypeStruct((f, m), bf16),
                jax.ShapeDtypeStruct((s2, n, m), f32)),
      scratch_types=[
          plgpu.SMEM((c1, tile_k, TILE_N), bf16, transforms=w_tf),
          plgpu.SMEM((c1, tile_k, m), bf16, transforms=x_tf),
          plgpu.SMEM((c2, tile_k, TILE_N), bf16, transforms=w_tf),
          plgpu.SMEM((c2, tile_k, m), bf16, transforms=x_tf),
          plgpu.SMEM((TILE_N, m), f32),
          plgpu.SMEM((s1, TILE_N, m), f32),
          plgpu.SMEM((TILE_N, m), bf16),
          plgpu.SMEM((TILE_N,), f32),
          plgpu.Barrier(num_barriers=c1), plgpu.Barrier(num_barriers=c1),
          plgpu.Barrier(num_barriers=c2), plgpu.Barrier(num_barriers=c2),
          plgpu.Barrier(), plgpu.Barrier(),
      ],
      grid=(ctas,), grid_names=("c",),
      kernel_name="tma_ffn_t",
  )(xT_KM, w1_KF, b1_F.astype(f32), w2_FN)
  return part2


def ffn_t(xT_KM, w1_KF, b1_F, w2_FN, b2_N, *, ctas: int = 128, tile_k: int = 128,
          gelu: bool = True, out_dtype=jnp.bfloat16):
  """yT [N, M] = (GELU(x W1 + b1) W2 + b2)^T."""
  part2 = ffn_partials(xT_KM, w1_KF, b1_F, w2_FN, ctas=ctas, tile_k=tile_k, gelu=gelu)
  return (part2.sum(0) + b2_N.astype(jnp.float32)[:, None]).astype(out_dtype)


def reference_t(xT_KM, w1_KF, b1_F, w2_FN, b2_N, gelu: bool = True, out_dtype=jnp.bfloat16):
  """`ffn_t`'s math in jnp: h rounded to bf16 between the GEMMs, as the kernel does."""
  h = jnp.dot(w1_KF.T, xT_KM, preferred_element_type=jnp.float32) + b1_F[:, None]
  h = (_gelu_tanh(h) if gelu else h).astype(jnp.bfloat16)
  y = jnp.dot(w2_FN.T, h, preferred_element_type=jnp.float32) + b2_N[:, None]
  return y.astype(out_dtype)
