"""Concurrent episodes' plans in one device call.

At batch 1 a plan is launch-bound (hundreds of small kernels an action step, RESULTS.md), so
a device call for eight rows costs little more than one for a single row: a server driving
several robots, or a farm of simulated ones in an evaluation, plans them together instead
of one after another. Greedy batching, as in LLM servers: when the device frees up, the
worker takes every request that is waiting (up to `max_batch` rows; `wait_ms` > 0 waits
that long for more), pads the rows to the next power of two, so at most log2(max_batch) + 1
programs ever compile (all in `warm_up`), plans them in one `Planner.plan` and hands each
caller its rows. No request waits for a batch to fill: at low load every plan goes alone.

A row's result does not depend on what else rides with it: noise keys and RTC prefixes are
per row (`ModelPolicy.prepare`). Its bits may: XLA may pick another GEMM tiling for another
batch size (`tests/test_serve.py` measures the difference on CPU).
"""

from __future__ import annotations

import dataclasses
import queue
import threading
import time
from concurrent.futures import Future

import jax
import jax.numpy as jnp
import numpy as np

from wam_jax import inference


@dataclasses.dataclass(frozen=True)
class Timing:
  """How a request's rows were planned: `batch` rows in the device call (padding excluded),
  `padded_to` its compiled size, `queue_ms` waiting for the device, `device_ms` the call."""
  batch: int
  padded_to: int
  queue_ms: float
  device_ms: float


@dataclasses.dataclass
class _Request:
  kwargs: dict
  rows: int
  future: Future
  queued: float


class PlanBatcher:
  """`plan(request)` from any thread, `request` being `ModelPolicy.prepare`'s keyword
  arguments for `Planner.plan`; returns (chunk rows [N, H, C] as numpy, `Timing`)."""

  def __init__(self, planner: inference.Planner, max_batch: int = 8, wait_ms: float = 0.0):
    if max_batch < 1:
      raise ValueError(f"max_batch must be >= 1, got {max_batch}")
    self.planner, self.max_batch, self.wait_s = planner, max_batch, wait_ms / 1e3
    self.sizes = sorted({min(2 ** i, max_batch) for i in range(max_batch.bit_length() + 1)})
    self.calls = self.rows = 0  # device calls made, rows planned (padding excluded)
    # Host arrays and the episodes' device arrays (keys, instruction K/V) joined and padded
    # in one dispatch; one program per padded size and tree structure.
    self._join = jax.jit(_join, static_argnums=1)
    self._queue: queue.Queue = queue.Queue()
    self._held: _Request | None = None  # taken from the queue, did not fit the last batch
    self._worker = threading.Thread(target=self._serve, name="plan-batcher", daemon=True)
    self._worker.start()

  def plan(self, request: dict) -> tuple[np.ndarray, Timing]:
    rows = len(request["prefix"])
    if not 1 <= rows <= self.max_batch:
      raise ValueError(f"a request of {rows} rows; this batcher plans 1 to {self.max_batch}")
    if not self._worker.is_alive():
      raise RuntimeError("the plan batcher is closed")
    future: Future = Future()
    self._queue.put(_Request(request, rows, future, time.perf_counter()))
    return future.result()

  def warm_up(self, request: dict) -> float:
    """Compiles every padded size with copies of a one-row `request`; seconds it took."""
    t0 = time.perf_counter()
    for size in self.sizes:
      self._run([_Request(request, 1, Future(), t0)], size)
    self.calls = self.rows = 0
    return time.perf_counter() - t0

  def close(self) -> None:
    self._queue.put(None)
    self._worker.join(timeout=60)

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()

  # ---- worker ----------------------------------------------------------------------------
  def _serve(self) -> None:
    while True:
      group = self._gather()
      if group is None:  # closed: refuse what came after the stop
        while not self._queue.empty():
          if (r := self._queue.get()) is not None:
            r.future.set_exception(RuntimeError("the plan batcher is closed"))
        return
      try:
        self._run(group, next(s for s in self.sizes if s >= sum(r.rows for r in group)))
      except BaseException as err:  # every caller in the batch sees the failure
        for r in group:
          if not r.future.done():
            r.future.set_exception(err)

  def _gather(self) -> list[_Request] | None:
    first, self._held = self._held or self._queue.get(), None
    if first is None:
      return None
    group, rows, deadline = [first], first.rows, time.perf_counter() + self.wait_s
    while rows < self.max_batch:
      left = deadline - time.perf_counter()
      try:
        nxt = self._queue.get(timeout=left) if left > 0 else self._queue.get_nowait()
      except queue.Empty:
        break
      if nxt is None:  # stop, once this batch is planned
        self._queue.put(None)
        break
      if rows + nxt.rows > self.max_batch:
        self._held = nxt  # the first of the next batch
        break
      group.append(nxt)
      rows += nxt.rows
    return group

  def _run(self, group: list[_Request], size: int) -> None:
    rows = sum(r.rows for r in group)
    start = time.perf_counter()
    single = len(group) == 1 and rows == size
    kwargs = group[0].kwargs if single else self._join([r.kwargs for r in group], size)
    chunk = np.asarray(self.planner.plan(**kwargs))
    done = time.perf_counter()
    self.calls, self.rows = self.calls + 1, self.rows + rows
    offset = 0
    for r in group:
      timing = Timing(rows, size, (start - r.queued) * 1e3, (done - start) * 1e3)
      r.future.set_result((chunk[offset:offset + r.rows], timing))
      offset += r.rows


def _join(parts: list[dict], size: int) -> dict:
  """The requests' rows concatenated, then padded to `size` with copies of the first row
  (planned and dropped: a valid input, unlike zeros, whose quaternions are degenerate)."""
  def join(*xs):
    x = jnp.concatenate(xs)
    return jnp.concatenate([x, jnp.broadcast_to(x[:1], (size - len(x), *x.shape[1:]))])
  return jax.tree.map(join, *parts)
