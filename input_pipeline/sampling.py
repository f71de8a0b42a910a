"""Stateless sampling: (seed, global step, position in batch) -> (shard, episode, t).

Nothing is carried between draws, so resuming at any step and splitting a global batch over
any number of processes reproduce exactly the same samples. Mixture (DESIGN §9): a category
by its weight (weights of categories without data are dropped and the rest renormalised),
a shard within the category by its capped valid start frames, an episode within the shard
by min(valid starts, cap), then t uniform over the episode's valid starts.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

from input_pipeline.embodiments import CATEGORIES

DEFAULT_WEIGHTS = {"robot": 0.8, "ego2robot": 0.1, "umi": 0.08, "ego": 0.02}


@dataclasses.dataclass(frozen=True)
class Draw:
  shard: int
  episode: int  # position within the shard
  t: int


class Sampler:
  def __init__(self, categories: Sequence[str], num_starts: Sequence[np.ndarray], seed: int,
               weights: Mapping[str, float] = DEFAULT_WEIGHTS, episode_cap: int = 2000):
    """categories[i] and num_starts[i] (valid start frames per episode) describe shard i."""
    unknown = set(categories) - set(CATEGORIES)
    if unknown:
      raise ValueError(f"unknown source categories {sorted(unknown)}; known {CATEGORIES}")
    self.seed, self.cap = int(seed), int(episode_cap)
    self.num_starts = [np.asarray(n, np.int64) for n in num_starts]
    capped = [np.minimum(n, self.cap).astype(np.float64) for n in self.num_starts]
    self.episode_cdf = [np.cumsum(c) / c.sum() for c in capped]
    self.categories: list[str] = []
    self.category_p: list[float] = []
    self.shards_of: list[np.ndarray] = []
    self.shard_cdf: list[np.ndarray] = []
    for cat in CATEGORIES:
      ids = np.array([i for i, c in enumerate(categories) if c == cat and capped[i].sum() > 0])
      if len(ids) == 0 or weights.get(cat, 0.0) <= 0:
        continue
      mass = np.array([capped[i].sum() for i in ids])
      self.categories.append(cat)
      self.category_p.append(float(weights[cat]))
      self.shards_of.append(ids)
      self.shard_cdf.append(np.cumsum(mass) / mass.sum())
    if not self.categories:
      raise ValueError("no shard has valid start frames in a category with positive weight")
    p = np.asarray(self.category_p)
    self.category_cdf = np.cumsum(p / p.sum())

  def probabilities(self) -> dict[str, float]:
    p = np.asarray(self.category_p)
    return dict(zip(self.categories, (p / p.sum()).tolist()))

  def rng(self, step: int, pos: int) -> np.random.Generator:
    return np.random.default_rng([self.seed, int(step), int(pos)])

  def __call__(self, step: int, pos: int) -> Draw:
    u = self.rng(step, pos).random(4)
    pick = lambda cdf, x: min(int(np.searchsorted(cdf, x, side="right")), len(cdf) - 1)
    c = pick(self.category_cdf, u[0])
    shard = int(self.shards_of[c][pick(self.shard_cdf[c], u[1])])
    ep = pick(self.episode_cdf[shard], u[2])
    t = int(u[3] * self.num_starts[shard][ep])
    return Draw(shard, ep, t)
