"""Pipeline batches (cached latents) + cached contexts -> the model's batch (wam_jax.batch.spec).

T5 embeddings are cached per instruction, VLM contexts per (shard version, episode, frame,
view layout), 4D teacher descriptors per (shard version, episode, t): all through
`FeatureCache`, so each encoder runs once per key. As in the paper's phase 2, only one sample
in `descriptor_every` (by global position in the batch) carries a descriptor; the others
have `descriptor_valid` False and L_4D ignores them. 0 disables descriptors.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from input_pipeline.feature_cache import FeatureCache, cache_key
from input_pipeline.shards import Shard

TEXT_PREPROCESSING = "instruction-words/1"
VLM_PREPROCESSING = "current-latent+instruction/1"
DESCRIPTOR_PREPROCESSING = "window-latents/1"


@dataclasses.dataclass(frozen=True)
class ContextSpec:
  t5_len: int
  text_dim: int
  vlm_len: int
  vlm_dim: int
  descriptor_dim: int
  latent_channels: int

  @classmethod
  def of(cls, cfg) -> "ContextSpec":
    """From a wam_jax ModelConfig (duck-typed: the data stack stays model-free)."""
    return cls(cfg.t5_len, cfg.text_dim, cfg.vlm_len, cfg.vlm_dim, cfg.descriptor_dim,
               cfg.latent_channels)


class Contexts:
  def __init__(self, spec: ContextSpec, shards: list[Shard], root, text, vlm, teacher=None,
               descriptor_every: int = 0, online: bool = True):
    """text, vlm, teacher: (encode, fingerprint) pairs, e.g. from `stand_ins`."""
    self.spec, self.shards, self.every = spec, shards, descriptor_every
    if descriptor_every and teacher is None:
      raise ValueError("descriptor_every > 0 needs a 4D teacher encoder")
    self.teacher = None if not descriptor_every else FeatureCache(
        root, "descriptor", teacher[1], DESCRIPTOR_PREPROCESSING, (spec.descriptor_dim,),
        "float32", teacher[0], online=online)
    self.t5 = FeatureCache(root, "t5", text[1], TEXT_PREPROCESSING, (spec.t5_len, spec.text_dim),
                           "float32", text[0], online=online)
    self.vlm = FeatureCache(root, "vlm", vlm[1], VLM_PREPROCESSING, (spec.vlm_len, spec.vlm_dim + 1),
                            "float32", vlm[0], online=online)
    self._layouts = [json.dumps(s.manifest["canvas"]["layout"]) for s in shards]

  def _text_key(self, text: str) -> str:
    return cache_key(text, -1, -1, "", TEXT_PREPROCESSING, self.t5.fingerprint)

  def tasks(self) -> list[str]:
    return sorted({t for s in self.shards for t in s.manifest["tasks"]})

  def fill_text(self) -> dict:
    """Offline: every instruction of every shard, before training."""
    tasks = self.tasks()
    return self.t5.fill([self._text_key(t) for t in tasks], tasks)

  def __call__(self, b: dict) -> dict[str, np.ndarray]:
    texts = [self.shards[s].manifest["tasks"][i] for s, i in zip(b["shard"], b["task_index"])]
    t5 = self.t5.get_many([self._text_key(t) for t in texts], texts)
    keys = [cache_key(self.shards[s].manifest["fingerprint"], e, t, self._layouts[s],
                      VLM_PREPROCESSING, self.vlm.fingerprint)
            for s, e, t in zip(b["shard"], b["episode"], b["t"])]
    vlm = self.vlm.get_many(keys, list(zip(b["observed_latents"][:, 2], texts)))
    n = len(texts)
    desc = np.zeros((n, self.spec.descriptor_dim), np.float32)
    valid = np.zeros(n, bool)
    if self.every:
      valid = b["pos"] % self.every == 0
      rows = np.nonzero(valid)[0]
      keys = [cache_key(self.shards[b["shard"][r]].manifest["fingerprint"], b["episode"][r],
                        b["t"][r], "", DESCRIPTOR_PREPROCESSING, self.teacher.fingerprint)
              for r in rows]
      windows = [np.concatenate([b["observed_latents"][r], b["future_latents"][r]]) for r in rows]
      if len(rows):
        desc[rows] = self.teacher.get_many(keys, windows)
    return {
        "observed_latents": b["observed_latents"], "future_latents": b["future_latents"],
        "future_valid": b["future_valid"], "actions": b["actions"],
        "action_mask": b["action_mask"], "state": b["state"], "t5_embedding": t5,
        "vlm_context": vlm[..., :-1], "vlm_mask": vlm[..., -1] > 0.5,
        "source": b["source"].astype(np.int32),
        "descriptor": desc, "descriptor_valid": valid,
    }

  def caches(self) -> list[FeatureCache]:
    return [c for c in (self.t5, self.vlm, self.teacher) if c is not None]

  def metrics(self) -> dict[str, float]:
    return {k: v for c in self.caches() for k, v in c.counters.as_metrics(f"cache/{c.kind}").items()}

  def flush(self) -> None:
    for c in self.caches():
      c.flush()
