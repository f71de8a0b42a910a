"""The data walk for one dataset: reader -> embodiment adapter -> curation -> canonical shard.

Every episode ends in the manifest: accepted (with its frame count) or rejected with the
field and reason. Statistics are computed over accepted episodes' valid dims and steps.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import tqdm

from input_pipeline import canvas, curation, normalization
from input_pipeline.embodiments import Embodiment
from input_pipeline.episodes import EpisodeError, check_arrays, check_views
from input_pipeline.shards import ShardWriter


def source_fingerprint(root: Path) -> str:
  """Hash of the source's metadata files: identifies the dataset version converted."""
  h = hashlib.sha256()
  paths = sorted(root.glob("meta/**/*")) if root.is_dir() else [root]
  for p in paths:
    if p.is_file():
      h.update(p.name.encode())
      h.update(p.read_bytes() if p.stat().st_size < (64 << 20) else str(p.stat().st_size).encode())
  return h.hexdigest()[:16]


def convert(reader, emb: Embodiment, out, *, height: int = 256, width: int = 384,
            layout: Sequence[canvas.Rect] | None = None,
            filters: Sequence[curation.Filter] = curation.DEFAULT, norm_mode: str = "zscore",
            jpeg_quality: int = 90, fmt: str = "lerobot", progress: bool = True) -> dict:
  layout = tuple(layout or canvas.default_layout(len(emb.views), height, width))
  if hasattr(reader, "check_keys"):
    reader.check_keys([*emb.state_keys, *emb.action_keys, *emb.views])
  writer = ShardWriter(out, jpeg_quality)
  tasks: dict[str, int] = {}
  rejected, decisions, states, actions, valids = [], [], [], [], []
  t0 = time.time()
  bar = tqdm.tqdm(range(len(reader.episodes)), desc=f"{reader.name} -> shards",
                  unit="ep", disable=not progress)
  for i in bar:
    ep_id = reader.episodes[i]["episode_index"]
    try:
      raw = reader.read(i, emb.state_keys, emb.action_keys, emb.views)
      check_arrays(raw, emb.state_dim, None if emb.derived else emb.action_dim)
      state = emb.canonical_state(raw.state)
      action, valid = emb.canonical_action(raw.action, state)
      verdict = curation.apply(filters, state, action, valid, emb.state_mask)
      if verdict is not None:
        raise EpisodeError(reader.name, ep_id, f"curation:{verdict[0]}", verdict[1])
      views = raw.views()
      check_views(raw, views, emb.views)
    except EpisodeError as e:
      rejected.append(e.record())
      decisions.append({"episode": ep_id, "accepted": False, "reason": e.reason})
      continue
    slots = [np.stack([canvas.letterbox(f, h, w) for f in views[k]])
             for k, (_, _, h, w) in zip(emb.views, layout)]
    task_index = tasks.setdefault(raw.task, len(tasks))
    writer.add(ep_id, task_index, raw.task, state, action, valid, slots)
    states.append(state)
    actions.append(action)
    valids.append(valid)
    decisions.append({"episode": ep_id, "accepted": True, "frames": raw.length})
    bar.set_postfix(frames=writer.num_frames, rejected=len(rejected))
  if not states:
    raise ValueError(f"{reader.name}: every episode was rejected: {rejected[:5]}")
  stats = normalization.EmbodimentStats(
      state=normalization.compute(np.concatenate(states), emb.state_mask),
      action=normalization.compute(np.concatenate(actions), emb.action_mask, np.concatenate(valids)),
      mode=norm_mode)
  normalization.save({emb.name: stats}, Path(out) / "stats.json")
  fps = reader.fps
  root = Path(getattr(reader, "root", getattr(reader, "path", ".")))
  manifest = {
      "dataset": {"name": reader.name, "format": fmt,
                  "version": getattr(reader, "version", ""),
                  "source_fingerprint": source_fingerprint(root)},
      "embodiment": emb.name, "category": emb.category, "fps": fps,
      "canvas": {"height": height, "width": width, "layout": [list(r) for r in layout],
                 "views": list(emb.views)},
      "counts": {"episodes": len(states), "frames": writer.num_frames,
                 "hours": round(writer.num_frames / fps / 3600, 4), "rejected": len(rejected),
                 "seen": len(reader.episodes)},
      "tasks": list(tasks), "rejected": rejected, "decisions": decisions,
      "convert_seconds": round(time.time() - t0, 2)}
  return writer.close(manifest)



def summary_rows(manifests: Sequence[dict]) -> list[tuple]:
  return [(m["dataset"]["name"], m["embodiment"], m["counts"]["episodes"], m["counts"]["frames"],
           m["counts"]["hours"], m["counts"]["rejected"]) for m in manifests]
