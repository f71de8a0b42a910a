"""Curation filters: the place in the data walk where episodes are kept or rejected.

A filter sees the canonical arrays of one episode and returns None (keep) or a reason. Every
decision is recorded in the shard manifest, so nothing disappears silently. The paper's full
filter stack (motion/static checks, luminance, trajectory outliers, ego2robot) plugs in here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Protocol

import numpy as np


class Filter(Protocol):
  name: str

  def __call__(self, state_TC: np.ndarray, action_TC: np.ndarray, action_valid_T: np.ndarray,
               mask_C: np.ndarray) -> str | None: ...


@dataclasses.dataclass(frozen=True)
class MinLength:
  """Reject episodes with fewer valid action steps than one training window needs."""

  steps: int = 8
  name: str = "min_length"

  def __call__(self, state_TC, action_TC, action_valid_T, mask_C):
    n = int(np.sum(action_valid_T))
    return None if n >= self.steps else f"{n} valid action steps < {self.steps}"


@dataclasses.dataclass(frozen=True)
class NotStatic:
  """Reject episodes whose state never moves (every valid dim's variance below `var`)."""

  var: float = 1e-8
  name: str = "not_static"

  def __call__(self, state_TC, action_TC, action_valid_T, mask_C):
    v = np.var(state_TC[:, mask_C], axis=0) if mask_C.any() else np.zeros(1)
    return None if np.any(v > self.var) else f"static: max state variance {float(v.max()):.2e}"


DEFAULT: tuple[Filter, ...] = (MinLength(), NotStatic())


def apply(filters: Sequence[Filter], *arrays) -> tuple[str, str] | None:
  """(filter name, reason) of the first filter that rejects, else None."""
  for f in filters:
    reason = f(*arrays)
    if reason is not None:
      return f.name, reason
  return None
