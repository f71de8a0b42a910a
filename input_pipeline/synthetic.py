"""Generated LeRobot-format datasets for any registered embodiment (tests, benchmarks, demo).

Native states follow smooth random trajectories that are valid for each field (unit
rotations, gripper values inside their range, fingertips in metres); native actions are what
the embodiment's controller would have been sent to reach the next state, obtained through
the embodiment's own inverse mapping; views are rendered scenes whose content moves with the
state, so frames and actions are correlated as in real data.
"""

from __future__ import annotations

import cv2
import numpy as np

from input_pipeline import lerobot_write, rotations
from input_pipeline.embodiments import Embodiment
from input_pipeline.fields import Copy, FingertipGripper, FingerWidth, Gripper, Pose


def _walk(rng, t: int, d: int, scale: float) -> np.ndarray:
  steps = rng.standard_normal((t, d)) * scale
  return np.cumsum(steps, 0) + rng.standard_normal(d) * 0.3


def native_state(emb: Embodiment, t: int, rng: np.random.Generator) -> np.ndarray:
  x = np.zeros((t, emb.state_dim))
  for f in emb.state_fields:
    if isinstance(f, Copy):
      a, b = f.cols
      x[:, a:b] = _walk(rng, t, b - a, 0.02)
    elif isinstance(f, Gripper):
      phase = rng.uniform(0, 2 * np.pi)
      g = 0.5 + 0.5 * np.sin(np.linspace(0, 3, t) + phase)
      x[:, f.cols[0]] = f.closed + g * (f.open - f.closed)
    elif isinstance(f, FingerWidth):
      w = f.max_width * (0.5 + 0.5 * np.sin(np.linspace(0, 3, t) + rng.uniform(0, 6)))
      x[:, f.cols[0]], x[:, f.cols[0] + 1] = w / 2, -w / 2
    elif isinstance(f, FingertipGripper):
      a = f.cols[0]
      base = rng.uniform(-0.1, 0.1, 3)
      d = 0.04 + 0.04 * (0.5 + 0.5 * np.sin(np.linspace(0, 3, t)))
      x[:, a:a + 3] = base
      x[:, a + 3:a + 6] = base + np.stack([d, 0 * d, 0 * d], -1)
      x[:, a + 6:a + 9] = base + np.stack([d, 0.01 + 0 * d, 0 * d], -1)
    elif isinstance(f, Pose):
      x[:, f.pos[0]:f.pos[1]] = _walk(rng, t, 3, 0.005)
      rv = _walk(rng, t, 3, 0.02)
      x[:, f.rot[0]:f.rot[1]] = rotations.from_matrix(rotations.rotvec_to_matrix(rv), f.fmt)
      if f.camera is not None:
        cp, cr, cf = f.camera
        x[:, cp[0]:cp[1]] = _walk(rng, t, 3, 0.002)
        x[:, cr[0]:cr[1]] = rotations.from_matrix(
            rotations.rotvec_to_matrix(_walk(rng, t, 3, 0.005)), cf)
  return x


def native_action(emb: Embodiment, state: np.ndarray) -> np.ndarray | None:
  """The action that moves each state to the next (last step: hold)."""
  if emb.derived:
    return None
  state_c = emb.canonical_state(state)
  derived = Embodiment(emb.name + "/next", emb.category, emb.state_keys, emb.state_dim,
                       tuple(f for f in emb.state_fields if not isinstance(f, FingerWidth)),
                       emb.views)
  target_c, _ = derived.canonical_action(None, state_c)
  for f in emb.state_fields:  # finger-width grippers: the next opening is the target
    if isinstance(f, FingerWidth):
      s = f.slots[0]
      target_c[:, s] = np.concatenate([state_c[1:, s], state_c[-1:, s]])
  return emb.native_action(target_c, state_c)


def render(state_c: np.ndarray, view: int, height: int, width: int) -> np.ndarray:
  """One camera's frames: a disc and a bar driven by the canonical state."""
  t = len(state_c)
  frames = np.empty((t, height, width, 3), np.uint8)
  bg = np.array([40 + 60 * view, 90, 140 - 40 * view], np.uint8)
  sig = np.tanh(state_c[:, [7, 8, 16, 0, 1, 47]] + state_c[:, [40, 41, 56, 2, 3, 48]])
  for i in range(t):
    img = np.broadcast_to(bg, (height, width, 3)).copy()
    cx = int(width * (0.5 + 0.35 * sig[i, (view * 2) % 6]))
    cy = int(height * (0.5 + 0.35 * sig[i, (view * 2 + 1) % 6]))
    cv2.circle(img, (cx, cy), max(3, height // 8), (230, 200, 60), -1)
    bar = int(width * (0.5 + 0.45 * sig[i, 2]))
    img[height - height // 10:, :bar] = (200, 60, 60)
    frames[i] = img
  return frames


def episodes(emb: Embodiment, num: int, length: tuple[int, int] = (40, 80), seed: int = 0,
             size: tuple[int, int] = (96, 128), tasks: tuple[str, ...] = ("pick up the cube",
             "push the block left")) -> list[lerobot_write.Episode]:
  rng = np.random.default_rng(seed)
  out = []
  for i in range(num):
    t = int(rng.integers(length[0], length[1] + 1))
    state = native_state(emb, t, rng)
    feats = {emb.state_keys[0]: state}
    action = native_action(emb, state)
    if action is not None:
      feats[emb.action_keys[0]] = action
    sc = emb.canonical_state(state)
    views = {k: render(sc, v, *size) for v, k in enumerate(emb.views)}
    out.append(lerobot_write.Episode(tasks[i % len(tasks)], feats, views))
  return out
