"""The grain input pipeline: shards -> stateless mixture sampling -> windows -> batches.

Element i of a process's dataset is (step, j) = divmod(i, local_batch); its global position
is process_index * local_batch + j and its sample is `Sampler(step, pos)`, so the global
batch is the same for any process count and a restore only needs the step. The iterator
state is grain's own (also with worker processes) plus a fingerprint of the shards and the
sampling config; restoring against anything else is refused.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping, Sequence

import grain
import numpy as np

from input_pipeline import embodiments, normalization
from input_pipeline.embodiments import CATEGORIES
from input_pipeline.latents import LatentStore
from input_pipeline.sampling import DEFAULT_WEIGHTS, Sampler
from input_pipeline.shards import Shard
from input_pipeline.window import WindowConfig, extract

MAX_STEPS = 1 << 40  # the dataset is indexed by step; training stops long before


@dataclasses.dataclass(frozen=True)
class DataConfig:
  shards: tuple[str, ...]
  global_batch: int = 8
  seed: int = 0
  category_weights: Mapping[str, float] = dataclasses.field(default_factory=lambda: dict(DEFAULT_WEIGHTS))
  # Per-sample action-loss weight by category (paper: robot 1.0, UMI 0.5, ego2robot/ego 0.1).
  loss_weights: Mapping[str, float] = dataclasses.field(
      default_factory=lambda: {"robot": 1.0, "umi": 0.5, "ego2robot": 0.1, "ego": 0.1})
  episode_cap: int = 2000
  window: WindowConfig = WindowConfig()
  latents: bool = False          # read cached latents instead of decoding JPEG frames
  latent_encoder: str | None = None  # expected encoder fingerprint of the cached latents
  rtc_max_prefix: int = 0        # per-sample RTC prefix length drawn from [0, max]
  worker_count: int = 0          # grain worker processes (0: in-process)


class _Sample:
  """index -> one sample dict; picklable for grain's worker processes."""

  def __init__(self, cfg: DataConfig, shards: list[Shard], stores, stats, local: int,
               process_index: int):
    self.cfg, self.shards, self.stores, self.stats = cfg, shards, stores, stats
    self.local, self.offset = local, process_index * local
    self.sampler = Sampler([s.manifest["category"] for s in shards],
                           [s.index["num_starts"] for s in shards], cfg.seed,
                           cfg.category_weights, cfg.episode_cap)
    self.masks = []
    for s in shards:
      e = embodiments.get(s.manifest["embodiment"])
      self.masks.append((e.state_mask, e.action_mask))

  def __call__(self, i: int) -> dict:
    step, j = divmod(int(i), self.local)
    pos = self.offset + j
    d = self.sampler(step, pos)
    shard = self.shards[d.shard]
    state_mask, action_mask = self.masks[d.shard]
    out = extract(shard, d.episode, d.t, self.cfg.window,
                  self.stats[shard.manifest["embodiment"]], state_mask, action_mask,
                  self.stores[d.shard] if self.stores else None)
    cat = shard.manifest["category"]
    prefix = 0
    if self.cfg.rtc_max_prefix > 0:
      prefix = int(np.random.default_rng([self.cfg.seed, step, pos, 1]).integers(
          0, self.cfg.rtc_max_prefix + 1))
    out.update(source=np.int32(CATEGORIES.index(cat)),
               loss_weight=np.float32(self.cfg.loss_weights.get(cat, 1.0)),
               rtc_prefix=np.int32(prefix), shard=np.int32(d.shard), step=np.int64(step),
               pos=np.int32(pos))
    return out


def merged_stats(shards: Sequence[Shard]) -> dict[str, normalization.EmbodimentStats]:
  by_emb: dict[str, list[normalization.EmbodimentStats]] = {}
  for s in shards:
    for name, st in normalization.load(s.root / "stats.json").items():
      by_emb.setdefault(name, []).append(st)
  return {k: normalization.EmbodimentStats(normalization.merge([p.state for p in v]),
                                           normalization.merge([p.action for p in v]), v[0].mode)
          for k, v in by_emb.items()}


def fingerprint(cfg: DataConfig, shards: Sequence[Shard]) -> str:
  key = {"shards": [s.manifest["fingerprint"] for s in shards], "seed": cfg.seed,
         "weights": dict(cfg.category_weights), "cap": cfg.episode_cap,
         "window": dataclasses.asdict(cfg.window), "global_batch": cfg.global_batch,
         "latents": cfg.latents, "rtc": cfg.rtc_max_prefix}
  return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


class DataIterator:
  """Batches of this process's share; `get_state`/`set_state` are JSON-serialisable."""

  def __init__(self, cfg: DataConfig, process_index: int = 0, process_count: int = 1):
    if cfg.global_batch % process_count:
      raise ValueError(f"global batch {cfg.global_batch} does not split over {process_count} processes")
    self.cfg = cfg
    self.shards = [Shard.open(p) for p in cfg.shards]
    stores = ([LatentStore.open(s, cfg.latent_encoder) for s in self.shards]
              if cfg.latents else None)
    self.stats = merged_stats(self.shards)
    self.local_batch = cfg.global_batch // process_count
    self.fingerprint = fingerprint(cfg, self.shards)
    fn = _Sample(cfg, self.shards, stores, self.stats, self.local_batch, process_index)
    self.sampler = fn.sampler
    ds = grain.MapDataset.range(MAX_STEPS * self.local_batch).map(fn).batch(self.local_batch)
    ids = ds.to_iter_dataset()
    if cfg.worker_count > 0:
      ids = ids.mp_prefetch(grain.MultiprocessingOptions(num_workers=cfg.worker_count))
    self._it = iter(ids)

  def __iter__(self):
    return self

  def __next__(self) -> dict[str, np.ndarray]:
    return next(self._it)

  def get_state(self) -> dict:
    return {"grain": self._it.get_state(), "fingerprint": self.fingerprint,
            "global_batch": self.cfg.global_batch}

  def set_state(self, state: Mapping) -> None:
    if state.get("fingerprint") != self.fingerprint:
      raise ValueError(
          f"data iterator state was saved for data fingerprint {state.get('fingerprint')}, "
          f"but the shards/sampling config now give {self.fingerprint}: the manifest or the "
          "data config changed since the checkpoint; refusing to resume on different data")
    self._it.set_state(state["grain"])

  def close(self) -> None:
    close = getattr(self._it, "close", None)
    if close is not None:
      close()
