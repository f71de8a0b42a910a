"""The action layer's tail as one persistent Pallas (Triton) kernel: cross-attention output
projection, residual, adaLN 2, FFN and the gated residual, phases joined by grid barriers.

At 32 tokens a loop layer is launch- and ramp-bound, not byte-bound (session 33): its 20
kernels take 62 us for 70 MB (H200), each GEMM carrying 2.3-2.7 us of fixed cost and each
small kernel 1.0-1.4 us. The tail alone is six of them (cross o GEMM, residual + adaLN 2, FFN
up, its GELU, FFN down, gated residual: 19.9 us for 18.9 MB of weights). Here one grid of
`programs` (<= the SMs, so all are resident at once and a spin barrier cannot deadlock)
runs five phases, each program a fixed share of each:

  1. P1 = c @ W_co, split-K partials          3. f = GELU(h2 @ W_1 + b_1)
  2. x2 = x + (sum P1 + b_co); h2 = adaLN(x2)   4. P4 = f @ W_2, split-K partials
                        5. out = x2 + gate * (sum P4 + b_2)

A phase reads what other programs wrote in the one before, so a grid barrier (an atomic
counter, spun on) separates them. Weights depend on nothing: each program issues the loads
of its W_1 slab at entry and of its W_2 slab before the third barrier, so the barriers and
row phases run under the weights' streaming instead of in front of it (no kernel can do
that across a launch: XLA's kernels wait for their predecessor before their first load).

`fused=False` runs each phase as a pallas_call of its own (the same code, launches instead
of barriers): how the CPU tests run it interpreted (a spin barrier deadlocks sequential
interpretation), and the GPU's control for what the barriers buy. Rounding follows
`blocks.DiTBlock.finish`: each projection rounded to bf16 before its bias (also bf16).
Inference only. Letters: M rows (batch x tokens), D width, F FFN width, S K-splits.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from wam_jax import decode_attention, layers

SPIN_LIMIT = 1 << 16  # polls of a barrier (~1 us each) before a program gives up and counts a timeout


@dataclasses.dataclass(frozen=True)
class Tiling:
  """How a GEMM phase is cut: `block_n` output columns by `splits` slices of the input
  width make its items, dealt round-robin to the programs."""

  n: int
  k: int
  block_n: int
  block_k: int
  splits: int = 1

  @property
  def tiles(self) -> int:
    return self.n // self.block_n

  @property
  def items(self) -> int:
    return self.tiles * self.splits

  @property
  def part(self) -> int:
    return self.k // self.splits

  def check(self, what: str) -> str | None:
    pow2 = lambda v: v >= 16 and v & (v - 1) == 0
    if not (pow2(self.block_n) and pow2(self.block_k)):
      return f"{what}: blocks {self.block_k} -> {self.block_n} must be powers of two >= 16"
    if self.n % self.block_n or self.k % (self.splits * self.block_k):
      return (f"{what}: widths {self.k} -> {self.n} are not multiples of blocks "
              f"{self.splits} x {self.block_k} -> {self.block_n}")
    return None


@dataclasses.dataclass(frozen=True)
class Plan:
  """Programs and tilings (`plan_for`)."""

  programs: int
  cross_o: Tiling
  up: Tiling
  down: Tiling
  num_warps: int = 4


def plan_for(d: int, f: int, programs: int = 128, block_n: int = 32, block_k: int = 128,
             num_warps: int = 4) -> Plan:
  """Splits that give each GEMM phase one item a program where the widths allow (wam-5b's
  1024 / 4096 at 128 programs: 32 tiles x 4 splits, 128 x 1, 32 x 4)."""
  def tiling(n, k):
    bn, bk = min(block_n, n), min(block_k, k)
    splits = 1
    while n // bn * splits * 2 <= programs and k % (2 * splits * bk) == 0:
      splits *= 2
    return Tiling(n, k, bn, bk, splits)
  return Plan(programs, tiling(d, d), tiling(f, d), tiling(d, f), num_warps)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Weights:
  """One layer's tail parameters: kernels [I, N] bf16, biases [N], the modulation table
  [6, D] fp32 (rows 3-5: adaLN 2's shift and scale, the FFN gate)."""

  cross_o: jax.Array
  cross_o_bias: jax.Array
  up: jax.Array
  up_bias: jax.Array
  down: jax.Array
  down_bias: jax.Array
  table: jax.Array


def reference(x_MD, c_MD, w: Weights, e0_M6D, eps: float, dtype=jnp.bfloat16) -> jax.Array:
  """The tail in jnp, as `DiTBlock.finish` computes it after the cross-attention core (c
  [M, D], or `Partials` merged first)."""
  if isinstance(c_MD, Partials):
    c_MD = c_MD.merged(dtype).reshape(x_MD.shape[0], -1)
  mod = lambda k: (w.table[k] + e0_M6D[:, k].astype(jnp.float32))[None, None]
  x = x_MD[None].astype(jnp.float32)
  x = x + layers.affine(c_MD[None], w.cross_o, w.cross_o_bias, dtype).astype(jnp.float32)
  h = layers.gelu_tanh(layers.affine(layers.adaln(x, mod(3)[0], mod(4)[0], eps), w.up,
                                     w.up_bias, dtype))
  x = x + layers.gate(layers.affine(h, w.down, w.down_bias, dtype), mod(5)[0])
  return x[0]


def supports(x_MD, w: Weights, plan: Plan) -> str | None:
  m, d = x_MD.shape
  if m < 16 or m & (m - 1):
    return f"{m} rows: a power of two >= 16 (Triton tiles)"
  if m > 128:
    return f"{m} rows: more than a decode step's 128"
  for what, t in (("cross o", plan.cross_o), ("up", plan.up), ("down", plan.down)):
    why = t.check(what)
    if why:
      return why
  if w.cross_o.shape != (d, d) or w.up.shape[0] != d or w.down.shape != w.up.shape[::-1]:
    return (f"kernels {w.cross_o.shape}, {w.up.shape}, {w.down.shape} for width {d}")
  return None


# ---- phases: functions of the refs, shared by the fused kernel and the per-phase calls ----

def _items(t: Tiling, programs: int):
  """This program's items of a phase: (item, present) for each round."""
  p = pl.program_id(0)
  return [(p + r * programs, p + r * programs < t.items)
          for r in range(pl.cdiv(t.items, programs))]


def _slab(w_ref, t: Tiling, item) -> list[jax.Array]:
  """An item's weights, [block_k, block_n] chunks along its input slice (loads issued now)."""
  col, split = item % t.tiles, item // t.tiles
  return [w_ref[pl.ds(split * t.part + c * t.block_k, t.block_k), pl.ds(col * t.block_n,
                                                                         t.block_n)]
          for c in range(t.part // t.block_k)]


def _product(a_ref, chunks, t: Tiling, item) -> jax.Array:
  """[M, block_n] fp32: the item's slice of a @ W, from its loaded chunks."""
  split = item // t.tiles
  acc = None
  for c, w in enumerate(chunks):
    a = a_ref[:, pl.ds(split * t.part + c * t.block_k, t.block_k)].astype(w.dtype)
    y = jnp.dot(a, w, preferred_element_type=jnp.float32)
    acc = y if acc is None else acc + y
  return acc


def _partials(a_ref, w_ref, p_ref, t: Tiling, programs: int, slabs=None):
  """A split-K phase: each item's fp32 product into its split's plane of p [S, M, N]."""
  for r, (item, present) in enumerate(_items(t, programs)):
    @pl.when(present)
    def _():
      chunks = slabs[r] if slabs is not None else _slab(w_ref, t, item)
      col, split = item % t.tiles, item // t.tiles
      p_ref[split, :, pl.ds(col * t.block_n, t.block_n)] = _product(a_ref, chunks, t, item)


def _round_bias(y, bias, dtype):
  """A projection as `layers.affine` rounds it: the product, then its bias, in `dtype`."""
  return (y.astype(dtype) + bias.astype(dtype)).astype(jnp.float32)


def _rows(m: int, programs: int, body):
  p = pl.program_id(0)
  for r in range(pl.cdiv(m, programs)):
    row = p + r * programs
    pl.when(row < m)(lambda row=row: body(row))


def _mod(table_ref, e0_ref, row, k):
  return table_ref[k, :].astype(jnp.float32) + e0_ref[row, k, :].astype(jnp.float32)


def _phase_norm(r, plan: Plan, eps: float):
  """2: x2 = x + cross o (its splits summed), h2 = adaLN 2 of it."""
  def body(row):
    proj = _round_bias(jnp.sum(r["p1"][:, row, :], axis=0), r["cross_o_bias"][...],
                       r["h2"].dtype)
    x2 = r["x"][row, :].astype(jnp.float32) + proj
    mean = jnp.mean(x2)
    c = x2 - mean
    n = c * jax.lax.rsqrt(jnp.mean(c * c) + eps)
    h = n * (1.0 + _mod(r["table"], r["e0"], row, 4)) + _mod(r["table"], r["e0"], row, 3)
    r["x2"][row, :] = x2
    r["h2"][row, :] = h.astype(r["h2"].dtype)
  _rows(r["x"].shape[0], plan.programs, body)


def _phase_up(r, plan: Plan, slabs=None):
  """3: f = GELU(h2 @ W_1 + b_1), whole input width per item."""
  t = plan.up
  for i, (item, present) in enumerate(_items(t, plan.programs)):
    @pl.when(present)
    def _():
      chunks = slabs[i] if slabs is not None else _slab(r["up"], t, item)
      cols = pl.ds((item % t.tiles) * t.block_n, t.block_n)
      y = _round_bias(_product(r["h2"], chunks, t, item), r["up_bias"][cols], r["f"].dtype)
      r["f"][:, cols] = layers.gelu_tanh(y).astype(r["f"].dtype)


def _phase_out(r, plan: Plan):
  """5: out = x2 + gate * FFN out (its splits summed)."""
  def body(row):
    proj = _round_bias(jnp.sum(r["p4"][:, row, :], axis=0), r["down_bias"][...],
                       r["h2"].dtype)
    r["out"][row, :] = r["x2"][row, :] + proj * _mod(r["table"], r["e0"], row, 5)
  _rows(r["x"].shape[0], plan.programs, body)


def barrier(sem_ref, target: int) -> jax.Array:
  """Wait until every program has arrived `target` times in all (the count only grows within
  a call): 1 if this program gave up after `SPIN_LIMIT` polls (wrong results, but no hung
  device), else 0."""
  plgpu.debug_barrier()  # the CTA's stores issued before its arrival (acq_rel) is seen
  plgpu.atomic_add(sem_ref, (0,), 1)

  def poll(carry):
    _, spins = carry
    return plgpu.atomic_add(sem_ref, (0,), 0), spins + 1

  seen, _ = jax.lax.while_loop(
      lambda carry: (carry[0] < target) & (carry[1] < SPIN_LIMIT), poll,
      (jnp.int32(0), jnp.int32(0)))
  plgpu.debug_barrier()
  return (seen < target).astype(jnp.int32)


def release(sem_ref, total: int):
  """Leave the semaphore as it was found, 0: the program that arrives last here (`total`
  arrivals in all, after every other program's last poll) resets it. So the semaphore is
  a zeros constant of the caller's program, handed to every call unaliased and never seen
  changed from outside (XLA runs one kernel at a time on its stream), where an aliased
  zeros buffer would cost a copy kernel a call."""
  plgpu.debug_barrier()
  last = plgpu.atomic_add(sem_ref, (0,), 1) == total - 1

  @pl.when(last)
  def _():
    plgpu.atomic_xchg(sem_ref, (0,), 0)


def semaphore() -> jax.Array:
  return jnp.zeros((1,), jnp.int32)


def _phase_merge(r, plan: Plan):
  """0 (with `Partials`): c = the cross-attention's key splits merged, as
  `decode_attention.merge` does, into [M, D] (a program per head and 8 rows)."""
  o_ref = r["o_parts"]
  b, h, j, l, k = o_ref.shape
  rb = min(l, 8)
  blocks = l // rb
  p = pl.program_id(0)
  for rnd in range(pl.cdiv(b * h * blocks, plan.programs)):
    item = p + rnd * plan.programs

    @pl.when(item < b * h * blocks)
    def _():
      bi, hi, ri = item // (h * blocks), item // blocks % h, item % blocks
      rows = pl.ds(ri * rb, rb)
      m = [r["m_parts"][bi, hi, s, rows] for s in range(j)]
      top = functools.reduce(jnp.maximum, m)
      w = [jnp.exp(m_s - top) for m_s in m]
      acc = sum(r["o_parts"][bi, hi, s, rows, :] * w_s[:, None] for s, w_s in enumerate(w))
      den = sum(r["s_parts"][bi, hi, s, rows] * w_s for s, w_s in enumerate(w))
      r["c"][pl.ds(bi * l + ri * rb, rb), pl.ds(hi * k, k)] = (
          acc / jnp.maximum(den, 1e-30)[:, None]).astype(r["c"].dtype)


Partials = decode_attention.Partials


WEIGHTS = ("e0", "table", "cross_o", "cross_o_bias", "up", "up_bias", "down", "down_bias")
SCRATCH = ("p1", "x2", "h2", "f", "p4")


def _names(merge: bool) -> tuple[tuple[str, ...], tuple[str, ...]]:
  """(inputs, scratch) of the kernel, in call order; `merge`: c comes as `Partials`."""
  c_in = ("o_parts", "m_parts", "s_parts") if merge else ("c",)
  return ("x",) + c_in + WEIGHTS, (("c",) if merge else ()) + SCRATCH


def _phases(merge: bool):
  """The phases in order: (function of the refs, plan and eps)."""
  return (((lambda r, plan, eps: _phase_merge(r, plan)),) if merge else ()) + (
      lambda r, plan, eps: _partials(r["c"], r["cross_o"], r["p1"], plan.cross_o,
                                     plan.programs, r.get("cross_o_slabs")),
      lambda r, plan, eps: _phase_norm(r, plan, eps),
      lambda r, plan, eps: _phase_up(r, plan, r.get("up_slabs")),
      lambda r, plan, eps: _partials(r["f"], r["down"], r["p4"], plan.down, plan.programs,
                                     r.get("down_slabs")),
      lambda r, plan, eps: _phase_out(r, plan),
  )


def _scratch_shapes(m: int, d: int, f: int, plan: Plan, dtype) -> dict:
  s = jax.ShapeDtypeStruct
  return {"c": s((m, d), dtype), "p1": s((plan.cross_o.splits, m, d), jnp.float32),
          "x2": s((m, d), jnp.float32), "h2": s((m, d), dtype), "f": s((m, f), dtype),
          "p4": s((plan.down.splits, m, d), jnp.float32), "out": s((m, d), jnp.float32)}


def _fused_kernel(*refs, plan: Plan, eps: float, merge: bool):
  """Every phase, a grid barrier between two. Each program loads its slabs of the cross o
  and FFN-up weights at entry, and of the FFN-down weights once the up phase has read its
  own: all in flight while the phases before run."""
  inputs, scratch = _names(merge)
  # refs: the inputs, the semaphore, then the outputs, the programs' timeouts last.
  r = dict(zip(inputs + ("sem",) + scratch + ("out", "timeouts"), refs))
  p = plan.programs
  slabs = lambda key, t: ([_slab(r[key], t, item) for item, _ in _items(t, p)]
                          if pl.cdiv(t.items, p) == 1 else None)  # a single-item share only
  r["cross_o_slabs"], r["up_slabs"] = slabs("cross_o", plan.cross_o), slabs("up", plan.up)
  phases, late = _phases(merge), jnp.int32(0)
  for i, phase in enumerate(phases):
    if i:
      late += barrier(r["sem"], i * p)
    phase(r, plan, eps)
    if phase is phases[-3]:  # the up phase: its slabs consumed, the down phase's next
      r["down_slabs"] = slabs("down", plan.down)
  release(r["sem"], len(phases) * p)
  r["timeouts"][pl.program_id(0)] = late


def _phase_kernel(*refs, phase, plan: Plan, eps: float, merge: bool):
  inputs, scratch = _names(merge)
  # refs: the inputs, the state (aliased: read through the outputs), the outputs.
  state = refs[len(inputs) + len(scratch) + 1:]
  r = dict(zip(inputs, refs)) | dict(zip(scratch + ("out",), state))
  phase(r, plan, eps)


def tail(x_MD, c, w: Weights, e0_M6D, eps: float, plan: Plan | None = None, *,
         dtype=jnp.bfloat16, fused: bool = True, interpret: bool = False):
  """`reference` as one persistent kernel (or, `fused=False`, a kernel a phase), c [M, D]
  or `Partials`: (out [M, D] fp32, barrier timeouts over the programs: 0)."""
  m, d = x_MD.shape
  f = w.up.shape[1]
  plan = plan or plan_for(d, f)
  why = supports(x_MD, w, plan)
  if why:
    raise ValueError(f"action tail: {why}")
  merge = isinstance(c, Partials)
  c_in = (c.o, c.m, c.s) if merge else (c,)
  # Vectors go in as they are (the kernel widens them): a cast here is a kernel of its own.
  args = (x_MD.astype(jnp.float32), *c_in, e0_M6D, w.table, w.cross_o.astype(dtype),
          w.cross_o_bias, w.up.astype(dtype), w.up_bias, w.down.astype(dtype), w.down_bias)
  _, scratch = _names(merge)
  shapes = [_scratch_shapes(m, d, f, plan, dtype)[k] for k in scratch + ("out",)]
  params = plgpu.CompilerParams(num_warps=plan.num_warps, num_stages=1)
  if fused:
    if interpret:
      raise ValueError("action tail: the fused kernel's spin barriers cannot run "
                       "interpreted (programs run one after another): fused=False")
    outs = pl.pallas_call(
        functools.partial(_fused_kernel, plan=plan, eps=eps, merge=merge),
        grid=(plan.programs,),
        out_shape=shapes + [jax.ShapeDtypeStruct((plan.programs,), jnp.int32)],
        name="action_tail", compiler_params=params)(*args, semaphore())
    return outs[-2], outs[-1].sum()
  state = [jnp.zeros(s.shape, s.dtype) for s in shapes]
  for i, phase in enumerate(_phases(merge)):
    state = pl.pallas_call(
        functools.partial(_phase_kernel, phase=phase, plan=plan, eps=eps, merge=merge),
        grid=(plan.programs,), out_shape=shapes,
        input_output_aliases={len(args) + k: k for k in range(len(state))},
        interpret=interpret, name=f"action_tail_{i}",
        compiler_params=params)(*args, *state)
  return state[-1], jnp.int32(0)

def apply(x_MD, c_MD, w: Weights, e0_M6D, eps: float, plan: Plan | None = None,
          dtype=jnp.bfloat16) -> jax.Array:
  """The fused kernel on CUDA, its phases interpreted elsewhere (CPU tests), `reference`
  where the shapes do not fit the tiles: out [M, D] fp32."""
  plan = plan or plan_for(x_MD.shape[1], w.up.shape[1])
  if supports(x_MD, w, plan):
    return reference(x_MD, c_MD, w, e0_M6D, eps, dtype)
  run = lambda fused: tail(x_MD, c_MD, w, e0_M6D, eps, plan, dtype=dtype, fused=fused,
                           interpret=not fused)[0]
  return jax.lax.platform_dependent(cuda=lambda: run(True), default=lambda: run(False))
