"""Write LeRobot datasets (v2.1 or v3.0) from in-memory episodes: parquet + real mp4 per view.

Used to export simulator demonstrations and to build test datasets. The layout follows
lerobot's own writer (path templates in info.json, `chunks_size` 1000); v3.0 packs all
episodes of a chunk into one data file and one video file per camera and records each
episode's row range and video time range in `meta/episodes`.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from input_pipeline import lerobot, video


@dataclasses.dataclass
class Episode:
  task: str
  features: Mapping[str, np.ndarray]   # name -> [T, d] float (e.g. observation.state, action)
  views: Mapping[str, np.ndarray]      # name -> uint8 [T, H, W, 3]

  @property
  def length(self) -> int:
    return len(next(iter(self.features.values())))


def _table(ep: Episode, ep_index: int, start: int, task_index: int, fps: float) -> pa.Table:
  t = ep.length
  cols = {k: pa.FixedSizeListArray.from_arrays(pa.array(np.asarray(v, np.float32).reshape(-1)),
                                                np.shape(v)[1])
          for k, v in ep.features.items()}
  cols.update(timestamp=pa.array(np.arange(t, dtype=np.float32) / fps),
              frame_index=pa.array(np.arange(t, dtype=np.int64)),
              episode_index=pa.array(np.full(t, ep_index, np.int64)),
              index=pa.array(np.arange(start, start + t, dtype=np.int64)),
              task_index=pa.array(np.full(t, task_index, np.int64)))
  return pa.table(cols)


def _features(ep: Episode, fps: float) -> dict:
  out = {k: {"dtype": "float32", "shape": [int(np.shape(v)[1])], "names": None}
         for k, v in ep.features.items()}
  for k, v in ep.views.items():
    out[k] = {"dtype": "video", "shape": list(v.shape[1:]), "names": ["height", "width", "channels"],
              "info": {"video.fps": fps, "video.codec": "h264", "video.pix_fmt": "yuv420p"}}
  for k, dt in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                ("index", "int64"), ("task_index", "int64")):
    out[k] = {"dtype": dt, "shape": [1], "names": None}
  return out


def write(root, episodes: Sequence[Episode], fps: float, version: str = "v3.0",
          robot_type: str = "unknown") -> Path:
  root = Path(root)
  if version not in ("v2.1", "v3.0"):
    raise ValueError(f"version must be 'v2.1' or 'v3.0', got {version!r}")
  if not episodes:
    raise ValueError("no episodes to write")
  (root / "meta").mkdir(parents=True, exist_ok=True)
  tasks = {t: i for i, t in enumerate(dict.fromkeys(ep.task for ep in episodes))}
  starts = np.concatenate([[0], np.cumsum([ep.length for ep in episodes])])
  info = {"codebase_version": version, "robot_type": robot_type, "fps": fps,
          "total_episodes": len(episodes), "total_frames": int(starts[-1]),
          "total_tasks": len(tasks), "chunks_size": 1000,
          "splits": {"train": f"0:{len(episodes)}"}, "features": _features(episodes[0], fps)}
  if version == "v2.1":
    info.update(data_path=lerobot.V21_DATA, video_path=lerobot.V21_VIDEO,
                total_videos=len(episodes) * len(episodes[0].views),
                total_chunks=(len(episodes) - 1) // 1000 + 1)
    with open(root / "meta" / "episodes.jsonl", "w") as fh:
      for i, ep in enumerate(episodes):
        fh.write(json.dumps({"episode_index": i, "tasks": [ep.task], "length": ep.length}) + "\n")
    with open(root / "meta" / "tasks.jsonl", "w") as fh:
      for t, i in tasks.items():
        fh.write(json.dumps({"task_index": i, "task": t}) + "\n")
    for i, ep in enumerate(episodes):
      path = root / lerobot.V21_DATA.format(episode_chunk=i // 1000, episode_index=i)
      path.parent.mkdir(parents=True, exist_ok=True)
      pq.write_table(_table(ep, i, int(starts[i]), tasks[ep.task], fps), path)
      for key, frames in ep.views.items():
        vp = root / lerobot.V21_VIDEO.format(episode_chunk=i // 1000, video_key=key, episode_index=i)
        vp.parent.mkdir(parents=True, exist_ok=True)
        video.encode(vp, frames, fps)
  else:
    info.update(data_path=lerobot.V30_DATA, video_path=lerobot.V30_VIDEO,
                data_files_size_in_mb=100, video_files_size_in_mb=500)
    data = root / lerobot.V30_DATA.format(chunk_index=0, file_index=0)
    data.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.concat_tables([_table(ep, i, int(starts[i]), tasks[ep.task], fps)
                                     for i, ep in enumerate(episodes)]), data)
    rows = [{"episode_index": i, "tasks": [ep.task], "length": ep.length,
             "data/chunk_index": 0, "data/file_index": 0,
             "dataset_from_index": int(starts[i]), "dataset_to_index": int(starts[i + 1]),
             "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
            for i, ep in enumerate(episodes)]
    for key in episodes[0].views:
      vp = root / lerobot.V30_VIDEO.format(video_key=key, chunk_index=0, file_index=0)
      vp.parent.mkdir(parents=True, exist_ok=True)
      video.encode(vp, (f for ep in episodes for f in ep.views[key]), fps)
      for i, r in enumerate(rows):
        r.update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                  f"videos/{key}/from_timestamp": float(starts[i] / fps),
                  f"videos/{key}/to_timestamp": float(starts[i + 1] / fps)})
    ep_path = root / lerobot.V30_EPISODES.format(chunk_index=0, file_index=0)
    ep_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), ep_path)
    pq.write_table(pa.table({"task_index": list(tasks.values()), "task": list(tasks)}),
                   root / "meta" / "tasks.parquet")
  (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
  return root
