"""Persistent Pallas (Triton) kernels of the action loop: phases joined by grid barriers.

At 32 tokens a loop layer is launch- and ramp-bound, not byte-bound (session 33): its 20
kernels take 62 us for 70 MB (H200), each GEMM carrying 2.3-2.7 us of fixed cost and each
small kernel 1.0-1.4 us, and no kernel can load its weights before the one in front of it
ends (XLA's kernels open with `griddepcontrol.wait`). A persistent kernel runs several of
those steps as phases of one grid of `programs` (<= the SMs, so all are resident at once
and a spin barrier cannot deadlock): a phase reads what other programs wrote in the one
before, so a grid barrier (an atomic counter, spun on) separates them, and the weights,
which depend on nothing, are loaded ahead: a phase's `prefetch` runs while earlier phases
and barriers do, its loads in flight.

Measured (session 37): a barrier costs ~0.04 us (H200, 128 programs), so phases are cheap;
what limits a GEMM phase is the bytes each SM keeps in flight. A program's first slab held
whole in registers (`Tiling.stages` 1) streamed the tail's weights at 0.55 TB/s; a K loop
pipelined by Triton through shared memory (stages 4, 64 x 128 tiles: `TILING`) at 0.88,
against XLA's 0.93 for the same layer in nine kernels (H100).

`fused=False` runs each phase as a pallas_call of its own (the same code, launches instead
of barriers): how the CPU tests run it interpreted (a spin barrier deadlocks sequential
interpretation), and the GPU's control for what the barriers buy.

The building blocks here: `Tiling` (a GEMM phase cut into column tiles x K-splits, dealt
round-robin), `gemm` / `gemm_partials` / `first_slab` (a program's items of such a phase),
`rows` (a phase a row at a time), `merge` (split attention's partials merged), `barrier`,
`release` and `call` (the pallas_call(s) of a list of `Phase`s). Inference only. Letters:
M rows (batch x tokens), S K-splits, N output width.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from wam_jax import decode_attention

SPIN_LIMIT = 1 << 16  # polls of a barrier (~1 us each) before a program gives up, counted
# (block_n, block_k, stages, ahead) of the GEMM phases: the fastest tail measured (session
# 37, H100: 21.5 us a layer against 26.9 at 32 x 64 x 4 and ~34 unpipelined on an H200).
TILING = (64, 128, 4, 0)


@dataclasses.dataclass(frozen=True)
class Tiling:
  """How a GEMM phase is cut: `block_n` output columns by `splits` slices of the input
  width make its items, dealt round-robin to the programs. `stages` > 1: an item's input
  slice is a loop over `block_k` chunks, software-pipelined by Triton (`stages` loads in
  flight, through shared memory) instead of loaded whole into registers (`first_slab`);
  then `ahead` chunks of a program's first item still come into registers early, under the
  barrier before the phase, and the loop takes the rest."""

  n: int
  k: int
  block_n: int
  block_k: int
  splits: int = 1
  stages: int = 1
  ahead: int = 0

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


def tiling(n: int, k: int, programs: int, block_n: int = 32, block_k: int = 128,
           stages: int = 1, split: bool = True, ahead: int = 0) -> Tiling:
  """K-splits (powers of two) until the items reach `programs` where the widths allow; or,
  `split=False` (an epilogue that needs whole sums), narrower tiles instead, down to 16."""
  bn, bk = min(block_n, n), min(block_k, k)
  splits = 1
  while split and n // bn * splits * 2 <= programs and k % (2 * splits * bk) == 0:
    splits *= 2
  while not split and n // bn < programs and bn > 16 and n % (bn // 2) == 0:
    bn //= 2
  return Tiling(n, k, bn, bk, splits, stages, ahead)


def tiler(programs: int, block_n: int = TILING[0], block_k: int = TILING[1],
          stages: int = TILING[2], ahead: int = TILING[3]):
  """`tiling(n, k, split=...)` with a kernel plan's options bound (defaults: `TILING`)."""
  return functools.partial(tiling, programs=programs, block_n=block_n, block_k=block_k,
                           stages=stages, ahead=ahead)


@dataclasses.dataclass(frozen=True)
class Plan:
  """A kernel's grid: `programs`, its warps, and how many programs an SM may hold (all must
  be resident: `call`). A kernel's plan adds its GEMM phases' `Tiling`s as fields."""

  programs: int
  num_warps: int = dataclasses.field(default=4, kw_only=True)
  per_sm: int = dataclasses.field(default=1, kw_only=True)

  @property
  def num_stages(self) -> int:
    """The kernel's Triton `num_stages`: one setting for all its loops."""
    return max(t.stages for t in (getattr(self, f.name) for f in dataclasses.fields(self))
               if isinstance(t, Tiling))


def items(count: int, programs: int) -> list[tuple[jax.Array, jax.Array]]:
  """This program's items of `count`, dealt round-robin: (item, present) a round."""
  p = pl.program_id(0)
  return [(p + r * programs, p + r * programs < count) for r in range(pl.cdiv(count, programs))]


def slab(w_ref, t: Tiling, item, chunks: int | None = None) -> list[jax.Array]:
  """An item's weights, [block_k, block_n] chunks along its input slice (loads issued now):
  all, or the first `chunks`."""
  col, split = item % t.tiles, item // t.tiles
  count = t.part // t.block_k if chunks is None else min(chunks, t.part // t.block_k)
  return [w_ref[pl.ds(split * t.part + c * t.block_k, t.block_k),
                pl.ds(col * t.block_n, t.block_n)] for c in range(count)]


def first_slab(w_ref, t: Tiling, programs: int) -> list[jax.Array] | None:
  """A `Phase.prefetch`: this program's first slab of `t` (more would not fit in registers;
  the later rounds' loads stay in the phase). A program without an item loads the last
  one's, never used: no load past the weights. Pipelined, its first `ahead` chunks (None
  if none)."""
  if t.stages > 1 and not t.ahead:
    return None
  item, _ = items(t.items, programs)[0]
  return slab(w_ref, t, jnp.minimum(item, t.items - 1), t.ahead if t.stages > 1 else None)


def product(a_ref, chunks, t: Tiling, item) -> jax.Array:
  """[M, block_n] fp32: the item's slice of a @ W from its loaded chunks (a cast to W's
  dtype on chip)."""
  split = item // t.tiles
  acc = None
  for c, w in enumerate(chunks):
    a = a_ref[:, pl.ds(split * t.part + c * t.block_k, t.block_k)].astype(w.dtype)
    y = jnp.dot(a, w, preferred_element_type=jnp.float32)
    acc = y if acc is None else acc + y
  return acc


def pipelined_product(a_ref, w_ref, t: Tiling, item, loaded=()) -> jax.Array:
  """`product` as a loop over the chunks, its loads left to Triton's pipeliner; the first
  `len(loaded)` chunks from `loaded`."""
  col, split = item % t.tiles, item // t.tiles

  def step(c, acc_MN):
    k = pl.multiple_of(split * t.part + c * t.block_k, t.block_k)
    w = w_ref[pl.ds(k, t.block_k), pl.ds(pl.multiple_of(col * t.block_n, t.block_n),
                                         t.block_n)]
    a = a_ref[:, pl.ds(k, t.block_k)].astype(w.dtype)
    return acc_MN + jnp.dot(a, w, preferred_element_type=jnp.float32)
  acc = (product(a_ref, loaded, t, item) if loaded
         else jnp.zeros((a_ref.shape[0], t.block_n), jnp.float32))
  return jax.lax.fori_loop(len(loaded), t.part // t.block_k, step, acc)


def gemm(a_ref, w_ref, t: Tiling, programs: int, epilogue, prefetched=None,
         partial: bool = False):
  """A GEMM phase: `epilogue(item, col, split, acc [M, block_n] fp32)` for each item, the
  first from its `first_slab` where `prefetched`. `acc` is a whole sum unless `partial`."""
  if t.splits > 1 and not partial:
    raise ValueError(f"a GEMM phase of {t.k} -> {t.n} split {t.splits} ways hands its "
                     "epilogue partial sums: build its tiling with split=False")
  for r, (item, present) in enumerate(items(t.items, programs)):
    @pl.when(present)
    def _():
      first = prefetched if r == 0 and prefetched is not None else None
      if t.stages > 1:
        acc = pipelined_product(a_ref, w_ref, t, item, first or ())
      else:
        acc = product(a_ref, first or slab(w_ref, t, item), t, item)
      epilogue(item, item % t.tiles, item // t.tiles, acc)


def gemm_partials(a_ref, w_ref, p_ref, t: Tiling, programs: int, prefetched=None):
  """A split-K GEMM phase: each item's fp32 product into its split's plane of p [S, M, N]."""
  def store(item, col, split, acc):
    p_ref[split, :, pl.ds(col * t.block_n, t.block_n)] = acc
  gemm(a_ref, w_ref, t, programs, store, prefetched, partial=True)


def modulation(r, row, k) -> jax.Array:
  """Row `k` of the adaLN modulation for token `row`, fp32: the layer's table (`r["table"]`
  [6, D]) plus the time projection's (`r["e0"]` [M, 6, D])."""
  return r["table"][k, :].astype(jnp.float32) + r["e0"][row, k, :].astype(jnp.float32)


def round_bias(y, bias, dtype) -> jax.Array:
  """A product as `layers.affine` rounds it: to `dtype`, then its bias added in `dtype`;
  returned in fp32."""
  return (y.astype(dtype) + bias.astype(dtype)).astype(jnp.float32)


def projection(p_ref, bias_ref, row, dtype) -> jax.Array:
  """A split-K projection's row: the splits' sum, `round_bias`ed."""
  return round_bias(jnp.sum(p_ref[:, row, :], axis=0), bias_ref[...], dtype)


def rows(m: int, programs: int, body):
  """A row phase: `body(row)` for each of m rows, a program a row."""
  for row, present in items(m, programs):
    pl.when(present)(lambda row=row: body(row))


def merge(o_ref, m_ref, s_ref, out_ref, programs: int):
  """Split attention's partials (o [B, H, J, L, K] unnormalised, m and s [B, H, J, L]) into
  out [B * L, H * K] as `decode_attention.merge` does: a program per head and 8 rows."""
  b, h, j, l, k = o_ref.shape
  rb = min(l, 8)
  blocks = l // rb
  for item, present in items(b * h * blocks, programs):
    @pl.when(present)
    def _():
      bi, hi, ri = item // (h * blocks), item // blocks % h, item % blocks
      sl = pl.ds(ri * rb, rb)
      m = [m_ref[bi, hi, s, sl] for s in range(j)]
      top = functools.reduce(jnp.maximum, m)
      w = [jnp.exp(m_s - top) for m_s in m]
      acc = sum(o_ref[bi, hi, s, sl, :] * w_s[:, None] for s, w_s in enumerate(w))
      den = sum(s_ref[bi, hi, s, sl] * w_s for s, w_s in enumerate(w))
      out_ref[pl.ds(bi * l + ri * rb, rb), pl.ds(hi * k, k)] = (
          acc / jnp.maximum(den, 1e-30)[:, None]).astype(out_ref.dtype)


def attention_input(name: str, x, rows: int, dtype):
  """An attention output as kernel inputs: split partials
  (`decode_attention.Partials`) as their three arrays, with a first phase to merge them
  into the scratch output `name` [rows, H * K] (`merge_phase`), or the array itself as
  input `name`. -> (inputs, scratch outputs, merged in the kernel)."""
  if not isinstance(x, decode_attention.Partials):
    return {name: x}, {}, False
  width = x.o.shape[1] * x.o.shape[-1]
  return (dict(o_parts=x.o, m_parts=x.m, s_parts=x.s),
          {name: jax.ShapeDtypeStruct((rows, width), dtype)}, True)


def merge_phase(name: str, programs: int) -> Phase:
  return Phase(lambda r: merge(r["o_parts"], r["m_parts"], r["s_parts"], r[name], programs),
               name="merge")


def on_device(run):
  """`run(fused=True)` on CUDA, `run(fused=False)` elsewhere (its phases interpreted: CPU
  tests)."""
  return jax.lax.platform_dependent(cuda=lambda: run(True), default=lambda: run(False))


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


@dataclasses.dataclass(frozen=True)
class Packed:
  """A vector (or small table) at a static offset of a flat fp32 buffer holding a layer's
  kernel vectors (`blocks.DiTBlock.packed_vectors`). Handed to `call`, the buffer goes in
  once for all of them: as inputs of their own they were 9 of a call's buffers a layer,
  269 a `plan` and ~1 ms of host time (3.7 us a buffer, H100, session 32). `dtype`: the
  vector's own, restored on every read (fp32 holds bf16 exactly)."""

  flat: jax.Array
  offset: int
  shape: tuple[int, ...]
  dtype: jnp.dtype

  @property
  def size(self) -> int:
    return math.prod(self.shape)

  def value(self) -> jax.Array:
    """The vector in XLA (a static slice: fused into its readers)."""
    part = jax.lax.slice_in_dim(self.flat, self.offset, self.offset + self.size)
    return part.reshape(self.shape).astype(self.dtype)


def value(x) -> jax.Array:
  """An array as it is, a `Packed` vector's value."""
  return x.value() if isinstance(x, Packed) else x


def values(weights):
  """A kernel's `Weights` (a dataclass) with every `Packed` field as its value: for XLA."""
  return dataclasses.replace(weights, **{f.name: value(getattr(weights, f.name))
                                         for f in dataclasses.fields(weights)})


class _View:
  """A `Packed` vector inside a kernel: read as its own ref would be, [...], [cols] ([N]) or
  [k, cols] ([T, N]), cols `pl.ds` or `:`."""

  def __init__(self, ref, offset: int, shape: tuple[int, ...], dtype):
    self.ref, self.offset, self.shape, self.dtype = ref, offset, shape, dtype

  def __getitem__(self, idx):
    idx = idx if isinstance(idx, tuple) else (idx,)
    idx = () if idx == (Ellipsis,) else idx
    if len(self.shape) == 1 and len(idx) <= 1:
      row, cols = 0, idx[0] if idx else slice(None)
    elif len(self.shape) == 2 and len(idx) in (1, 2):
      row, cols = idx[0], idx[1] if len(idx) == 2 else slice(None)
    else:
      raise ValueError(f"a packed {self.shape} read as {idx}: a vector, or a table a row at "
                       "a time")
    if isinstance(cols, slice):
      if cols != slice(None):
        raise ValueError(f"a packed vector's columns as {cols}: use pl.ds")
      cols = pl.ds(0, self.shape[-1])
    start = self.offset + row * self.shape[-1] + cols.start
    return self.ref[pl.ds(start, cols.size)].astype(self.dtype)


def _packed_inputs(inputs: Mapping[str, object]):
  """(arrays by input name, with each distinct `Packed` buffer once; views: (name, buffer
  name, offset, shape, dtype) a vector)."""
  arrays, views, flats = {}, [], {}
  for name, x in inputs.items():
    if not isinstance(x, Packed):
      arrays[name] = x
      continue
    key = flats.setdefault(id(x.flat), f"packed{len(flats)}")
    arrays.setdefault(key, x.flat)
    views.append((name, key, x.offset, x.shape, jnp.dtype(x.dtype)))
  return arrays, tuple(views)


def _with_views(r: dict, views) -> dict:
  for name, key, offset, shape, dtype in views:
    r[name] = _View(r[key], offset, shape, dtype)
  return r


@dataclasses.dataclass(frozen=True)
class Phase:
  """`run(r)` writes its outputs through the refs `r` (a dict by name). `prefetch(r)` (weight
  loads only), in the fused kernel, runs after phase `prefetch_after` (-1: at entry), and
  with the phases apart at the start of its own phase's kernel; its results are `r[name]`
  when `run` runs (None: no prefetch)."""

  run: Callable[[dict], None]
  prefetch: Callable[[dict], object] | None = None
  prefetch_after: int = -1
  name: str = ""


def _fused_kernel(*refs, phases, inputs, views, outputs, programs):
  r = _with_views(dict(zip(inputs + ("sem",) + outputs + ("timeouts",), refs)), views)
  ahead = {i: [ph for ph in phases if ph.prefetch and ph.prefetch_after == i]
           for i in range(-1, len(phases))}
  for ph in ahead[-1]:
    r[ph.name] = ph.prefetch(r)
  late = jnp.int32(0)
  for i, ph in enumerate(phases):
    if i:
      late += barrier(r["sem"], i * programs)
    ph.run(r)
    for later in ahead[i]:
      r[later.name] = later.prefetch(r)
  release(r["sem"], len(phases) * programs)
  r["timeouts"][pl.program_id(0)] = late


def _phase_kernel(*refs, phase, inputs, views, outputs):
  # refs: the inputs, the state (aliased: read through the outputs), the outputs.
  r = dict(zip(inputs, refs)) | dict(zip(outputs, refs[len(inputs) + len(outputs):]))
  r = _with_views(r, views)
  if phase.prefetch:  # the same loads as fused, so interpreted tests read them too
    r[phase.name] = phase.prefetch(r)
  phase.run(r)


def call(phases: list[Phase], inputs: Mapping[str, jax.Array | Packed],
         outputs: Mapping[str, jax.ShapeDtypeStruct], plan: Plan, *, name: str,
         fused: bool = True, interpret: bool = False):
  """Run `phases` over `inputs` on `plan`'s grid, writing `outputs` (scratch among them):
  (outputs by name, barrier timeouts summed over the programs: 0; always 0 unfused).
  `plan.per_sm` > 1 lets programs exceed the SMs, trusting each SM to hold that many at
  once (its shared memory and registers must allow it; if not, the barriers time out and
  say so)."""
  programs, per_sm = plan.programs, plan.per_sm
  inputs, views = _packed_inputs(inputs)
  in_names, out_names = tuple(inputs), tuple(outputs)
  shapes = list(outputs.values())
  params = plgpu.CompilerParams(num_warps=plan.num_warps, num_stages=plan.num_stages)
  if fused:
    if interpret:
      raise ValueError(f"{name}: the fused kernel's spin barriers cannot run interpreted "
                       "(programs run one after another): fused=False")
    device = jax.devices()[0]
    sms = getattr(device, "core_count", None) if device.platform == "gpu" else None
    if sms is not None and programs > sms * per_sm:
      raise ValueError(f"{name}: {programs} programs on a {device.device_kind} of {sms} SMs "
                       f"({per_sm} an SM): not all resident at once, its grid barriers would "
                       "never open (set action_tail_programs <= the SMs x action_tail_per_sm)")
    outs = pl.pallas_call(
        functools.partial(_fused_kernel, phases=tuple(phases), inputs=in_names, views=views,
                          outputs=out_names, programs=programs),
        grid=(programs,), out_shape=shapes + [jax.ShapeDtypeStruct((programs,), jnp.int32)],
        name=name, compiler_params=params)(*inputs.values(), semaphore())
    return dict(zip(out_names, outs[:-1])), outs[-1].sum()
  state = [jnp.zeros(s.shape, s.dtype) for s in shapes]
  n_in = len(in_names)
  for i, ph in enumerate(phases):
    state = pl.pallas_call(
        functools.partial(_phase_kernel, phase=ph, inputs=in_names, views=views,
                          outputs=out_names),
        grid=(programs,), out_shape=shapes,
        input_output_aliases={n_in + k: k for k in range(len(state))},
        interpret=interpret, name=f"{name}_{i}", compiler_params=params)(
            *inputs.values(), *state)
  return dict(zip(out_names, state)), jnp.int32(0)
