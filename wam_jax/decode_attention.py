"""Decode-shaped attention as one Pallas (Triton) kernel: the action loop's 32 queries.

XLA runs a small attention as 3-4 kernels (Q.K^T GEMM, softmax, P.V GEMM, and a split-K
reduction when the context is long). In the action loop each is a few microseconds of work
with a launch gap after it (H100, session 5: ~1.6 us idle per kernel, 7 attention kernels of
24 per layer and step). Here each (batch, head) program keeps its [L, K] query tile on chip
and streams the keys in blocks with an online softmax (flash attention's recurrence), so a
self- or cross-attention is one launch. 32 queries fill the tensor-core tiles (M >= 16) that
a single decode query would leave idle; parallelism is batch x heads (24 self, 8 cross) and,
when `k_splits` > 1, splits of the first key set (later sets go to the last split, or with
`own_split` to a program each) merged in XLA (H100, session 8: 6 splits of the
self-attention's 384 cached keys took it from 25 to 10 us a call, with the rotation then done
by strided loads; since session 43 the merge is unrolled over the splits, one loop fusion
instead of two: `plan` 0.45 ms faster on an H100), by a second kernel (`merge`: one launch
instead of XLA's two, 60 fewer kernels per action step at 30 layers, yet `plan` 2.3 ms
slower on an H200, session 28), or
here, by the split that finishes last (`last_merge`: no merge launch at all; each program
counts its arrival on a per-(batch, head) semaphore after writing its partial, and the one
that arrives last merges them all and writes the output; deviceless 492 kernels an Euler
step against 612, yet with the partials read by volatile loads `plan` 34.09 ms against 29.81
on an H200, session 40: ~7 us a call more, most likely those loads, which are serialized;
with plain loads still 32.02 against 30.81, session 42: the last program's merge, after its
own keys, costs ~2 us a call more than XLA's two merge kernels; off by default).

The keys may come as two sets read where they lie — the cached prefix and the step's own
rows — so the action loop writes no K/V into a joint buffer (2 kernels per layer and step);
q and the own keys may arrive unrotated and are rotated on chip (`rope`: one kernel per
layer and step less), and unnormed, their RMSNorms applied on chip from the GEMM's per-tile
sums of squares (`RowNorm`: one kernel per layer and attention less). Inference only (no
backward). Letters: B batch, L queries, S keys, H heads, K head dim, J key splits.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

_NEG = -0.7 * float(jnp.finfo(jnp.float32).max)  # masked logit: exp underflows to 0, no inf-inf


@dataclasses.dataclass(frozen=True)
class RowNorm:
  """An RMSNorm over all heads of q or of the own keys, applied here on the raw projection:
  its rows' sums of squares come per column tile of the GEMM that made it
  (`row_gemm.norm_gemm`), so no kernel of its own normalises them. `sums` [G, P, M]: plane
  `plane`'s first `tiles` entries of axis 1 are summed; its scale is row `plane` of `scale`
  [G', H * K] (the table is passed whole: a sliced row would be a copy kernel of its own)."""

  sums: jax.Array
  plane: int
  tiles: int
  scale: jax.Array
  eps: float

  def apply(self, x_BLHK: jax.Array) -> jax.Array:
    """The norm in jnp (where the kernel is not used): `layers.rms_norm` of x's heads."""
    b, l, h, d = x_BLHK.shape
    total = self.sums[self.plane, :self.tiles].sum(0).reshape(b, l)
    x = x_BLHK.astype(jnp.float32) * jax.lax.rsqrt(total / (h * d) + self.eps)[..., None, None]
    scale = self.scale[self.plane].reshape(h, d).astype(jnp.float32)
    return (x * scale).astype(x_BLHK.dtype)

  def inputs(self, l: int, d: int):
    """(BlockSpecs, args) of a (batch, head, split) program: the [P, L] sums of its batch
    row's tokens, the [K] scale of its head."""
    p = self.sums.shape[1]
    return ([pl.BlockSpec((None, p, l), lambda bi, hi, j: (self.plane, 0, bi)),
             pl.BlockSpec((None, d), lambda bi, hi, j: (self.plane, hi))],
            [self.sums, self.scale])


def _norm_tile(x_LK, sums_PL, scale_K, tiles: int, width: int, eps: float):
  """`layers.rms_norm` of a tile of a wider row, its rows' sums of squares given."""
  valid = (jnp.arange(sums_PL.shape[0]) < tiles)[:, None]
  mean_L = jnp.sum(jnp.where(valid, sums_PL, 0.0), axis=0) / width
  x = x_LK.astype(jnp.float32) * jax.lax.rsqrt(mean_L + eps)[:, None]
  return (x * scale_K.astype(jnp.float32)[None]).astype(x_LK.dtype)


def key_block(num_keys: int, max_block: int = 64) -> int | None:
  """Keys per step of the online softmax: the largest power-of-two tile from 16 to
  `max_block` dividing them."""
  return next((b for b in (128, 64, 32, 16) if b <= max_block and num_keys % b == 0), None)


def plane(x) -> tuple[jax.Array, int]:
  """An operand as (array [B, S, G, H, K], g): plane g of a G-plane array is read in place
  (q and k of one rope output, v of the fused q|k|v GEMM's); a plain [B, S, H, K] is G = 1."""
  if isinstance(x, tuple):
    src, g = x
    if src.ndim != 5 or not 0 <= g < src.shape[2]:
      raise ValueError(f"decode attention: plane {g} of an array of shape {src.shape}")
    return src, g
  return x[:, :, None], 0


def unplane(x) -> jax.Array:
  """An operand as a plain [B, S, H, K] array (for XLA's attention)."""
  src, g = plane(x)
  return src[:, :, g]


def _shape(x) -> tuple[int, ...]:
  src, _ = plane(x)
  return src.shape[:2] + src.shape[3:]


def supports(q_BLHK, *k_BSHK, k_splits: int = 1, rope: bool = False,
             own_norm: bool = False) -> str | None:
  """None if the kernel takes these queries and key sets (arrays or `plane`s), else why not
  (callers fall back to XLA)."""
  _, l, h, d = _shape(q_BLHK)
  pow2 = lambda n: n >= 16 and n & (n - 1) == 0
  if not (pow2(l) and pow2(d)):
    return f"queries {l} and head dim {d} must be powers of two >= 16 (Triton tiles)"
  if (rope or own_norm) and (len(k_BSHK) < 2 or _shape(k_BSHK[-1])[1] != l):
    what = "rotary" if rope else "normed own"
    return f"{what} keys must be a last key set of one key per query"
  for i, k in enumerate(map(_shape, k_BSHK)):
    splits = k_splits if i == 0 else 1  # later sets go whole to the last split
    if k[2] != h:
      return f"grouped heads (q {h}, k/v {k[2]})"
    if k[1] % splits or key_block(k[1] // splits) is None:
      return f"{k[1]} keys in {splits} splits are not a multiple of 16"
  return None


def _rotate(x_LK, cos_LJ, sin_LJ):
  """`rope.apply` on a tile, in fp32, back in x's dtype: each channel pair (x_2j, x_2j+1) is
  split apart in registers (`unstack` of a trailing 2, Triton's split/join), rotated by its
  [L, K/2] cos/sin and joined again: contiguous loads (strided ones halved the kernel's
  speed on an H100), no pair-swap MMA and its [K, K] operand, and half-size tables.
  Not `rope.apply` itself: its pair reversal (`lax.rev`) has no Triton lowering; the test
  holds the two equal bit for bit."""
  l, d = x_LK.shape
  even_LJ, odd_LJ = jax.lax.unstack(x_LK.astype(jnp.float32).reshape(l, d // 2, 2), axis=2)
  rotated = jax.lax.stack([even_LJ * cos_LJ - odd_LJ * sin_LJ,
                           odd_LJ * cos_LJ + even_LJ * sin_LJ], axis=2)
  return rotated.reshape(l, d).astype(x_LK.dtype)


def _kernel(*refs, num_sets, masked, rotary, q_norm, k_norm, scale, max_block, split_count,
            own_split, last_merge, interpret):
  """One (batch, head, key split) program: online softmax over its keys, set by set.

  The first set is split `split_count` ways; a later set is read by the last of those
  programs or, with `own_split`, by a program of its own after them (so no program streams
  two sets one after the other: the kernel's latency is one set's). `rotary`: q and the last
  set's keys (one per query) arrive unrotated, with the queries' [L, K/2] cos/sin tables,
  and are rotated here. `q_norm` / `k_norm` = (tiles, width, eps): q / the last set's keys
  arrive unnormed, with their `RowNorm` inputs, and are normed here (before any rotation).
  `last_merge`: the partials go to whole-array outputs and the last program of a (batch,
  head) to arrive merges them (`_merge_last`)."""
  q_ref, kv_refs = refs[0], refs[1:1 + 2 * num_sets]
  rest = list(refs[1 + 2 * num_sets:])
  len_ref = rest.pop(0) if masked else None
  cos_ref, sin_ref = (rest.pop(0), rest.pop(0)) if rotary else (None, None)
  qs_ref, qw_ref = (rest.pop(0), rest.pop(0)) if q_norm else (None, None)
  ks_ref, kw_ref = (rest.pop(0), rest.pop(0)) if k_norm else (None, None)
  if last_merge:
    sem_ref, o_parts, m_parts, s_parts, o_ref = rest
    stat_refs = []
  else:
    o_ref, *stat_refs = rest
  l, d = q_ref.shape
  q_LK = q_ref[...]
  if q_norm:
    q_LK = _norm_tile(q_LK, qs_ref[...], qw_ref[...], *q_norm)
  if rotary:
    q_LK = _rotate(q_LK, cos_ref[...], sin_ref[...])
  carry = (jnp.zeros((l, d), jnp.float32), jnp.full((l,), _NEG, jnp.float32),
           jnp.zeros((l,), jnp.float32))
  split = pl.program_id(2)
  for s, (k_ref, v_ref) in enumerate(zip(kv_refs[::2], kv_refs[1::2])):
    n = k_ref.shape[0]
    block = key_block(n, max_block)
    start = split * n if s == 0 else 0  # the first set is split; later ones read whole
    stop = start + n if len_ref is None else jnp.minimum(start + n, len_ref[...])
    last = num_sets > 1 and s == num_sets - 1

    def body(i, carry):  # traced within this iteration: no late-binding closure
      o_LK, m_L, s_L = carry
      rows = pl.ds(i * block, block)
      k_SK = k_ref[rows, :]
      if k_norm and last:
        k_SK = _norm_tile(k_SK, ks_ref[:, rows], kw_ref[...], *k_norm)
      if rotary and last:
        k_SK = _rotate(k_SK, cos_ref[rows, :], sin_ref[rows, :])
      logits_LS = jnp.einsum("lk,sk->ls", q_LK, k_SK, preferred_element_type=jnp.float32) * scale
      if len_ref is not None:
        key_S = start + i * block + jnp.arange(block)
        logits_LS = jnp.where((key_S < stop)[None, :], logits_LS, _NEG)
      m_new = jnp.maximum(m_L, logits_LS.max(axis=1))
      p_LS = jnp.exp(logits_LS - m_new[:, None])
      rescale = jnp.exp(m_L - m_new)
      pv_LK = jnp.einsum("ls,sk->lk", p_LS.astype(v_ref.dtype), v_ref[rows, :],
                         preferred_element_type=jnp.float32)
      return o_LK * rescale[:, None] + pv_LK, m_new, s_L * rescale + p_LS.sum(axis=1)

    steps = n // block if len_ref is None else jnp.clip(pl.cdiv(stop - start, block), 0, n // block)
    run = lambda carry: jax.lax.fori_loop(0, steps, body, carry)
    if own_split:  # the first set by the first split_count programs, set s by program s + those - 1
      mine = split < split_count if s == 0 else split == split_count + s - 1
      carry = jax.lax.cond(mine, run, lambda carry: carry, carry)
    elif s > 0 and split_count > 1:  # by the last split only
      carry = jax.lax.cond(split == split_count - 1, run, lambda carry: carry, carry)
    else:
      carry = run(carry)
  o_LK, m_L, s_L = carry
  if last_merge:
    _merge_last(o_LK, m_L, s_L, sem_ref, o_parts, m_parts, s_parts, o_ref, interpret)
  elif stat_refs:  # split keys: unnormalised partials, merged outside
    o_ref[...] = o_LK.astype(o_ref.dtype)
    stat_refs[0][...], stat_refs[1][...] = m_L, s_L
  else:
    o_ref[...] = (o_LK / jnp.maximum(s_L, 1e-30)[:, None]).astype(o_ref.dtype)


def _merged(o, m, s):
  """[..., L, K] fp32: the splits' unnormalised partials (lists of J [..., L, K] / [..., L]
  tiles, loaded by the caller) weighted by exp(m_j - max_j m_j)."""
  top_L = functools.reduce(jnp.maximum, m)
  w = [jnp.exp(m_j - top_L) for m_j in m]
  acc_LK = sum(o_j * w_j[..., None] for o_j, w_j in zip(o, w))
  den_L = sum(s_j * w_j for s_j, w_j in zip(s, w))
  return acc_LK / jnp.maximum(den_L, 1e-30)[..., None]


def _merge_kernel(o_ref, m_ref, s_ref, out_ref, *, splits):
  """One (batch, head): its splits' partials merged (one [L] load per split: blocks stay
  powers of 2)."""
  out = _merged([o_ref[j, :, :] for j in range(splits)], [m_ref[j, :] for j in range(splits)],
                [s_ref[j, :] for j in range(splits)])
  out_ref[...] = out.astype(out_ref.dtype)


def _semaphores(n: int, programs: int) -> np.ndarray:
  """`last_merge`'s n semaphores, each at a multiple of `programs` that every call leaves it
  at: numpy, so a constant of the caller's program. Not zeros, nor an arange: XLA rewrites
  a uniform constant as a broadcast and an arithmetic sequence as an iota, each a kernel of
  its own a call; a fixed permutation of the multiples stays a literal."""
  return np.random.RandomState(0).permutation(n).astype(np.int32) * programs


def _merge_last(o_LK, m_L, s_L, sem_ref, o_parts, m_parts, s_parts, out_ref, interpret):
  """`last_merge`'s end of a program: its partial to row (b, h, j) of the whole-array
  outputs, then one arrival on semaphore b * H + h (`_semaphores`); the program that arrives
  last (the count it saw is one short of a multiple of J) loads all J partials, merges them
  into the output block and takes the J arrivals back, so the semaphore is where it was for
  the next call. The CTA barrier before the arrival orders all its threads' stores before it
  (the atomic is acq_rel at GPU scope, so the writers' stores are released and the last
  program's acquire makes them visible to its plain loads after the barrier that follows).
  Not volatile loads: with them `plan` took 4.3 ms more (H200), most likely as each is
  issued after the one before completes; with plain loads 1.2 ms more (H200)."""
  bi, hi, j = pl.program_id(0), pl.program_id(1), pl.program_id(2)
  splits = o_parts.shape[2]
  o_parts[bi, hi, j] = o_LK
  m_parts[bi, hi, j] = m_L
  s_parts[bi, hi, j] = s_L
  if not interpret:  # programs run one after another when interpreted
    plgpu.debug_barrier()
  slot = bi * o_parts.shape[1] + hi
  last = (plgpu.atomic_add(sem_ref, (slot,), jnp.int32(1)) + 1) % splits == 0

  @pl.when(last)
  def _():
    if not interpret:
      plgpu.debug_barrier()
    out = _merged(*([ref[bi, hi, i] for i in range(splits)] for ref in (o_parts, m_parts, s_parts)))
    out_ref[...] = out.astype(out_ref.dtype)
    plgpu.atomic_add(sem_ref, (slot,), jnp.int32(-splits))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Partials:
  """The key splits' unmerged output (`attend(partials=True)`): o [B, H, J, L, K]
  unnormalised, m and s [B, H, J, L] fp32, for a kernel that merges them itself (the
  persistent kernels of `action_middle` / `action_tail`: a phase instead of XLA's 2-3
  kernels)."""

  o: jax.Array
  m: jax.Array
  s: jax.Array

  def merged(self, dtype) -> jax.Array:
    return merge(self.o, self.m, self.s, dtype)


def merge(o_BHJLK, m_BHJL, s_BHJL, dtype, *, kernel: bool = False, fused: bool = True,
          interpret: bool = False):
  """The key splits' partials -> [B, L, H, K]: in XLA or as one Pallas kernel writing
  [B, L, H, K] directly. XLA's `fused` merge is unrolled over the J splits, elementwise ops
  only (each output element recomputes its J weights): one loop fusion. Written with
  reductions over the split axis (`fused=False`) it is two: the weights, then the weighted
  sum with its transpose."""
  if not kernel and fused:
    j = o_BHJLK.shape[2]
    o, m, s = ([x[:, :, i] for i in range(j)] for x in (o_BHJLK, m_BHJL, s_BHJL))
    return _merged(o, m, s).transpose(0, 2, 1, 3).astype(dtype)
  if not kernel:
    w_BHJL = jnp.exp(m_BHJL - m_BHJL.max(axis=2, keepdims=True))
    o_BHLK = (o_BHJLK * w_BHJL[..., None]).sum(2) / jnp.maximum(
        (s_BHJL * w_BHJL).sum(2), 1e-30)[..., None]
    return o_BHLK.transpose(0, 2, 1, 3).astype(dtype)
  b, h, j, l, d = o_BHJLK.shape
  stat = pl.BlockSpec((None, None, j, l), lambda bi, hi: (bi, hi, 0, 0))
  return pl.pallas_call(
      functools.partial(_merge_kernel, splits=j), grid=(b, h),
      in_specs=[pl.BlockSpec((None, None, j, l, d), lambda bi, hi: (bi, hi, 0, 0, 0)), stat, stat],
      out_specs=pl.BlockSpec((None, l, None, d), lambda bi, hi: (bi, 0, hi, 0)),
      out_shape=jax.ShapeDtypeStruct((b, l, h, d), dtype), interpret=interpret,
      name="decode_attention_merge", compiler_params=plgpu.CompilerParams(num_warps=4),
  )(o_BHJLK, m_BHJL, s_BHJL)


def attend(q_BLHK, k_BSHK, v_BSHK, kv_lengths_B: jax.Array | None = None, extra_kv=None, *,
           rope=None, k_splits: int = 1, max_block: int = 64, num_warps: int = 4,
           num_stages: int = 2, merge_kernel: bool = False, last_merge: bool = False,
           merge_fused: bool = True, own_split: bool = False,
           q_norm: RowNorm | None = None, k_norm: RowNorm | None = None,
           partials: bool = False, interpret: bool = False) -> jax.Array | Partials:
  """softmax(q k^T / sqrt(K)) v over the first `kv_lengths_B` keys (all if None), and over
  the keys of `extra_kv` = (k, v) after them if given: [B, L, H, K]. Any operand may be a
  `plane` (array, g) instead of an array.

  `rope` = (cos, sin) [L, K/2] of the query tokens: q and the `extra_kv` keys (the queries'
  own, one per query) come unrotated and are rotated on chip (`rope.apply`), so the rotation
  is no kernel of its own; the first set's keys are taken as already rotated (the cache).

  A row with no valid key returns zeros (XLA's masked softmax would return the mean of v).
  `merge_kernel`: merge the key splits in a second Pallas kernel instead of in XLA
  (`merge_fused`: one fusion, else two; see `merge`).
  `last_merge`: merge them in this kernel, by the split that finishes last.
  `own_split`: each later key set is a split of its own, not the last split's second task.
  `q_norm` / `k_norm`: q / the `extra_kv` keys come unnormed and are normed on chip.
  `partials`: split keys' outputs unmerged (`Partials`; merged as ever with one program).
  """
  sets = [(k_BSHK, v_BSHK)] + ([] if extra_kv is None else [tuple(extra_kv)])
  if kv_lengths_B is not None and extra_kv is not None:
    raise ValueError("decode attention: key lengths apply to a single key set")
  why = supports(q_BLHK, *(k for k, _ in sets), k_splits=k_splits, rope=rope is not None,
                 own_norm=k_norm is not None)
  if why:
    raise ValueError(f"decode attention: {why}")
  b, l, h, d = _shape(q_BLHK)
  own_split = own_split and len(sets) > 1
  programs = k_splits + (len(sets) - 1 if own_split else 0)  # per (batch, head)
  q_src, q_g = plane(q_BLHK)
  lengths = None if kv_lengths_B is None else kv_lengths_B.astype(jnp.int32)
  q_spec = pl.BlockSpec((None, l, None, None, d), lambda bi, hi, j: (bi, 0, q_g, hi, 0))
  in_specs, args = [q_spec], [q_src]
  for s, kv in enumerate(sets):
    for src, g in map(plane, kv):
      if s == 0:
        last = k_splits - 1  # a later set's own program reads no block of the first set
        n, index = src.shape[1] // k_splits, lambda bi, hi, j, g=g: (
            bi, jnp.minimum(j, last), g, hi, 0)
      else:
        n, index = src.shape[1], lambda bi, hi, j, g=g: (bi, 0, g, hi, 0)
      in_specs.append(pl.BlockSpec((None, n, None, None, d), index))
      args.append(src)
  if lengths is not None:
    in_specs.append(pl.BlockSpec((None,), lambda bi, hi, j: (bi,)))
    args.append(lengths)
  if rope is not None:
    in_specs += [pl.BlockSpec((l, d // 2), lambda bi, hi, j: (0, 0))] * 2
    # Host tables stay numpy: constants of the program, not a kernel per call.
    args += [t.reshape(l, d // 2).astype(np.float32) for t in rope]
  norms = {}
  for name, norm in (("q_norm", q_norm), ("k_norm", k_norm)):
    norms[name] = None if norm is None else (norm.tiles, norm.scale.shape[-1], norm.eps)
    if norm is not None:
      specs, inputs = norm.inputs(l, d)
      in_specs, args = in_specs + specs, args + inputs
  dtype = q_src.dtype
  last_merge = last_merge and programs > 1 and not partials
  if last_merge and merge_kernel:
    raise ValueError("decode attention: merge_kernel and last_merge are two ways of merging")
  out_block = pl.BlockSpec((None, l, None, d), lambda bi, hi, j: (bi, 0, hi, 0))
  if programs == 1:
    out_shape, out_specs = [jax.ShapeDtypeStruct((b, l, h, d), dtype)], [out_block]
  elif last_merge:
    whole = pl.BlockSpec(memory_space=pl.ANY)
    in_specs.append(whole)
    args.append(_semaphores(b * h, programs))
    out_shape = [jax.ShapeDtypeStruct((b, h, programs, l, d), jnp.float32)] + [
        jax.ShapeDtypeStruct((b, h, programs, l), jnp.float32)] * 2 + [
        jax.ShapeDtypeStruct((b, l, h, d), dtype)]
    out_specs = [whole] * 3 + [out_block]
  else:
    stat_spec = pl.BlockSpec((None, None, None, l), lambda bi, hi, j: (bi, hi, j, 0))
    out_shape = [jax.ShapeDtypeStruct((b, h, programs, l, d), jnp.float32)] + [
        jax.ShapeDtypeStruct((b, h, programs, l), jnp.float32)] * 2
    out_specs = [pl.BlockSpec((None, None, None, l, d), lambda bi, hi, j: (bi, hi, j, 0, 0)),
                 stat_spec, stat_spec]
  kernel = functools.partial(_kernel, num_sets=len(sets), masked=lengths is not None,
                             rotary=rope is not None, **norms,
                             scale=d ** -0.5, max_block=max_block, split_count=k_splits,
                             own_split=own_split, last_merge=last_merge, interpret=interpret)
  outs = pl.pallas_call(
      kernel, grid=(b, h, programs), in_specs=in_specs, out_specs=out_specs,
      out_shape=out_shape, interpret=interpret, name="decode_attention",
      compiler_params=plgpu.CompilerParams(num_warps=num_warps, num_stages=num_stages),
  )(*args)
  if programs == 1:
    return outs[0]
  if last_merge:
    return outs[-1]
  if partials:
    return Partials(*outs)
  return merge(*outs, dtype, kernel=merge_kernel, fused=merge_fused, interpret=interpret)
