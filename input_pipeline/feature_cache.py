"""Cache of frozen-encoder outputs (T5 embeddings, VLM contexts, latents, 4D descriptors).

Key (DESIGN §9): sha256 of (dataset version, episode, frame, view layout, preprocessing
version, model fingerprint). Lookup goes memory -> disk -> encoder:
* online mode: a miss encodes, inserts in memory and persists to disk in a background thread;
* offline mode: `fill` encodes everything in batches before training and writes a manifest
  (keys, coverage, shape, dtype, preprocessing, fingerprint) that `validate` checks at start.
A disk artifact whose header, shape, dtype or checksum does not match is rejected, counted
as a fallback and re-encoded, never returned. Counters feed the training metrics.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

_MAGIC = b"WAMFC1\n"


def cache_key(dataset_version: str, episode: int, frame: int, view_layout: str,
              preprocessing: str, model_fingerprint: str) -> str:
  raw = json.dumps([dataset_version, int(episode), int(frame), view_layout, preprocessing,
                    model_fingerprint])
  return hashlib.sha256(raw.encode()).hexdigest()


@dataclasses.dataclass
class Counters:
  memory_hits: int = 0
  disk_hits: int = 0
  misses: int = 0
  fallbacks: int = 0   # disk artifacts rejected (corrupt or mismatched) and re-encoded

  def as_metrics(self, prefix: str) -> dict[str, float]:
    total = max(self.memory_hits + self.disk_hits + self.misses, 1)
    return {f"{prefix}/hit_rate": (self.memory_hits + self.disk_hits) / total,
            **{f"{prefix}/{k}": float(v) for k, v in dataclasses.asdict(self).items()}}


class FeatureCache:
  """One kind of feature from one encoder: fixed shape and dtype, keyed by `cache_key`."""

  def __init__(self, root, kind: str, fingerprint: str, preprocessing: str,
               shape: Sequence[int], dtype: str, encode: Callable[[list], np.ndarray],
               memory_items: int = 4096, online: bool = True):
    self.root = Path(root) / kind
    self.kind, self.fingerprint, self.preprocessing = kind, fingerprint, preprocessing
    self.shape, self.dtype = tuple(shape), np.dtype(dtype)
    self.encode, self.online, self.memory_items = encode, online, memory_items
    self.counters = Counters()
    self._memory: OrderedDict[str, np.ndarray] = OrderedDict()
    self._lock = threading.Lock()
    self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=f"cache-{kind}")
    self._pending: list[concurrent.futures.Future] = []

  # ---- disk format: magic, JSON header line, raw array bytes ---------------------------
  def _path(self, key: str) -> Path:
    return self.root / key[:2] / f"{key}.bin"

  def _header(self, key: str, data: bytes) -> bytes:
    return json.dumps({"key": key, "fingerprint": self.fingerprint, "shape": list(self.shape),
                       "dtype": self.dtype.str, "sha256": hashlib.sha256(data).hexdigest()}).encode()

  def _write(self, key: str, value: np.ndarray) -> None:
    data = np.ascontiguousarray(value, self.dtype).tobytes()
    path = self._path(key)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}.{threading.get_ident()}")
    tmp.write_bytes(_MAGIC + self._header(key, data) + b"\n" + data)
    os.replace(tmp, path)   # atomic: a reader sees the old artifact or the whole new one

  def _read(self, key: str) -> np.ndarray | None:
    """The stored array, or None if absent; raises ValueError on a bad artifact."""
    path = self._path(key)
    try:
      raw = path.read_bytes()
    except FileNotFoundError:
      return None
    if not raw.startswith(_MAGIC):
      raise ValueError("bad magic")
    head, _, data = raw[len(_MAGIC):].partition(b"\n")
    h = json.loads(head)
    expect = {"key": key, "fingerprint": self.fingerprint, "shape": list(self.shape),
              "dtype": self.dtype.str}
    wrong = [k for k, v in expect.items() if h.get(k) != v]
    if wrong:
      raise ValueError(f"mismatched {wrong}")
    if hashlib.sha256(data).hexdigest() != h.get("sha256"):
      raise ValueError("checksum mismatch")
    return np.frombuffer(data, self.dtype).reshape(self.shape)

  # ---- lookup --------------------------------------------------------------------------
  def _remember(self, key: str, value: np.ndarray) -> None:
    with self._lock:
      self._memory[key] = value
      self._memory.move_to_end(key)
      while len(self._memory) > self.memory_items:
        self._memory.popitem(last=False)

  def get_many(self, keys: Sequence[str], items: Sequence, fill: bool = False) -> np.ndarray:
    """[n, *shape]: cached values for `keys`; misses encode `items` (aligned with keys).

    An offline cache refuses absent keys unless `fill` (its `fill` pass); corrupt ones are
    re-encoded in either mode."""
    out = np.empty((len(keys), *self.shape), self.dtype)
    todo, absent = [], []
    for i, key in enumerate(keys):
      with self._lock:
        value = self._memory.get(key)
      if value is not None:
        self.counters.memory_hits += 1
        out[i] = value
        continue
      try:
        value = self._read(key)
      except (ValueError, json.JSONDecodeError):
        self.counters.fallbacks += 1
        value = None
      else:
        if value is not None:
          self.counters.disk_hits += 1
          out[i] = value
          self._remember(key, value)
          continue
        absent.append(i)
      todo.append(i)
    if todo:
      if absent and not (self.online or fill):
        raise KeyError(f"{self.kind}: {len(absent)} keys missing from the offline cache "
                       f"{self.root} (first: {keys[absent[0]]}); run fill() first")
      self.counters.misses += len(todo)
      values = np.asarray(self.encode([items[i] for i in todo]), self.dtype)
      if values.shape != (len(todo), *self.shape):
        raise ValueError(f"{self.kind}: encoder returned {values.shape}, expected "
                         f"{(len(todo), *self.shape)}")
      for i, v in zip(todo, values):
        out[i] = v
        self._remember(keys[i], v)
        self._pending.append(self._pool.submit(self._write, keys[i], v.copy()))
    return out

  def flush(self) -> None:
    """Wait for background persistence (before a checkpoint or exit)."""
    for f in self._pending:
      f.result()
    self._pending.clear()

  # ---- offline mode --------------------------------------------------------------------
  def fill(self, keys: Sequence[str], items: Sequence, batch_size: int = 64) -> dict:
    for s in range(0, len(keys), batch_size):
      self.get_many(keys[s:s + batch_size], items[s:s + batch_size], fill=True)
    self.flush()
    manifest = {"kind": self.kind, "fingerprint": self.fingerprint,
                "preprocessing": self.preprocessing, "shape": list(self.shape),
                "dtype": self.dtype.str, "keys": sorted(set(keys))}
    (self.root / "manifest.json").write_text(json.dumps(manifest))
    return manifest

  def validate(self, keys: Sequence[str]) -> dict:
    """Start-up check of an offline cache: fingerprint, preprocessing, shape, coverage."""
    path = self.root / "manifest.json"
    if not path.exists():
      raise FileNotFoundError(f"{self.kind}: no cache manifest at {path}; run fill() first")
    m = json.loads(path.read_text())
    expect = {"fingerprint": self.fingerprint, "preprocessing": self.preprocessing,
              "shape": list(self.shape), "dtype": self.dtype.str}
    wrong = {k: (m.get(k), v) for k, v in expect.items() if m.get(k) != v}
    if wrong:
      raise ValueError(f"{self.kind}: cache at {self.root} was built differently: {wrong}")
    missing = set(keys) - set(m["keys"])
    if missing:
      raise ValueError(f"{self.kind}: cache covers {len(keys) - len(missing)}/{len(keys)} "
                       "keys needed")
    return {"coverage": 1.0, "keys": len(m["keys"])}
