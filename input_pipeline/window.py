"""One training window (DESIGN §3) from a canonical shard: indices, chunk, frames, latents.

Frames: anchor x_0, recent x_max(t-32, 0), current x_t, future x_{t+4}, ..., x_{t+32}; past the
episode end the last frame repeats and the slice is flagged invalid. Actions a_t..a_{t+31}:
steps past the end (or without a valid action) are masked, not clamped.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from input_pipeline import normalization
from input_pipeline.shards import Shard, decode_jpeg


MAX_VIEWS = 3  # view flags are padded to this so embodiments with fewer views batch together


@dataclasses.dataclass(frozen=True)
class WindowConfig:
  horizon: int = 32
  num_future: int = 8
  future_stride: int = 4
  recent_offset: int = 32


def frame_indices(t: int, length: int, cfg: WindowConfig) -> tuple[np.ndarray, np.ndarray]:
  """([3 + F] frame indices, [F] future validity)."""
  fut = t + cfg.future_stride * np.arange(1, cfg.num_future + 1)
  idx = np.concatenate([[0, max(t - cfg.recent_offset, 0), t], np.minimum(fut, length - 1)])
  return idx.astype(np.int64), fut <= length - 1


def chunk(action_TC: np.ndarray, valid_T: np.ndarray, action_mask_C: np.ndarray, t: int,
          horizon: int) -> tuple[np.ndarray, np.ndarray]:
  """(actions [H, 80] with masked entries 0, mask [H, 80])."""
  steps = t + np.arange(horizon)
  inside = steps < len(action_TC)
  ok = np.zeros(horizon, bool)
  ok[inside] = valid_T[steps[inside]]
  a = np.zeros((horizon, action_TC.shape[1]), np.float32)
  a[inside] = action_TC[steps[inside]]
  mask = ok[:, None] & action_mask_C[None]
  return np.where(mask, a, 0.0).astype(np.float32), mask


def compose(rec: dict, layout, height: int, width: int) -> np.ndarray:
  """Canvas uint8 [H, W, 3] from a frame record's per-slot JPEGs (already letterboxed)."""
  out = np.zeros((height, width, 3), np.uint8)
  for jpeg, (top, left, h, w) in zip(rec["views"], layout):
    if jpeg:
      out[top:top + h, left:left + w] = decode_jpeg(jpeg)
  return out


def extract(shard: Shard, ep: int, t: int, cfg: WindowConfig,
            stats: normalization.EmbodimentStats, state_mask: np.ndarray,
            action_mask: np.ndarray, latents=None) -> dict[str, np.ndarray]:
  """Every per-sample field of the batch except source weights and RTC prefixes."""
  rec = shard.episode(ep)
  length = int(rec["length"])
  idx, future_valid = frame_indices(t, length, cfg)
  actions, mask = chunk(rec["action"], rec["action_valid"], action_mask, t, cfg.horizon)
  out = {
      "actions": normalization.normalize(actions, stats.action, stats.mode) * mask,
      "action_mask": mask,
      "state": normalization.normalize(rec["state"][t], stats.state, stats.mode) * state_mask,
      "future_valid": future_valid,
      "view_present": np.pad(np.asarray(rec["present"], bool), (0, MAX_VIEWS - len(rec["present"]))),
      "task_index": np.int32(rec["task_index"]),
      "episode": np.int32(rec["episode"]),
      "t": np.int32(t),
  }
  if latents is not None:
    z = latents.read(ep, idx)
    out["observed_latents"], out["future_latents"] = z[:3], z[3:]
  else:
    c = shard.manifest["canvas"]
    out["frames"] = np.stack([compose(r, c["layout"], c["height"], c["width"])
                              for r in shard.frames(ep, idx)])
  return out
