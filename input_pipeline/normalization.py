"""Per-embodiment normalisation statistics over valid dims (DESIGN §2) and their two modes.

`zscore`: (x - mean) / std. `minmax`: q01 -> -1, q99 -> +1 (robust to outliers, not clipped, so
it stays invertible). Masked dims are 0 on the way in and on the way out. Statistics are
computed over every valid frame when they fit `max_frames`, else over an evenly strided
subset (deterministic), and travel with shards and checkpoints as JSON.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping

import numpy as np

from input_pipeline import canonical

MODES = ("zscore", "minmax")
EPS = 1e-6
_FIELDS = ("mean", "std", "q01", "q99", "min", "max")


@dataclasses.dataclass(frozen=True)
class Stats:
  """Statistics of one [*, 80] quantity; entries of masked dims are 0 (std 1)."""

  mask: np.ndarray
  mean: np.ndarray
  std: np.ndarray
  q01: np.ndarray
  q99: np.ndarray
  min: np.ndarray
  max: np.ndarray
  count: int

  def to_json(self) -> dict:
    return {"mask": self.mask.astype(int).tolist(), "count": int(self.count),
            **{k: np.asarray(getattr(self, k), np.float64).tolist() for k in _FIELDS}}

  @classmethod
  def from_json(cls, d: Mapping) -> "Stats":
    missing = [k for k in ("mask", "count", *_FIELDS) if k not in d]
    if missing:
      raise ValueError(f"normalisation stats lack fields {missing}")
    return cls(mask=np.asarray(d["mask"], bool), count=int(d["count"]),
               **{k: np.asarray(d[k], np.float32) for k in _FIELDS})


def compute(x_ND: np.ndarray, mask_D: np.ndarray, valid_N: np.ndarray | None = None,
            max_frames: int = 2_000_000) -> Stats:
  x = np.asarray(x_ND, np.float64)
  if valid_N is not None:
    x = x[np.asarray(valid_N, bool)]
  if len(x) == 0:
    raise ValueError("cannot compute normalisation statistics from zero valid frames")
  if len(x) > max_frames:
    x = x[np.linspace(0, len(x) - 1, max_frames).astype(np.int64)]
  m = np.asarray(mask_D, bool)
  out = {k: np.zeros(canonical.DIM) for k in _FIELDS}
  out["std"][:] = 1.0
  v = x[:, m]
  out["mean"][m], out["std"][m] = v.mean(0), np.maximum(v.std(0), EPS)
  out["q01"][m], out["q99"][m] = np.quantile(v, 0.01, 0), np.quantile(v, 0.99, 0)
  out["min"][m], out["max"][m] = v.min(0), v.max(0)
  return Stats(mask=m, count=len(x), **{k: v.astype(np.float32) for k, v in out.items()})


def _scale_shift(s: Stats, mode: str) -> tuple[np.ndarray, np.ndarray]:
  if mode == "zscore":
    return s.std, s.mean
  if mode == "minmax":
    half = np.maximum((s.q99 - s.q01) / 2, EPS)
    return np.where(s.mask, half, 1.0), (s.q99 + s.q01) / 2
  raise ValueError(f"normalisation mode must be one of {MODES}, got {mode!r}")


def normalize(x: np.ndarray, s: Stats, mode: str) -> np.ndarray:
  scale, shift = _scale_shift(s, mode)
  return np.where(s.mask, (x - shift) / scale, 0.0).astype(np.float32)


def unnormalize(y: np.ndarray, s: Stats, mode: str) -> np.ndarray:
  scale, shift = _scale_shift(s, mode)
  return np.where(s.mask, y * scale + shift, 0.0).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class EmbodimentStats:
  state: Stats
  action: Stats
  mode: str = "zscore"

  def to_json(self) -> dict:
    return {"mode": self.mode, "state": self.state.to_json(), "action": self.action.to_json()}

  @classmethod
  def from_json(cls, d: Mapping) -> "EmbodimentStats":
    return cls(state=Stats.from_json(d["state"]), action=Stats.from_json(d["action"]),
               mode=d.get("mode", "zscore"))


def save(table: Mapping[str, EmbodimentStats], path) -> None:
  with open(path, "w") as fh:
    json.dump({k: v.to_json() for k, v in sorted(table.items())}, fh, indent=1)


def load(path) -> dict[str, EmbodimentStats]:
  with open(path) as fh:
    return {k: EmbodimentStats.from_json(v) for k, v in json.load(fh).items()}


def merge(parts: list[Stats]) -> Stats:
  """Combine statistics of disjoint frame sets (several shards of one embodiment).

  mean, std, min, max are exact; q01/q99 are count-weighted averages (exact quantiles would
  need the frames again) — close when the shards come from one distribution.
  """
  if len(parts) == 1:
    return parts[0]
  if any(not np.array_equal(p.mask, parts[0].mask) for p in parts):
    raise ValueError("cannot merge statistics with different masks (different embodiments?)")
  n = np.array([p.count for p in parts], np.float64)
  w = (n / n.sum())[:, None]
  mean = np.sum(w * [p.mean for p in parts], 0)
  second = np.sum(w * [np.square(p.std) + np.square(p.mean) for p in parts], 0)
  std = np.where(parts[0].mask, np.sqrt(np.maximum(second - mean ** 2, EPS ** 2)), 1.0)
  f32 = lambda x: np.asarray(x, np.float32)
  return Stats(mask=parts[0].mask, count=int(n.sum()), mean=f32(mean), std=f32(std),
               q01=f32(np.sum(w * [p.q01 for p in parts], 0)),
               q99=f32(np.sum(w * [p.q99 for p in parts], 0)),
               min=f32(np.min([p.min for p in parts], 0)), max=f32(np.max([p.max for p in parts], 0)))
