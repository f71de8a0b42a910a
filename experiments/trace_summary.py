"""Where device time goes: a summary of a `jax.profiler` perfetto trace.

    with jax.profiler.trace(d, create_perfetto_trace=True): ...
    summarize(find_trace(d), calls=3)

Kernel events are the complete ("X") events of the device processes (process name holding
"GPU" or "TPU"). Busy time is the union of kernel intervals, so overlapping streams are not
counted twice; the gap between busy time and the span is launch/host overhead.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os


def find_trace(log_dir: str) -> str:
  paths = sorted(glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True))
  if not paths:
    raise FileNotFoundError(f"no perfetto_trace.json.gz under {log_dir}")
  return paths[-1]


def _union_us(intervals: list[tuple[float, float]]) -> float:
  total, end = 0.0, float("-inf")
  for a, b in sorted(intervals):
    if b > end:
      total += b - max(a, end)
      end = b
  return total


def summarize(path: str, calls: int = 1, top: int = 10) -> dict:
  """Per-call kernel count, busy and span time (ms), and the top kernels by total time."""
  with gzip.open(path, "rt") as fh:
    data = json.load(fh)
  events = data["traceEvents"] if isinstance(data, dict) else data
  device_pids = {e["pid"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"
                 and any(k in e["args"].get("name", "") for k in ("GPU", "TPU"))}
  kernels = [e for e in events if e.get("ph") == "X" and e["pid"] in device_pids]
  if not kernels:
    return {"device_events": 0}
  spans = [(e["ts"], e["ts"] + e.get("dur", 0.0)) for e in kernels]
  by_name: dict[str, list[float]] = collections.defaultdict(list)
  for e in kernels:
    by_name[e["name"]].append(e.get("dur", 0.0))
  ranked = sorted(by_name.items(), key=lambda kv: -sum(kv[1]))[:top]
  span = max(b for _, b in spans) - min(a for a, _ in spans)
  return {
      "device_events": len(kernels) // calls,
      "busy_ms": round(_union_us(spans) / calls / 1e3, 3),
      "span_ms": round(span / calls / 1e3, 3),
      "top": [{"name": n[:80], "count": len(d) // calls, "ms": round(sum(d) / calls / 1e3, 3)}
              for n, d in ranked],
  }


def hlo_stats(compiled) -> dict:
  """Op counts of a compiled executable's optimized HLO: what launches, what loops. (Command
  buffers are formed after HLO, so they do not show here; the trace shows their effect.)"""
  text = compiled.as_text()
  count = lambda s: text.count(s)
  return {"fusions": count(" fusion("), "custom_calls": count(" custom-call("),
          "whiles": count(" while(")}
