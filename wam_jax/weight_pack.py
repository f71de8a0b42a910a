"""A call's weights passed as few buffers, and taken back apart inside the program.

Before a program's first kernel the runtime handles each of its argument buffers on the
host, every call. A `plan` of the serving layout passes 1,299 weight buffers, and its first
kernel starts 3.4 ms after jax has parsed the arguments (H200 trace, session 32); with its
vectors stacked (600 buffers, `inference.Planner`'s default) 2.5 ms, and the call is 1.1-2.0
ms faster there, 2.6 ms on an H100: their count, not their bytes, is what a call pays.

`WeightPack.stack` stacks the leaves of one shape and dtype (a layer's weights repeat in
every layer) into one [n, ...] buffer each and indexes them back out along the leading axis:
a contiguous slice, which XLA fuses into a Triton GEMM's operand as well as into an
elementwise reader. It does not fuse one into a GEMM's epilogue (a bias added there), a
cuBLAS call or a custom call: there the slice is a copy kernel of its own. Deviceless H100
compile of `wam-5b-serve`'s `plan` (1,179 kernels, 612 an Euler step): 1,299 buffers -> 49,
+59 kernels and +30 a step; with the q|k|v biases and the joint q/k norm scales kept whole
(`keep`; `inference.STACK_KEEP`), 168 buffers and one kernel more than unpacked. Compiled on
an H200, though, each stacked matrix was copied out before its GEMM (180 copies a step: +7.7
ms a `plan`), so the Planner stacks only the vectors. The offsets are static, so each
layer's fusions are their own, compiled (and on a device autotuned) apart from the others:
the deviceless `plan` compile takes 65 s instead of 27 (2 cores), and on the H200 `plan`
with its vectors stacked compiled in 38-56 s instead of 24-29 (H100: 63 s, 31). Stacked
within each block instead (`groups`; the Planner's "layers"), every block reads its stacks
at the same rows, its fusions are alike again, and the deviceless compile is back to 42.7 s
(40.2 unpacked, 71.9 stacked across blocks), for 806 buffers instead of 600. Runtime row
indices would keep the layers' fusions alike, but XLA fuses no dynamic slice into a GEMM: it
copies them all out in one multi-output fusion.

`WeightPack.plan` instead keeps every weight over `max_size` elements whole and
concatenates the rest, per dtype, into one flat buffer, sliced back out at static,
64-element-aligned offsets, which XLA fuses into elementwise readers only (463 buffers,
+36 kernels and +31 a step; 989 and +86 with the biases kept whole).

Either way the Euler loop must take the weights apart inside its body (`inference`): a
slice taken before the loop and read inside it is copied out into a loop input.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Hashable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

ALIGN = 64  # elements: a slice's start stays 128-byte aligned in bf16


@dataclasses.dataclass(frozen=True)
class _Slot:
  buffer: int  # index into the packed list
  offset: int | None  # into a flat pack; None: the whole buffer or a stack's row
  shape: tuple[int, ...]
  index: int | None = None  # row of a stack


@dataclasses.dataclass(frozen=True)
class WeightPack:
  """Where each of a flat weight list's leaves lives in the packed list."""
  slots: tuple[_Slot, ...]

  @property
  def num_buffers(self) -> int:
    return 1 + max((s.buffer for s in self.slots), default=-1)

  @classmethod
  def plan(cls, leaves: Sequence, max_size: int = 1 << 16,
           keep: Sequence[bool] | None = None) -> WeightPack:
    """Leaves over `max_size` elements or marked in `keep` stay whole, in order; the rest go
    to one buffer per dtype (in first-seen order), after them."""
    keep = [False] * len(leaves) if keep is None else list(keep)
    packed = [not k and _size(x) <= max_size for x, k in zip(leaves, keep, strict=True)]
    whole = [i for i, p in enumerate(packed) if not p]
    dtypes = list(dict.fromkeys(jnp.dtype(x.dtype) for x, p in zip(leaves, packed) if p))
    slots, fill = [None] * len(leaves), dict.fromkeys(dtypes, 0)
    for j, i in enumerate(whole):
      slots[i] = _Slot(j, None, tuple(leaves[i].shape))
    for i, x in enumerate(leaves):
      if packed[i]:
        dtype = jnp.dtype(x.dtype)
        slots[i] = _Slot(len(whole) + dtypes.index(dtype), fill[dtype], tuple(x.shape))
        fill[dtype] += _padded(_size(x))
    return cls(tuple(slots))

  @classmethod
  def stack(cls, leaves: Sequence, keep: Sequence[bool] | None = None,
            groups: Sequence[Hashable] | None = None) -> WeightPack:
    """Leaves marked in `keep`, or of a shape and dtype no other leaf (of their group) has,
    stay whole, in order; the others go to one stack per (group, shape, dtype), in
    first-seen order, after them. `groups`: a label per leaf (default: one group)."""
    keep = [False] * len(leaves) if keep is None else list(keep)
    labels = [None] * len(leaves) if groups is None else list(groups)
    members_of: dict = {}
    for i, (x, k, g) in enumerate(zip(leaves, keep, labels, strict=True)):
      members_of.setdefault(("whole", i) if k else (g, tuple(x.shape), jnp.dtype(x.dtype)),
                            []).append(i)
    whole = [m[0] for m in members_of.values() if len(m) == 1]
    stacks = [m for m in members_of.values() if len(m) > 1]
    slots = [None] * len(leaves)
    for j, i in enumerate(sorted(whole)):
      slots[i] = _Slot(j, None, tuple(leaves[i].shape))
    for b, members in enumerate(stacks, start=len(whole)):
      for row, i in enumerate(members):
        slots[i] = _Slot(b, None, tuple(leaves[i].shape), row)
    return cls(tuple(slots))

  def pack(self, leaves: Sequence[jax.Array]) -> list[jax.Array]:
    """The packed list (a jitted function: inside it, or on abstract leaves via eval_shape)."""
    out: list = [None] * self.num_buffers
    parts: dict[int, list] = {}
    for slot, x in zip(self.slots, leaves, strict=True):
      if slot.index is not None:  # a stack's rows come in row order
        parts.setdefault(slot.buffer, []).append(x)
      elif slot.offset is None:
        out[slot.buffer] = x
      else:
        flat = jnp.ravel(x)  # in leaf order, as `plan` gave the offsets
        pad = _padded(flat.size) - flat.size
        parts.setdefault(slot.buffer, []).append(jnp.pad(flat, (0, pad)) if pad else flat)
    stacked = {s.buffer for s in self.slots if s.index is not None}
    for b, chunks in parts.items():
      out[b] = jnp.stack(chunks) if b in stacked else jnp.concatenate(chunks)
    return out

  def unpack(self, buffers: Sequence[jax.Array]) -> list[jax.Array]:
    """The original leaves, in order (inside the program: static slices of the packs)."""
    if len(buffers) != self.num_buffers:
      raise ValueError(f"expected {self.num_buffers} packed buffers, got {len(buffers)}")
    return [jax.lax.index_in_dim(buffers[s.buffer], s.index, keepdims=False)
            if s.index is not None else
            buffers[s.buffer] if s.offset is None else
            jax.lax.slice_in_dim(buffers[s.buffer], s.offset, s.offset + _size(s)).reshape(s.shape)
            for s in self.slots]


def _size(x) -> int:
  return int(np.prod(x.shape, dtype=np.int64))


def _padded(n: int) -> int:
  return -(-n // ALIGN) * ALIGN
