"""msgpack records with numpy arrays (dtype, shape, raw bytes): compact and language-neutral."""

from __future__ import annotations

import msgpack
import numpy as np

_ND = "__nd__"


def _default(x):
  if isinstance(x, np.ndarray):
    return {_ND: True, "dtype": x.dtype.str, "shape": list(x.shape),
            "data": np.ascontiguousarray(x).tobytes()}
  if isinstance(x, np.generic):
    return x.item()
  raise TypeError(f"cannot serialise {type(x).__name__}")


def _hook(d):
  if d.get(_ND):
    return np.frombuffer(d["data"], np.dtype(d["dtype"])).reshape(d["shape"])
  return d


def pack(record: dict) -> bytes:
  return msgpack.packb(record, default=_default, use_bin_type=True)


def unpack(data: bytes) -> dict:
  return msgpack.unpackb(data, object_hook=_hook, raw=False)
