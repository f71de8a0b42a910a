"""Evaluation results -> tables with 95% intervals, plots and a rerun recording.

Rows are one episode each (a dict per episode). Success rates carry Wilson score intervals
(exact enough at the 10-50 episodes a cell usually has, and never outside [0, 1]).
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

Z95 = 1.959963984540054


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
  """95% Wilson score interval of a binomial proportion."""
  if n == 0:
    return float("nan"), float("nan")
  p = successes / n
  denom = 1 + z * z / n
  centre = (p + z * z / (2 * n)) / denom
  half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
  return max(0.0, centre - half), min(1.0, centre + half)


def aggregate(rows: Sequence[dict], keys: Sequence[str]) -> list[dict]:
  """Success rate, its interval, episodes and mean continuity per group of `keys`."""
  groups: dict[tuple, list[dict]] = defaultdict(list)
  for r in rows:
    groups[tuple(r[k] for k in keys)].append(r)
  out = []
  for key, rs in sorted(groups.items(), key=lambda kv: tuple(map(str, kv[0]))):
    s, n = sum(bool(r["success"]) for r in rs), len(rs)
    lo, hi = wilson(s, n)
    cont = [r["continuity"] for r in rs if not math.isnan(r["continuity"])]
    out.append(dict(zip(keys, key), success=s / n, ci_low=lo, ci_high=hi, episodes=n,
                    steps=float(np.mean([r["steps"] for r in rs])),
                    continuity=float(np.mean(cont)) if cont else float("nan")))
  return out


def write_csv(rows: Sequence[dict], path) -> None:
  if not rows:
    return
  with open(path, "w", newline="") as fh:
    w = csv.DictWriter(fh, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)


def _pct(r: dict) -> str:
  return f"{100 * r['success']:.1f} [{100 * r['ci_low']:.0f}, {100 * r['ci_high']:.0f}]"


def markdown(rows: Sequence[dict], config_keys: Sequence[str]) -> str:
  """Per-task and per-axis tables (success % [95% CI]), like the paper's LIBERO-Plus table."""
  lines = []
  for title, col in (("task", "task"), ("perturbation axis", "axis")):
    cells = aggregate(rows, [*config_keys, col])
    total = {tuple(r[k] for k in config_keys): r for r in aggregate(rows, config_keys)}
    cols = sorted({r[col] for r in cells}, key=str)
    lines += [f"### Success rate by {title} (%, 95% Wilson interval)", "",
              "| " + " | ".join([*config_keys, *cols, "all"]) + " |",
              "|" + "---|" * (len(config_keys) + len(cols) + 1)]
    table = defaultdict(dict)
    for r in cells:
      table[tuple(r[k] for k in config_keys)][r[col]] = r
    for cfg, by_col in table.items():
      lines.append("| " + " | ".join([*map(str, cfg), *(_pct(by_col[c]) if c in by_col else "-"
                                                         for c in cols), _pct(total[cfg])]) + " |")
    lines.append("")
  return "\n".join(lines)


def plot(rows: Sequence[dict], config_keys: Sequence[str], path) -> None:
  """Success vs perturbation level, one panel per axis, one line per configuration."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  cells = aggregate(rows, [*config_keys, "axis", "level"])
  base = {tuple(r[k] for k in config_keys): r for r in cells if r["axis"] == "none"}
  axes = sorted({r["axis"] for r in cells if r["axis"] != "none"}) or ["none"]
  fig, panels = plt.subplots(1, len(axes), figsize=(3.2 * len(axes), 3), squeeze=False, sharey=True)
  for ax_name, panel in zip(axes, panels[0]):
    for cfg in sorted({tuple(r[k] for k in config_keys) for r in cells}, key=str):
      pts = sorted([r for r in cells if tuple(r[k] for k in config_keys) == cfg
                    and r["axis"] == ax_name], key=lambda r: r["level"])
      if cfg in base and ax_name != "none":
        pts = [base[cfg]] + pts
      if not pts:
        continue
      x = [0 if r["axis"] == "none" else r["level"] for r in pts]
      y = np.array([r["success"] for r in pts])
      err = np.array([[r["success"] - r["ci_low"] for r in pts], [r["ci_high"] - r["success"] for r in pts]])
      panel.errorbar(x, y, yerr=err, marker="o", capsize=3, label="/".join(map(str, cfg)))
    panel.set_title(ax_name)
    panel.set_xlabel("level")
    panel.set_ylim(-0.05, 1.05)
  panels[0][0].set_ylabel("success rate")
  panels[0][-1].legend(fontsize=6)
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


def record_rerun(episodes: Sequence[tuple[str, object]], path) -> None:
  """A .rrd with, per episode, the camera views, executed actions and every predicted chunk."""
  import rerun as rr
  Path(path).parent.mkdir(parents=True, exist_ok=True)
  rec = rr.RecordingStream("wam_jax_eval")
  rec.save(str(path))
  for name, ep in episodes:
    root = f"{name}"
    for t in range(ep.steps):
      rec.set_time("step", sequence=t)
      for v, frames in ep.views.items():
        rec.log(f"{root}/views/{v}", rr.Image(frames[t]))
      rec.log(f"{root}/executed", rr.Scalars(ep.actions[t].astype(np.float64)))
    for start, chunk in zip(ep.plan_starts, ep.chunks):
      for j, a in enumerate(chunk):
        rec.set_time("step", sequence=start + j)
        rec.log(f"{root}/predicted/plan_{start:04d}", rr.Scalars(np.asarray(a, np.float64)))
  rec.flush()
