"""A jitted function of fixed weights called through its runtime executable alone: the host
time of a control loop's call.

Through jax, every call handles every argument on the host: its signature, sharding and
device checks, then the runtime's own work a buffer. `Planner.plan` passes ~600 weight
buffers that never change between calls. On an H100 (session 43, jax 0.11.2) a no-op handed
1,299 buffers took 1.38 ms through jit and 0.78 through its runtime executable alone, and
`plan` of `wam-5b-serve` 30.86 ms against 29.99, the chunks equal bit for bit. So here
each signature of the call's other arguments (tree, shapes, dtypes, shardings) is compiled
once, its first result taken through jax and checked against the direct call's, and from
then on the executable is called directly with the weights it keeps, picked once.

Private jax API (`MeshExecutable._kept_var_idx` and `unsafe_call`,
`xla_executable.execute_sharded`, a key array's `_base_array`): where any of it is
missing, the program spans several devices or has effects, or the first direct result
differs from jax's, calls go through jax's compiled path (`DirectCall.why_not` says why).
Inputs that are not jax arrays (numpy) are put on the weights' device first.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

import jax
import numpy as np


def _signature(x) -> tuple | None:
  """What an executable was compiled for, of one leaf; None where it is no jax array. A key
  array's placement is its raw data's (its own `sharding` is derived anew on every access:
  ~10 us on the CPU, and a new object to hash)."""
  if not isinstance(x, jax.Array):
    return None
  return x.shape, x.dtype, getattr(x, "weak_type", False), _buffer(x).sharding


def _buffer(x: jax.Array) -> jax.Array:
  """The array the runtime takes: a key array's raw data (itself in a jax without
  `_base_array`, where the first direct call then fails and jax's path is kept)."""
  if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
    return getattr(x, "_base_array", x)
  return x


def _same(a, b) -> bool:
  la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
  return len(la) == len(lb) and all(
      np.array_equal(np.asarray(_buffer(x)), np.asarray(_buffer(y))) for x, y in zip(la, lb))


class DirectCall:
  """`call(weights, *args)` = `jitted(weights, *args)`; `weights` a list of arrays taken as
  fixed while the same list object is passed (assign a new list to change them: its
  programs are kept, their runners picked again)."""

  def __init__(self, jitted: Callable):
    self._jitted = jitted
    self._compiled: dict = {}  # (weights' and call's signatures) -> jax.stages.Compiled
    self._runners: dict = {}  # the same keys -> direct runner or Compiled, for these weights
    self._weights: tuple[list, int] | None = None  # the weights list, its signature's number
    self._weight_sigs: dict[tuple, int] = {}  # hashed once a list, not once a call
    self._lock = threading.Lock()
    self.why_not: str | None = None  # why the last new runner does not call directly
    self.direct_calls = 0

  @property
  def num_programs(self) -> int:
    """Programs compiled so far: one a signature (what jit's cache size would say)."""
    return len(self._compiled)

  def __call__(self, weights: Sequence[jax.Array], *args):
    flat, tree = jax.tree.flatten(args)
    sig = tuple(map(_signature, flat))
    if None in sig:  # host inputs (numpy): onto the weights' device, as jit would put them
      devices = weights[0].devices() if weights and isinstance(weights[0], jax.Array) else ()
      if len(devices) != 1:
        return self._jitted(weights, *args)
      flat = [x if s else jax.device_put(x, next(iter(devices))) for x, s in zip(flat, sig)]
      args, sig = jax.tree.unflatten(tree, flat), tuple(map(_signature, flat))
    if self._weights is None or self._weights[0] is not weights:
      wsig = tuple(map(_signature, weights))
      self._weights = (weights, self._weight_sigs.setdefault(wsig, len(self._weight_sigs)))
      self._runners = {}  # they hold the old arrays
    key = (self._weights[1], tree, sig)
    run = self._runners.get(key)
    if run is None:
      with self._lock:
        if key not in self._compiled:
          self._compiled[key] = self._jitted.lower(weights, *args).compile()
        out, self._runners[key] = self._runner(self._compiled[key], weights, args, flat)
      return out
    if isinstance(run, jax.stages.Compiled):
      return run(weights, *args)
    self.direct_calls += 1
    return run(flat)

  def _runner(self, compiled, weights, args, flat):
    """(this call's result through jax, what runs its signature from now on)."""
    out = compiled(weights, *args)
    try:
      ex = compiled._executable
      effects = ex.unsafe_call
      if effects.ordered_effects or effects.has_unordered_effects or effects.has_host_callbacks:
        self.why_not = "the program has effects or host callbacks"
        return out, compiled
      if len(ex.xla_executable.local_devices()) != 1:
        self.why_not = "the program spans several devices"
        return out, compiled
      kept, execute = sorted(ex._kept_var_idx), ex.xla_executable.execute_sharded
      out_tree = compiled.out_tree
    except AttributeError as e:  # another jax: its private names moved
      self.why_not = f"this jax has no direct path: {e}"
      return out, compiled
    n = len(weights)
    kept_w = [weights[i] for i in kept if i < n]
    rest = [i - n for i in kept if i >= n]

    def run(flat):
      outs = execute(kept_w + [_buffer(flat[i]) for i in rest])
      return jax.tree.unflatten(out_tree, [o[0] for o in
                                           outs.disassemble_into_single_device_arrays()])

    try:  # jax's call of the same arguments just ran: a failure here is the direct path's
      same = _same(run(flat), out)
    except Exception as e:  # noqa: BLE001
      self.why_not = f"the direct call failed: {type(e).__name__}: {str(e)[:200]}"
      return out, compiled
    if not same:
      self.why_not = "the direct call's result differs from jax's"
      return out, compiled
    self.why_not = None
    return out, run
