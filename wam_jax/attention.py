"""The directed group mask (DESIGN §4) and the two kernels derived from it.

The mask is defined once, between token groups. A layout is the ordered list of groups in a
sequence; both kernels are derived from (query layout, key layout):

* `dense`: one attention call with the token-level boolean mask (none where it allows every
  key). The serving prefill's choice: at batch 1 one masked cuDNN call over the 384 prefix
  tokens beats two unmasked ones and their concatenation (H100, session 44: 0.35 ms less
  kernel time a `plan`).
* `groups`: one unmasked call per run of query groups that share a key set, over the
  concatenation of the allowed key runs (A/R/C over the first 288 keys, Delta over 384,
  F over all video keys, Act over 384 video keys plus its own). No mask means the fast
  cuDNN path and no FLOPs spent on masked blocks.

Letters: B batch, L query tokens, S key tokens, H heads, K head dim.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Sequence

import numpy as np
import jax
import jax.numpy as jnp

from wam_jax import decode_attention
from wam_jax import rope as rotary

ANCHOR, RECENT, CURRENT, DELTA, FUTURE, ACTION = "A", "R", "C", "Delta", "F", "Act"
OBSERVED = (ANCHOR, RECENT, CURRENT)

# Row (query group) may attend to these key groups.
ALLOWED: dict[str, frozenset[str]] = {
    ANCHOR: frozenset(OBSERVED),
    RECENT: frozenset(OBSERVED),
    CURRENT: frozenset(OBSERVED),
    DELTA: frozenset(OBSERVED + (DELTA,)),
    FUTURE: frozenset(OBSERVED + (DELTA, FUTURE)),
    ACTION: frozenset(OBSERVED + (DELTA, ACTION)),
}

Layout = tuple[tuple[str, int], ...]  # ((group, n_tokens), ...) in sequence order


def spans(layout: Layout) -> dict[str, tuple[int, int]]:
  out, start = {}, 0
  for name, n in layout:
    if name in out:
      raise ValueError(f"group {name!r} appears twice in layout {layout}")
    out[name] = (start, start + n)
    start += n
  return out


def length(layout: Layout) -> int:
  return sum(n for _, n in layout)


@functools.lru_cache(maxsize=None)
def dense_mask(q_layout: Layout, k_layout: Layout) -> np.ndarray:
  """Token-level [Lq, Lk] boolean mask expanded from the group table."""
  q_spans, k_spans = spans(q_layout), spans(k_layout)
  mask = np.zeros((length(q_layout), length(k_layout)), bool)
  for qg, (q0, q1) in q_spans.items():
    for kg, (k0, k1) in k_spans.items():
      mask[q0:q1, k0:k1] = kg in ALLOWED[qg]
  return mask


@functools.lru_cache(maxsize=None)
def group_plan(q_layout: Layout, k_layout: Layout):
  """[((q0, q1), ((k0, k1), ...)), ...]: query runs sharing a key set, and its key runs."""
  k_spans = spans(k_layout)
  plan: list[tuple[tuple[int, int], tuple[tuple[int, int], ...]]] = []
  start = 0
  for name, n in q_layout:
    runs: list[tuple[int, int]] = []
    for kg, _ in k_layout:
      if kg in ALLOWED[name]:
        k0, k1 = k_spans[kg]
        if runs and runs[-1][1] == k0:
          runs[-1] = (runs[-1][0], k1)
        else:
          runs.append((k0, k1))
    if not runs:
      raise ValueError(f"query group {name!r} may attend to no key group of {k_layout}")
    key = tuple(runs)
    if plan and plan[-1][1] == key and plan[-1][0][1] == start:
      plan[-1] = ((plan[-1][0][0], start + n), key)
    else:
      plan.append(((start, start + n), key))
    start += n
  return tuple(plan)


_FALLBACKS: set = set()


def _fallback(q_BLHK, k_BSHK, mask, why) -> str:
  key = (q_BLHK.shape, k_BSHK.shape, mask is not None, why)
  if key not in _FALLBACKS:
    _FALLBACKS.add(key)
    logging.warning("attention q %s k %s: %s; using XLA", q_BLHK.shape, k_BSHK.shape, why)
  return "xla"


def _pallas(q_BLHK, k_BSHK, v_BSHK, kv_lengths_B=None, extra_kv=None, mask=None, rope=None,
            options=None, norms=(None, None)):
  """The decode kernel's output — the Triton kernel where the program runs on CUDA,
  interpreted elsewhere (CPU tests) — or None where it rejects the inputs (reported once).
  `options`: `decode_attention.attend`'s kernel settings (k_splits, max_block, ...);
  `norms`: its (q_norm, k_norm)."""
  options = dict(options or {}, q_norm=norms[0], k_norm=norms[1])
  extra_k = () if extra_kv is None else (extra_kv[0],)
  why = "a dense mask" if mask is not None else decode_attention.supports(
      q_BLHK, k_BSHK, *extra_k, k_splits=options.get("k_splits", 1), rope=rope is not None,
      own_norm=norms[1] is not None)
  if why:
    _fallback(decode_attention.unplane(q_BLHK), decode_attention.unplane(k_BSHK), mask,
              f"Pallas: {why}")
    return None
  run = lambda interpret: decode_attention.attend(q_BLHK, k_BSHK, v_BSHK, kv_lengths_B,
                                                  extra_kv, rope=rope, interpret=interpret,
                                                  **options)
  return jax.lax.platform_dependent(cuda=lambda: run(False), default=lambda: run(True))


def _normed(x, norm: decode_attention.RowNorm | None) -> jax.Array:
  """An operand as a plain array, normed in jnp if `norm` is given (the kernel would norm it
  on chip)."""
  x = decode_attention.unplane(x)
  return x if norm is None else norm.apply(x)


def sdpa(q_BLHK, k_BSHK, v_BSHK, mask=None, implementation: str | None = None,
         kv_lengths_B=None, decode=None, q_norm=None):
  """`jax.nn.dot_product_attention`, or the Pallas decode kernel for "pallas" (inference).

  "cudnn" and "pallas" fall back to XLA for shapes they reject. The rejection happens at
  trace time (odd sequence lengths for cuDNN, a mask or non-power-of-two tiles for Pallas),
  so the fallback costs nothing at run time; each rejected shape is reported once.
  `decode`: the Pallas kernel's settings (`decode_attention.attend` keywords). `q_norm`: q
  comes unnormed (`decode_attention.RowNorm`).
  """
  kwargs = dict(mask=mask, key_value_seq_lengths=kv_lengths_B)
  if implementation == "pallas":
    out = _pallas(q_BLHK, k_BSHK, v_BSHK, kv_lengths_B, mask=mask, options=decode,
                  norms=(q_norm, None))
    if out is not None:
      return out
    implementation = "xla"
  q_BLHK = _normed(q_BLHK, q_norm)
  if implementation == "cudnn":
    try:
      return jax.nn.dot_product_attention(q_BLHK, k_BSHK, v_BSHK, implementation="cudnn", **kwargs)
    except (ValueError, NotImplementedError, RuntimeError) as err:
      implementation = _fallback(q_BLHK, k_BSHK, mask, f"cuDNN rejected it ({err})")
  return jax.nn.dot_product_attention(q_BLHK, k_BSHK, v_BSHK, implementation=implementation,
                                      **kwargs)


def _take(x_BSHK: jax.Array, runs: Sequence[tuple[int, int]]) -> jax.Array:
  parts = [x_BSHK[:, a:b] for a, b in runs]
  return parts[0] if len(parts) == 1 else jnp.concatenate(parts, axis=1)


def directed_attention(q_BLHK: jax.Array, k_BSHK: jax.Array, v_BSHK: jax.Array,
                       q_layout: Layout, k_layout: Layout, kernel: str = "groups",
                       implementation: str | None = None) -> jax.Array:
  """Self-attention of the joint sequence under the directed group mask."""
  if q_BLHK.shape[1] != length(q_layout) or k_BSHK.shape[1] != length(k_layout):
    raise ValueError(f"q/k lengths {q_BLHK.shape[1]}/{k_BSHK.shape[1]} do not match layouts "
                     f"{q_layout} / {k_layout}")
  if kernel == "dense":  # a mask that allows every key (the action rows') is none at all
    mask = dense_mask(q_layout, k_layout)
    mask = None if mask.all() else jnp.asarray(mask)[None, None]
    return sdpa(q_BLHK, k_BSHK, v_BSHK, mask=mask, implementation=implementation)
  if kernel != "groups":
    raise ValueError(f"unknown attention kernel {kernel!r} (expected 'groups' or 'dense')")
  outs = [sdpa(q_BLHK[:, q0:q1], _take(k_BSHK, runs), _take(v_BSHK, runs),
               implementation=implementation)
          for (q0, q1), runs in group_plan(q_layout, k_layout)]
  return outs[0] if len(outs) == 1 else jnp.concatenate(outs, axis=1)


def cached_attention(q_BLHK, prefix_kv, own_kv, implementation: str | None = None, rope=None,
                     decode=None, norms=(None, None)):
  """Queries that may attend to every cached prefix key and to their own keys (the action
  rows of the action loop: ALLOWED[ACTION] covers the whole prefill layout). "pallas" reads
  both key sets where they lie — q and the own K/V may be `decode_attention.plane`s of the
  arrays that computed them; anything else attends to their concatenation.

  `rope` = (cos, sin) of the query tokens: q and the own keys are given unrotated (the
  cached keys rotated), and are rotated here — by the kernel, on chip, for "pallas".
  `norms` = (q_norm, k_norm): q and the own keys come unnormed (`decode_attention.RowNorm`)."""
  if implementation == "pallas":
    out = _pallas(q_BLHK, *prefix_kv, extra_kv=own_kv, rope=rope, options=decode, norms=norms)
    if out is not None:
      return out
    implementation = "xla"
  q_BLHK, k_own = _normed(q_BLHK, norms[0]), _normed(own_kv[0], norms[1])
  v_own = decode_attention.unplane(own_kv[1])
  if rope is not None:
    q_BLHK, k_own = (rotary.apply(x, *rope) for x in (q_BLHK, k_own))
  cat = lambda a, b: jnp.concatenate([a, b.astype(a.dtype)], axis=1)
  return sdpa(q_BLHK, cat(prefix_kv[0], k_own), cat(prefix_kv[1], v_own),
              implementation=implementation)


def cross_attention(q_BLHK, k_BSHK, v_BSHK, kv_lengths_B, implementation: str | None = None,
                    decode=None, q_norm=None):
  """Attention to a context whose first `kv_lengths_B` tokens are real (the rest padding).

  Contexts are laid out valid-first, so a length replaces a mask: cuDNN's padding-mask path,
  no [B, 1, L, S] tensor (cuDNN rejects a key mask broadcast over queries).
  """
  return sdpa(q_BLHK, k_BSHK, v_BSHK, implementation=implementation,
              kv_lengths_B=kv_lengths_B.astype(jnp.int32), decode=decode, q_norm=q_norm)


def training_layout(tokens_per_frame: int, num_future: int, horizon: int) -> Layout:
  """Joint training sequence: video stream A R C Delta F, then the action stream."""
  p = tokens_per_frame
  return ((ANCHOR, p), (RECENT, p), (CURRENT, p), (DELTA, p), (FUTURE, num_future * p),
          (ACTION, horizon))


def prefill_layout(tokens_per_frame: int) -> Layout:
  p = tokens_per_frame
  return ((ANCHOR, p), (RECENT, p), (CURRENT, p), (DELTA, p))
