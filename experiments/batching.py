"""Concurrent episodes' plans in one device call.

At batch 1 a plan is launch-bound (hundreds of small kernels an action step, RESULTS.md), so
a device call for eight episodes costs little more than one for a single one: a server
driving several robots, or a farm of simulated ones in an evaluation, plans them together
instead of one after another. Greedy batching, as in LLM servers: when the device frees up,
the worker takes every request that is waiting (up to `max_batch`; `wait_ms` > 0 waits that
long for more), pads the batch to the next power of two with copies of its first request,
so at most log2(max_batch) + 1 programs ever compile (all in `warm_up`: a batch of any
size then never waits on XLA), plans it in one `Planner.plan` and hands each caller its
row. No request waits for a batch to fill: at low load every plan goes alone.

The episodes' instruction K/V (189 MB an episode in bf16 at `wam-5b`: 30 layers of T5 keys
and values) are joined apart from the rest, and the join is kept while the same episodes
come in the same order, as lockstep clients send them: at 8 episodes, 1.5 GB not copied
again on every call.

A row's result does not depend on what else rides with it: noise keys and RTC prefixes are
per row (`ModelPolicy.prepare`). Its bits may: XLA may tile another batch size's GEMMs
otherwise (~2e-6 in fp32 on the CPU, `tests/test_batching.py`).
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
  """How a request was planned: `batch` requests in its device call (padding excluded),
  `padded_to` the call's compiled size, `queue_ms` waiting for the device, `device_ms` the
  call."""
  batch: int
  padded_to: int
  queue_ms: float
  device_ms: float


@dataclasses.dataclass
class _Request:
  kwargs: dict
  future: Future
  queued: float


class PlanBatcher:
  """`plan(request)` from any thread, `request` being `ModelPolicy.prepare`'s keyword
  arguments for `Planner.plan` for one episode; returns (its chunk [1, H, C] as numpy,
  `Timing`)."""

  def __init__(self, planner: inference.Planner, max_batch: int = 8, wait_ms: float = 0.0):
    if max_batch < 1:
      raise ValueError(f"max_batch must be >= 1, got {max_batch}")
    self.planner, self.max_batch, self.wait_s = planner, max_batch, wait_ms / 1e3
    self.sizes = sorted({min(2 ** i, max_batch) for i in range(max_batch.bit_length() + 1)})
    self.calls = self.rows = 0  # device calls made, requests planned (padding excluded)
    # Host arrays and the episodes' keys joined in one dispatch, their instruction K/V in
    # another (kept, `_joined_instruction`): two programs per padded size, since a batch
    # always joins `size` requests.
    self._join = jax.jit(lambda parts: jax.tree.map(lambda *x: jnp.concatenate(x), *parts))
    self._instructions: tuple = ()  # (the joined episodes' instruction dicts, their join)
    self._queue: queue.Queue = queue.Queue()
    self._worker = threading.Thread(target=self._serve, name="plan-batcher", daemon=True)
    self._worker.start()

  def plan(self, request: dict) -> tuple[np.ndarray, Timing]:
    if len(request["prefix"]) != 1:
      raise ValueError(f"a request plans one episode, this one {len(request['prefix'])}")
    if not self._worker.is_alive():
      raise RuntimeError("the plan batcher is closed")
    future: Future = Future()
    self._queue.put(_Request(request, future, time.perf_counter()))
    return future.result()

  def warm_up(self, request: dict) -> float:
    """Compiles every padded size with copies of `request`; seconds it took."""
    t0 = time.perf_counter()
    for size in self.sizes:
      self._run([_Request(request, Future(), t0)], size)
    self.calls, self.rows, self._instructions = 0, 0, ()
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
        self._run(group, next(s for s in self.sizes if s >= len(group)))
      except BaseException as err:  # every caller in the batch sees the failure
        for r in group:
          if not r.future.done():
            r.future.set_exception(err)

  def _gather(self) -> list[_Request] | None:
    first = self._queue.get()
    if first is None:
      return None
    group, deadline = [first], time.perf_counter() + self.wait_s
    while len(group) < self.max_batch:
      left = deadline - time.perf_counter()
      try:
        nxt = self._queue.get(timeout=left) if left > 0 else self._queue.get_nowait()
      except queue.Empty:
        break
      if nxt is None:  # stop, once this batch is planned
        self._queue.put(None)
        break
      group.append(nxt)
    return group

  def _run(self, group: list[_Request], size: int) -> None:
    """Plans `group` padded to `size` with copies of its first request (planned and
    dropped: a valid input, unlike zeros, whose quaternions are degenerate)."""
    start = time.perf_counter()
    parts = [r.kwargs for r in group] + [group[0].kwargs] * (size - len(group))
    kwargs = parts[0] if size == 1 else dict(
        self._join([{k: v for k, v in p.items() if k != "instruction"} for p in parts]),
        instruction=self._joined_instruction([p["instruction"] for p in parts]))
    chunk = np.asarray(self.planner.plan(**kwargs))
    done = time.perf_counter()
    self.calls, self.rows = self.calls + 1, self.rows + len(group)
    for i, r in enumerate(group):
      timing = Timing(len(group), size, (start - r.queued) * 1e3, (done - start) * 1e3)
      r.future.set_result((chunk[i:i + 1], timing))

  def _joined_instruction(self, instructions: list):
    """The rows' instruction K/V as one batch: the last join if the rows are the same
    episodes' in the same order (compared by identity: an episode keeps its dict)."""
    if instructions[0] is None:
      return None
    last = self._instructions
    if not last or len(last[0]) != len(instructions) or any(
        a is not b for a, b in zip(last[0], instructions)):
      self._instructions = (tuple(instructions), self._join(instructions))
    return self._instructions[1]
