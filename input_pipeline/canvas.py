"""Canvas composition Π (DESIGN §3): views letterboxed into one rectangle each.

Default layouts, on a canvas H x W (256 x 384 for wam-5b; other sizes scale proportionally):
1 view fills the canvas; 2 views are left/right halves; 3 views are an H x H primary view on
the left and two (H/2) x (H/2) views stacked on the right. Views keep their aspect ratio
(black bars); a missing view is black and flagged absent.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

Rect = tuple[int, int, int, int]  # (top, left, height, width)


def default_layout(num_views: int, height: int = 256, width: int = 384) -> tuple[Rect, ...]:
  if num_views == 1:
    return ((0, 0, height, width),)
  if num_views == 2:
    return ((0, 0, height, width // 2), (0, width // 2, height, width - width // 2))
  if num_views == 3:
    if width < height + height // 2:
      raise ValueError(f"3-view layout needs width >= 1.5 x height, got {height}x{width}")
    s = height // 2
    return ((0, 0, height, height), (0, height, s, s), (s, height, height - s, s))
  raise ValueError(f"no default canvas layout for {num_views} views; declare the rectangles")


def letterbox(image: np.ndarray, height: int, width: int) -> np.ndarray:
  """Resize keeping aspect ratio, centred on black."""
  h, w = image.shape[:2]
  scale = min(height / h, width / w)
  nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
  if (nh, nw) == (h, w):  # already the cell's size: what cv2.resize would return, copied
    resized = image
  else:
    import cv2  # here, so a server fed views at its canvas size runs without OpenCV
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    resized = cv2.resize(image, (nw, nh), interpolation=interp)
  out = np.zeros((height, width, 3), np.uint8)
  top, left = (height - nh) // 2, (width - nw) // 2
  out[top:top + nh, left:left + nw] = resized
  return out


def compose(views: Sequence[np.ndarray | None], layout: Sequence[Rect], height: int,
            width: int) -> tuple[np.ndarray, np.ndarray]:
  """(canvas uint8 [H, W, 3], present [n_views] bool)."""
  if len(views) != len(layout):
    raise ValueError(f"{len(views)} views for a layout of {len(layout)} rectangles")
  canvas = np.zeros((height, width, 3), np.uint8)
  present = np.zeros(len(views), bool)
  for i, (img, (top, left, h, w)) in enumerate(zip(views, layout)):
    if img is None:
      continue
    if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
      raise ValueError(f"view {i}: expected uint8 [H, W, 3], got {img.dtype} {img.shape}")
    canvas[top:top + h, left:left + w] = letterbox(img, h, w)
    present[i] = True
  return canvas, present
