"""robomimic / LIBERO-style HDF5: `data/demo_N/{actions, obs/<key>}`, one file per task.

The language instruction comes from `data.attrs["problem_info"]` (LIBERO, JSON with
`language_instruction`) or is given by the caller. LIBERO renders images upside down;
`flip_views` names the views to rotate by 180 degrees on read.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np

from input_pipeline.episodes import EpisodeError, RawEpisode


class Hdf5Reader:
  def __init__(self, path, fps: float, task: str | None = None, name: str | None = None,
               flip_views: Sequence[str] = ()):
    self.path = Path(path)
    self.name = name or self.path.stem
    self.fps = float(fps)
    self.flip_views = tuple(flip_views)
    try:
      with h5py.File(self.path, "r") as f:
        if "data" not in f:
          raise ValueError(f"{self.path}: no 'data' group (not a robomimic-style file)")
        demos = list(f["data"].keys())
        attrs = dict(f["data"].attrs)
    except OSError as e:
      raise ValueError(f"{self.path}: cannot open as HDF5: {e}") from e
    num = lambda k: int(re.sub(r"\D", "", k) or 0)
    self.demos = sorted(demos, key=num)
    self.task = task or self._task(attrs)
    self.episodes = [{"episode_index": num(k), "key": k} for k in self.demos]

  def _task(self, attrs) -> str:
    info = attrs.get("problem_info")
    if info is not None:
      info = json.loads(info)
      if "language_instruction" in info:
        return str(info["language_instruction"])
    raise ValueError(f"{self.path}: no language instruction in data.attrs; pass task=")

  def read(self, i: int, state_keys: Sequence[str], action_keys: Sequence[str] = ("actions",),
           view_keys: Sequence[str] = ()) -> RawEpisode:
    key, ep = self.demos[i], self.episodes[i]["episode_index"]
    with h5py.File(self.path, "r") as f:
      g = f["data"][key]
      def get(k):
        node = g.get(k, g.get(f"obs/{k}"))
        if node is None:
          raise EpisodeError(self.name, ep, k, "dataset missing")
        x = np.asarray(node)
        return x.reshape(len(x), -1).astype(np.float64)
      try:
        state = np.concatenate([get(k) for k in state_keys], -1)
        action = np.concatenate([get(k) for k in action_keys], -1) if action_keys else None
      except ValueError as e:
        raise EpisodeError(self.name, ep, "state", f"fields of unequal length: {e}") from e
    t = len(state)

    def views():
      out = {}
      with h5py.File(self.path, "r") as f:
        obs = f["data"][key]["obs"]
        for k in view_keys:
          if k in obs:
            v = np.asarray(obs[k])
            out[k] = np.ascontiguousarray(v[:, ::-1, ::-1]) if k in self.flip_views else v
      return out

    return RawEpisode(self.name, ep, self.task, self.fps, np.arange(t) / self.fps, state,
                      action, views)
