"""mp4 encode/decode with PyAV: whole files or the [from, to) time range of one episode."""

from __future__ import annotations

import fractions
from collections.abc import Iterable

import av
import numpy as np


def encode(path, frames: Iterable[np.ndarray], fps: float, codec: str = "libx264",
           crf: int = 23) -> int:
  """Write uint8 [H, W, 3] frames; returns the frame count. yuv420p needs even sizes."""
  n = 0
  with av.open(str(path), "w") as container:
    stream = None
    for img in frames:
      if stream is None:
        h, w = img.shape[:2]
        stream = container.add_stream(codec, rate=fractions.Fraction(fps).limit_denominator(1000))
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.options = {"crf": str(crf)} if codec == "libx264" else {}
      container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), "rgb24")))
      n += 1
    if stream is not None:
      container.mux(stream.encode(None))
  return n


def decode(path, start_s: float = 0.0, stop_s: float | None = None, fps: float | None = None
           ) -> np.ndarray:
  """uint8 [T, H, W, 3] of the frames whose presentation time lies in [start_s, stop_s).

  Times are compared with half a frame of slack so rounding in the container's time base
  does not drop or duplicate a boundary frame.
  """
  eps = 0.5 / fps if fps else 1e-4
  out = []
  with av.open(str(path)) as container:
    stream = container.streams.video[0]
    if start_s > eps:
      container.seek(int(max(start_s - 1.0, 0) / stream.time_base), stream=stream, backward=True)
    for frame in container.decode(stream):
      t = float(frame.pts * stream.time_base)
      if t < start_s - eps:
        continue
      if stop_s is not None and t >= stop_s - eps:
        break
      out.append(frame.to_ndarray(format="rgb24"))
  if not out:
    raise ValueError(f"{path}: no frames in [{start_s}, {stop_s})")
  return np.stack(out)
