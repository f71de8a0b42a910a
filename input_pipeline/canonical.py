"""The canonical 80-slot state/action space (DESIGN §2): named components and masks.

Every slot has one physical meaning across embodiments; an embodiment declares which slots it
fills and everything else is masked (zero in inputs, excluded from losses and statistics).
Single-arm robots use the left slots.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

DIM = 80

# component -> [start, stop), zero-based half-open (DESIGN §2 table).
COMPONENTS: dict[str, tuple[int, int]] = {
    "left_joints": (0, 7), "left_eef": (7, 16), "left_gripper": (16, 17),
    "left_hand": (17, 29), "torso": (29, 34), "left_reserved": (34, 39), "lift": (39, 40),
    "right_joints": (40, 47), "right_eef": (47, 56), "right_gripper": (56, 57),
    "right_hand": (57, 69), "right_reserved": (69, 74), "head": (74, 77), "base": (77, 80),
}

# Component groups for per-group evaluation (open-loop error by arm, EEF, gripper, ...).
GROUPS: dict[str, tuple[str, ...]] = {
    "arm": ("left_joints", "right_joints"),
    "eef": ("left_eef", "right_eef"),
    "gripper": ("left_gripper", "right_gripper"),
    "hand": ("left_hand", "right_hand"),
    "body": ("torso", "lift", "head"),
    "base": ("base",),
    "reserved": ("left_reserved", "right_reserved"),
}

EEF_STATE_DIMS = 9   # position (3) + 6D rotation (first two columns of R, column-major)
EEF_ACTION_DIMS = 6  # translation delta (3) + rotation vector of R_t^T R_{t+1} (3); 3 masked


def _check() -> None:
  covered = np.zeros(DIM, int)
  for a, b in COMPONENTS.values():
    covered[a:b] += 1
  if not np.all(covered == 1):
    raise AssertionError(f"canonical components must tile [0, {DIM}) exactly: {covered}")


_check()


def slots(component: str, start: int = 0, stop: int | None = None) -> tuple[int, int]:
  """Absolute [a, b) of sub-range [start, stop) of a component."""
  if component not in COMPONENTS:
    raise KeyError(f"unknown canonical component {component!r}; known: {sorted(COMPONENTS)}")
  a, b = COMPONENTS[component]
  stop = b - a if stop is None else stop
  if not 0 <= start < stop <= b - a:
    raise ValueError(f"{component} has {b - a} slots; [{start}, {stop}) is out of range")
  return a + start, a + stop


def mask(ranges: Iterable[tuple[int, int]]) -> np.ndarray:
  m = np.zeros(DIM, bool)
  for a, b in ranges:
    m[a:b] = True
  return m


def group_masks() -> dict[str, np.ndarray]:
  return {g: mask(COMPONENTS[c] for c in comps) for g, comps in GROUPS.items()}
