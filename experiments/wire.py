"""The policy server's wire format: msgpack maps carrying numpy arrays.

Arrays travel as openpi's `msgpack_numpy` writes them (a map of `__ndarray__`, raw bytes,
dtype string and shape; numpy scalars as `__npgeneric__`), so an openpi `WebsocketClientPolicy`
is a working transport for `experiments.serve`. msgpack, unlike pickle, runs no code on
load; object, void and complex dtypes are refused both ways.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

PROTOCOL = "wam_jax.serve/1"  # `experiments.serve`'s request/reply schema
_REFUSED_KINDS = "VOc"


def _encode(obj):
  if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED_KINDS:
    raise ValueError(f"cannot send a numpy array of dtype {obj.dtype}")
  if isinstance(obj, np.ndarray):  # tobytes: C order, whatever the strides
    return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str,
            b"shape": obj.shape}
  if isinstance(obj, np.generic):
    return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
  return obj


def _decode(obj):
  if b"__ndarray__" in obj or b"__npgeneric__" in obj:
    dtype = np.dtype(obj[b"dtype"])
    if dtype.kind in _REFUSED_KINDS:
      raise ValueError(f"refusing a received array of dtype {dtype}")
    if b"__npgeneric__" in obj:
      return dtype.type(obj[b"data"])
    return np.frombuffer(obj[b"data"], dtype).reshape(obj[b"shape"])
  return obj


def observation(views: dict, state, state_keys) -> dict:
  """A request's observation: the views under their keys, the state vector under the first
  state key and empty vectors under the rest (the server concatenates an embodiment's state
  keys in order)."""
  empty = {k: np.zeros(0, np.float32) for k in state_keys[1:]}
  return dict(views) | {state_keys[0]: np.asarray(state, np.float32)} | empty


def pack(obj: Any) -> bytes:
  return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpack(data: bytes) -> Any:
  """Arrays come back read-only views of the message (no copy)."""
  return msgpack.unpackb(data, object_hook=_decode, raw=False)
