"""Feature cache: memory -> disk -> encode, persistence, offline manifests, bad artifacts."""

import numpy as np
import pytest

from input_pipeline.feature_cache import FeatureCache, cache_key


class Encoder:
  def __init__(self):
    self.calls = 0

  def __call__(self, items):
    self.calls += len(items)
    return np.stack([np.full((2, 3), float(i)) for i in items]).astype(np.float32)


def make(root, enc, **kw):
  return FeatureCache(root, "t5", "enc-v1", "prep/1", (2, 3), "float32", enc, **kw)


def test_key_depends_on_every_component():
  base = ("ds@1", 3, 7, "[[0,0,64,96]]", "prep/1", "vae-a")
  keys = {cache_key(*base)}
  for i, alt in enumerate(("ds@2", 4, 8, "[[0,0,64,48]]", "prep/2", "vae-b")):
    keys.add(cache_key(*base[:i], alt, *base[i + 1:]))
  assert len(keys) == 7


def test_online_memory_disk_and_counters(tmp_path):
  enc = Encoder()
  c = make(tmp_path, enc, memory_items=2)
  keys = [f"{i:064x}" for i in range(3)]
  v = c.get_many(keys, [0, 1, 2])
  assert enc.calls == 3 and c.counters.misses == 3
  np.testing.assert_array_equal(v[:, 0, 0], [0, 1, 2])
  c.flush()
  c.get_many(keys[1:], [1, 2])                 # last two still in memory (LRU of 2)
  assert c.counters.memory_hits == 2
  fresh = make(tmp_path, enc)                  # new process: disk only
  np.testing.assert_array_equal(fresh.get_many(keys, [0, 1, 2]), v)
  assert fresh.counters.disk_hits == 3 and enc.calls == 3


def test_corrupt_or_mismatched_artifacts_are_re_encoded(tmp_path):
  enc = Encoder()
  c = make(tmp_path, enc)
  keys = [f"{i:064x}" for i in range(2)]
  c.get_many(keys, [5, 6])
  c.flush()
  p = c._path(keys[0])
  raw = bytearray(p.read_bytes())
  raw[-1] ^= 0xFF                              # flip a data byte: checksum fails
  p.write_bytes(bytes(raw))
  other = FeatureCache(tmp_path, "t5", "enc-v2", "prep/1", (2, 3), "float32", enc)
  fresh = make(tmp_path, enc)
  v = fresh.get_many(keys, [5, 6])
  np.testing.assert_array_equal(v[:, 0, 0], [5, 6])   # the correct value, re-encoded
  assert fresh.counters.fallbacks == 1 and fresh.counters.disk_hits == 1
  other.get_many(keys[1:], [6])                        # other encoder fingerprint: rejected
  assert other.counters.fallbacks == 1


def test_offline_fill_validate_and_missing_keys(tmp_path):
  enc = Encoder()
  keys = [f"{i:064x}" for i in range(5)]
  make(tmp_path, enc, online=False).fill(keys, list(range(5)), batch_size=2)
  off = make(tmp_path, enc, online=False)
  assert off.validate(keys)["keys"] == 5
  np.testing.assert_array_equal(off.get_many(keys, list(range(5)))[:, 0, 0], np.arange(5))
  with pytest.raises(ValueError, match="covers 5/6"):
    off.validate(keys + [f"{9:064x}"])
  with pytest.raises(KeyError, match="missing from the offline cache"):
    off.get_many([f"{9:064x}"], [9])
  with pytest.raises(ValueError, match="built differently"):
    FeatureCache(tmp_path, "t5", "enc-v2", "prep/1", (2, 3), "float32", enc).validate(keys)
