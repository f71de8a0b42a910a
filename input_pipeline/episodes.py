"""A raw episode as readers deliver it, and the checks that reject bad ones with a reason.

Readers return native arrays plus a lazy view decoder; `check` raises `EpisodeError` naming
dataset, episode and field, so a converter can record the rejection and continue.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np


class EpisodeError(ValueError):
  """A problem with one episode; `reason` is what the rejection record stores."""

  def __init__(self, dataset: str, episode: int | str, field: str, reason: str):
    self.dataset, self.episode, self.field, self.reason = dataset, episode, field, reason
    super().__init__(f"{dataset}: episode {episode}: {field}: {reason}")

  def record(self) -> dict:
    return {"episode": self.episode, "field": self.field, "reason": self.reason}


@dataclasses.dataclass
class RawEpisode:
  dataset: str
  index: int
  task: str
  fps: float
  timestamps: np.ndarray                       # [T] seconds from the episode start
  state: np.ndarray                            # [T, Ds] native
  action: np.ndarray | None                    # [T, Da] native, None where derived
  views: Callable[[], dict[str, np.ndarray]]   # lazy: view key -> uint8 [T, H, W, 3]

  @property
  def length(self) -> int:
    return len(self.timestamps)


def check_arrays(ep: RawEpisode, state_dim: int, action_dim: int | None) -> None:
  err = lambda field, reason: EpisodeError(ep.dataset, ep.index, field, reason)
  t = ep.length
  if t < 2:
    raise err("length", f"{t} frames; at least 2 are needed")
  ts = np.asarray(ep.timestamps, np.float64)
  if not np.all(np.isfinite(ts)):
    raise err("timestamp", "non-finite timestamps")
  bad = np.nonzero(np.diff(ts) <= 0)[0]
  if len(bad):
    i = int(bad[0])
    raise err("timestamp", f"not increasing at frame {i + 1} ({ts[i]:.4f} -> {ts[i + 1]:.4f})")
  for name, x, width in (("state", ep.state, state_dim), ("action", ep.action, action_dim)):
    if width is None:
      continue
    if x is None:
      raise err(name, "missing")
    if x.ndim != 2 or x.shape != (t, width):
      raise err(name, f"shape {x.shape}, expected ({t}, {width})")
    finite = np.isfinite(x)
    if not finite.all():
      f, d = map(int, np.argwhere(~finite)[0])
      raise err(name, f"non-finite value {x[f, d]} at frame {f}, dim {d}")


def check_views(ep: RawEpisode, views: dict[str, np.ndarray], required: tuple[str, ...]) -> None:
  for key in required:
    v = views.get(key)
    if v is None:
      raise EpisodeError(ep.dataset, ep.index, key, "view missing")
    if v.ndim != 4 or v.shape[-1] != 3 or v.dtype != np.uint8:
      raise EpisodeError(ep.dataset, ep.index, key, f"expected uint8 [T, H, W, 3], got {v.dtype} {v.shape}")
    if len(v) != ep.length:
      raise EpisodeError(ep.dataset, ep.index, key, f"{len(v)} video frames for {ep.length} steps")
