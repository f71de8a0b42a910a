"""Canonical shards: ArrayRecord files of frame and episode records plus a manifest.

A shard folder holds
  episodes.array_record   one record per accepted episode: canonical state/action [T, 80],
                          action validity, task, frame offset (low-dim data of a window is
                          one read);
  frames-NNNNN.array_record  one record per frame: the per-view JPEGs, each already
                          letterboxed to its canvas rectangle (composing is a paste);
  index.npz               episode id, length, frame offset, task index (what the sampler needs);
  stats.json              normalisation statistics of this embodiment;
  manifest.json           dataset, embodiment, category, fps, canvas, counts, preprocessing
                          version, per-file sha256, curation decisions and rejected episodes.
ArrayRecord with group_size 1 gives O(1) random access per record (grain's native source).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import threading
from pathlib import Path

import numpy as np
import simplejpeg
from array_record.python.array_record_module import ArrayRecordReader, ArrayRecordWriter

from input_pipeline import records

FORMAT_VERSION = 1
PREPROCESSING_VERSION = "canvas-letterbox-jpeg/1"
FRAMES_PER_FILE = 20_000
_OPTIONS = "group_size:1"
_OPEN_LOCK = threading.Lock()


def sha256(path) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as fh:
    for block in iter(lambda: fh.read(1 << 20), b""):
      h.update(block)
  return h.hexdigest()


def read_many(readers: list[ArrayRecordReader], global_index) -> list[bytes]:
  """Records at global indices over files of FRAMES_PER_FILE records: one read per file."""
  g = np.asarray(global_index, np.int64)
  out: list = [None] * len(g)
  files, local = np.divmod(g, FRAMES_PER_FILE)
  for f in np.unique(files):
    sel = np.nonzero(files == f)[0]
    for j, data in zip(sel, readers[int(f)].read(local[sel].tolist())):
      out[j] = data
  return out


def encode_jpeg(img: np.ndarray, quality: int) -> bytes:
  return simplejpeg.encode_jpeg(np.ascontiguousarray(img), quality=quality, colorspace="RGB")


def decode_jpeg(data: bytes) -> np.ndarray:
  return simplejpeg.decode_jpeg(data, colorspace="RGB")


class ShardWriter:
  """Append episodes; `close(manifest_fields)` writes index, checksums and the manifest."""

  def __init__(self, out, jpeg_quality: int = 90):
    self.out = Path(out)
    self.out.mkdir(parents=True, exist_ok=True)
    for stale in self.out.glob("*.array_record"):
      stale.unlink()
    self.quality = jpeg_quality
    self.episodes = ArrayRecordWriter(str(self.out / "episodes.array_record"), _OPTIONS)
    self.frame_files: list[str] = []
    self._frames = None
    self._in_file = 0
    self.index = {"episode": [], "length": [], "frame_offset": [], "task_index": [],
                  "num_starts": []}
    self.num_frames = 0

  def _frame_writer(self) -> ArrayRecordWriter:
    if self._frames is None or self._in_file >= FRAMES_PER_FILE:
      if self._frames is not None:
        self._frames.close()
      name = f"frames-{len(self.frame_files):05d}.array_record"
      self.frame_files.append(name)
      self._frames = ArrayRecordWriter(str(self.out / name), _OPTIONS)
      self._in_file = 0
    return self._frames

  def add(self, episode: int, task_index: int, task: str, state: np.ndarray, action: np.ndarray,
          action_valid: np.ndarray, views: list[np.ndarray | None]) -> None:
    """views: per canvas slot uint8 [T, h, w, 3] already letterboxed, or None if absent."""
    t, n = len(state), int(np.sum(action_valid))
    if not np.all(action_valid[:n]):
      raise ValueError(f"episode {episode}: valid actions must be a prefix of the episode")
    for i in range(t):
      jpegs = [b"" if v is None else encode_jpeg(v[i], self.quality) for v in views]
      self._frame_writer().write(records.pack({"e": episode, "t": i, "views": jpegs}))
      self._in_file += 1
    self.episodes.write(records.pack({
        "episode": episode, "task": task, "task_index": task_index, "length": t,
        "frame_offset": self.num_frames, "state": state.astype(np.float32),
        "action": action.astype(np.float32), "action_valid": action_valid.astype(bool),
        "present": np.array([v is not None for v in views])}))
    for k, v in zip(self.index, (episode, t, self.num_frames, task_index, n)):
      self.index[k].append(v)
    self.num_frames += t

  def close(self, manifest: dict) -> dict:
    self.episodes.close()
    if self._frames is not None:
      self._frames.close()
    np.savez(self.out / "index.npz", **{k: np.asarray(v, np.int64) for k, v in self.index.items()})
    files = ["episodes.array_record", *self.frame_files, "index.npz"]
    if (self.out / "stats.json").exists():
      files.append("stats.json")
    manifest = dict(manifest, format_version=FORMAT_VERSION,
                    preprocessing_version=PREPROCESSING_VERSION, jpeg_quality=self.quality,
                    frame_files=self.frame_files,
                    files={f: {"sha256": sha256(self.out / f),
                               "bytes": (self.out / f).stat().st_size} for f in files})
    manifest["fingerprint"] = fingerprint(manifest)
    (self.out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return manifest


def fingerprint(manifest: dict) -> str:
  """Identity of a shard's content: changes whenever any file or the preprocessing does."""
  key = {k: manifest[k] for k in ("dataset", "embodiment", "preprocessing_version", "files")}
  return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


@dataclasses.dataclass
class Shard:
  """Read side of one shard folder; cheap to pickle (readers open lazily per process)."""

  root: Path
  manifest: dict
  index: dict[str, np.ndarray]

  @classmethod
  def open(cls, root, verify: bool = False) -> "Shard":
    root = Path(root)
    path = root / "manifest.json"
    if not path.exists():
      raise FileNotFoundError(f"{root}: no manifest.json (not a canonical shard)")
    manifest = json.loads(path.read_text())
    if manifest.get("format_version") != FORMAT_VERSION:
      raise ValueError(f"{root}: shard format {manifest.get('format_version')}, expected {FORMAT_VERSION}")
    for f, meta in manifest["files"].items():
      p = root / f
      if not p.exists():
        raise FileNotFoundError(f"{root}: manifest lists {f}, which is missing")
      if p.stat().st_size != meta["bytes"] or (verify and sha256(p) != meta["sha256"]):
        raise ValueError(f"{root}: {f} does not match its manifest checksum (corrupt or replaced)")
    with np.load(root / "index.npz") as z:
      index = {k: z[k] for k in z.files}
    return cls(root, manifest, index)

  def __getstate__(self):
    return {"root": self.root, "manifest": self.manifest, "index": self.index}

  def __setstate__(self, d):
    self.__dict__.update(d)

  def _readers(self):
    """Opened on first use in each process; grain's reader threads share them."""
    readers = self.__dict__.get("_open")
    if readers is None:
      with _OPEN_LOCK:
        readers = self.__dict__.get("_open")
        if readers is None:
          self._cache: dict[int, dict] = {}
          readers = self._open = (
              ArrayRecordReader(str(self.root / "episodes.array_record")),
              [ArrayRecordReader(str(self.root / f)) for f in self.manifest["frame_files"]])
    return readers

  @property
  def num_episodes(self) -> int:
    return len(self.index["episode"])

  def episode(self, i: int) -> dict:
    """Episode record i (position in this shard), memoised: windows reuse it."""
    ep, _ = self._readers()
    rec = self._cache.get(i)
    if rec is None:
      rec = records.unpack(ep.read([i])[0])
      if len(self._cache) > 256:
        self._cache = {}
      self._cache[i] = rec
    return rec

  def frames(self, i: int, ts) -> list[dict]:
    """Frame records of episode i at steps ts (one batched read per file)."""
    _, fr = self._readers()
    return [records.unpack(d) for d in
            read_many(fr, self.index["frame_offset"][i] + np.asarray(ts, np.int64))]
