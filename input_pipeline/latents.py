"""Per-frame canvas latents stored next to a shard, aligned with its frame records.

`write` encodes every frame's composed canvas with a frozen image encoder (the Wan2.2 VAE's
one-frame path, or any callable with that interface) in batches and stores raw [h, w, C]
arrays; `latents.json` records the encoder fingerprint, shape, dtype, coverage and file
checksums, and `LatentStore.open` refuses a store that does not match what is asked for.
This is the offline half of the feature cache: windows then read 11 latents, no JPEG.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import ml_dtypes  # noqa: F401  (registers bfloat16 with numpy)
import numpy as np
from array_record.python.array_record_module import ArrayRecordReader, ArrayRecordWriter

from input_pipeline.shards import FRAMES_PER_FILE, Shard, read_many, sha256
from input_pipeline.window import compose

MANIFEST = "latents.json"


def write(shard: Shard, encode: Callable[[np.ndarray], np.ndarray], fingerprint: str,
          batch_size: int = 16, dtype: str = "bfloat16") -> dict:
  """Encode all frames of `shard` (uint8 canvases [N, H, W, 3] -> [N, h, w, C])."""
  c = shard.manifest["canvas"]
  total = int(shard.manifest["counts"]["frames"])
  files, writer, shape, gi = [], None, None, 0
  chunks = [(e, ts[s:s + batch_size]) for e in range(shard.num_episodes)
            for ts in [np.arange(shard.index["length"][e])] for s in range(0, len(ts), batch_size)]
  for e, ts in chunks:
    recs = shard.frames(e, ts)
    z = np.asarray(encode(np.stack([compose(r, c["layout"], c["height"], c["width"]) for r in recs])))
    shape = shape or z.shape[1:]
    for zi in z.astype(dtype):
      if gi % FRAMES_PER_FILE == 0:
        if writer is not None:
          writer.close()
        files.append(f"latents-{len(files):05d}.array_record")
        writer = ArrayRecordWriter(str(shard.root / files[-1]), "group_size:1")
      writer.write(np.ascontiguousarray(zi).tobytes())
      gi += 1
  writer.close()
  meta = {"encoder": fingerprint, "shape": list(map(int, shape)), "dtype": dtype, "frames": total,
          "shard_fingerprint": shard.manifest["fingerprint"], "files":
          {f: sha256(shard.root / f) for f in files}}
  (shard.root / MANIFEST).write_text(json.dumps(meta, indent=1))
  return meta


class LatentStore:
  def __init__(self, shard: Shard, meta: dict):
    self.shard, self.meta = shard, meta
    self.dtype, self.shape = np.dtype(meta["dtype"]), tuple(meta["shape"])

  @classmethod
  def open(cls, shard: Shard, fingerprint: str | None = None) -> "LatentStore":
    path = Path(shard.root) / MANIFEST
    if not path.exists():
      raise FileNotFoundError(f"{shard.root}: no cached latents ({MANIFEST}); run the encoder first")
    meta = json.loads(path.read_text())
    problems = []
    if fingerprint is not None and meta["encoder"] != fingerprint:
      problems.append(f"encoder {meta['encoder']} != expected {fingerprint}")
    if meta["shard_fingerprint"] != shard.manifest["fingerprint"]:
      problems.append("written for a different version of the shard")
    if meta["frames"] != shard.manifest["counts"]["frames"]:
      problems.append(f"covers {meta['frames']} of {shard.manifest['counts']['frames']} frames")
    if problems:
      raise ValueError(f"{shard.root}: cached latents rejected: " + "; ".join(problems))
    return cls(shard, meta)

  def __getstate__(self):
    return {"shard": self.shard, "meta": self.meta, "dtype": self.dtype, "shape": self.shape}

  def __setstate__(self, d):
    self.__dict__.update(d)

  def read(self, ep: int, ts) -> np.ndarray:
    """float32 [n, h, w, C] for episode position `ep` at steps `ts`."""
    readers = self.__dict__.get("_readers")
    if readers is None:  # one list, assigned at once: grain's reader threads race here
      readers = self._readers = [ArrayRecordReader(str(self.shard.root / f)) for f in self.meta["files"]]
    data = read_many(readers, self.shard.index["frame_offset"][ep] + np.asarray(ts, np.int64))
    return np.stack([np.frombuffer(d, self.dtype).reshape(self.shape) for d in data]
                    ).astype(np.float32)

