"""LeRobot datasets on local disk, format v2.1 (one file per episode) and v3.0 (packed files).

Read with pyarrow and PyAV only (the `lerobot` package pins torch and CUDA wheels). The writer
produces the same on-disk layout lerobot does: `meta/info.json` with path templates, tasks and
episode metadata (jsonl for v2.1; parquet for v3.0 with per-episode data rows and video time
ranges), `data/` parquet, `videos/` mp4 per camera.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from input_pipeline import video
from input_pipeline.episodes import EpisodeError, RawEpisode

V21_DATA = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V30_DATA = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_VIDEO = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V30_EPISODES = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"


def _column(table: pa.Table, key: str) -> np.ndarray:
  col = table.column(key).combine_chunks()
  if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type):
    flat = pc.list_flatten(col).to_numpy(zero_copy_only=False)
    return flat.reshape(len(col), -1)
  return col.to_numpy(zero_copy_only=False)


class LeRobotReader:
  """Episodes of one LeRobot dataset folder; `read(i)` returns a `RawEpisode`."""

  def __init__(self, root, name: str | None = None):
    self.root = Path(root)
    info_path = self.root / "meta" / "info.json"
    if not info_path.exists():
      raise FileNotFoundError(f"{self.root}: not a LeRobot dataset (no meta/info.json)")
    self.info = json.loads(info_path.read_text())
    self.name = name or self.root.name
    self.version = self.info.get("codebase_version", "")
    if self.version not in ("v2.0", "v2.1", "v3.0"):
      raise ValueError(f"{self.name}: LeRobot codebase_version {self.version!r} not supported "
                       "(v2.0, v2.1, v3.0)")
    self.fps = float(self.info["fps"])
    self.features = self.info["features"]
    self.video_keys = [k for k, f in self.features.items() if f.get("dtype") == "video"]
    self.episodes = self._episodes()

  # ---- metadata -------------------------------------------------------------------------
  def _episodes(self) -> list[dict]:
    if self.version == "v3.0":
      files = sorted((self.root / "meta" / "episodes").glob("*/*.parquet"))
      if not files:
        raise FileNotFoundError(f"{self.name}: no meta/episodes/*/*.parquet")
      rows = pa.concat_tables([pq.read_table(f) for f in files]).to_pylist()
      rows = [{k: v for k, v in r.items() if not k.startswith("stats/")} for r in rows]
      tasks = pq.read_table(self.root / "meta" / "tasks.parquet")
      # lerobot writes the task string as the pandas index: a "task" or unnamed index column.
      name = next((c for c in ("task", "__index_level_0__") if c in tasks.column_names), None)
      if name is None:
        raise ValueError(f"{self.name}: meta/tasks.parquet has no task column ({tasks.column_names})")
      self.tasks = dict(zip(tasks.column("task_index").to_pylist(),
                            map(str, tasks.column(name).to_pylist())))
    else:
      rows = [json.loads(l) for l in (self.root / "meta" / "episodes.jsonl").read_text().splitlines() if l.strip()]
      tasks = [json.loads(l) for l in (self.root / "meta" / "tasks.jsonl").read_text().splitlines() if l.strip()]
      self.tasks = {t["task_index"]: t["task"] for t in tasks}
    return sorted(rows, key=lambda r: r["episode_index"])

  def check_keys(self, keys: Sequence[str]) -> None:
    missing = [k for k in keys if k not in self.features]
    if missing:
      raise KeyError(f"{self.name}: features {missing} not in the dataset (has {sorted(self.features)})")

  # ---- one episode ----------------------------------------------------------------------
  @functools.lru_cache(maxsize=2)
  def _table(self, rel: str) -> pa.Table:
    return pq.read_table(self.root / rel)

  def _rows(self, meta: dict) -> pa.Table:
    ep = meta["episode_index"]
    if self.version == "v3.0":
      rel = self.info.get("data_path", V30_DATA).format(
          chunk_index=meta["data/chunk_index"], file_index=meta["data/file_index"])
      table = self._table(rel)
      return table.filter(pc.equal(table.column("episode_index"), ep))
    chunk = ep // self.info.get("chunks_size", 1000)
    rel = self.info.get("data_path", V21_DATA).format(episode_chunk=chunk, episode_index=ep)
    return pq.read_table(self.root / rel)

  def _video(self, meta: dict, key: str) -> np.ndarray:
    ep = meta["episode_index"]
    if self.version == "v3.0":
      rel = self.info.get("video_path", V30_VIDEO).format(
          video_key=key, chunk_index=meta[f"videos/{key}/chunk_index"],
          file_index=meta[f"videos/{key}/file_index"])
      start, stop = meta[f"videos/{key}/from_timestamp"], meta[f"videos/{key}/to_timestamp"]
    else:
      chunk = ep // self.info.get("chunks_size", 1000)
      rel = self.info.get("video_path", V21_VIDEO).format(
          episode_chunk=chunk, video_key=key, episode_index=ep)
      start, stop = 0.0, None
    path = self.root / rel
    if not path.exists():
      raise EpisodeError(self.name, ep, key, f"video file {rel} missing")
    try:
      return video.decode(path, start, stop, self.fps)
    except Exception as e:  # PyAV raises many types for corrupt files
      raise EpisodeError(self.name, ep, key, f"cannot decode {rel}: {e}") from e

  def read(self, i: int, state_keys: Sequence[str], action_keys: Sequence[str] = (),
           view_keys: Sequence[str] = ()) -> RawEpisode:
    meta = self.episodes[i]
    ep = meta["episode_index"]
    try:
      rows = self._rows(meta)
    except (OSError, pa.ArrowException) as e:
      raise EpisodeError(self.name, ep, "data", f"cannot read parquet: {e}") from e
    if rows.num_rows == 0:
      raise EpisodeError(self.name, ep, "data", "no rows")
    order = np.argsort(_column(rows, "frame_index"), kind="stable")
    cat = lambda keys: np.concatenate([_column(rows, k).reshape(rows.num_rows, -1)[order]
                                       for k in keys], -1).astype(np.float64)
    for k in (*state_keys, *action_keys):
      if k not in rows.column_names:
        raise EpisodeError(self.name, ep, k, "column missing from the data file")
    task_index = int(_column(rows, "task_index")[0]) if "task_index" in rows.column_names else 0
    tasks = meta.get("tasks") or [self.tasks.get(task_index, "")]
    return RawEpisode(
        dataset=self.name, index=ep, task=str(tasks[0]), fps=self.fps,
        timestamps=_column(rows, "timestamp")[order].astype(np.float64),
        state=cat(state_keys), action=cat(action_keys) if action_keys else None,
        views=lambda: {k: self._video(meta, k) for k in view_keys})
