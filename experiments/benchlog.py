"""One JSON line per benchmark result: printed, and appended to a log when asked."""

from __future__ import annotations

import json
import os

import jax


def emit(result: dict, out: str | None) -> dict:
  if "device" not in result:  # a bench timing another process's device names it itself
    result = dict(result, device=jax.devices()[0].device_kind)
  result = dict(result, jax=jax.__version__)
  if os.environ.get("XLA_FLAGS"):  # process-wide flags (allocator, update mode) change timings
    result["xla_flags"] = os.environ["XLA_FLAGS"]
  line = json.dumps(result)
  print(line, flush=True)
  if out:
    with open(out, "a") as fh:
      fh.write(line + "\n")
  return result
