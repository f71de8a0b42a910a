"""Rotation conversions and relative end-effector motion, batched over leading axes (numpy).

Conventions: quaternions are "xyzw" (scipy, robosuite) unless `order="wxyz"`; the 6D form is
the first two columns of R, column-major (r11 r21 r31 r12 r22 r32; Zhou et al. 2019); Euler
angles are extrinsic roll-pitch-yaw ("xyz"). Relative motion follows DESIGN §2: the
translation delta in the frame the poses are given in, the rotation as the rotation vector
of R_t^T R_{t+1} (EEF-local).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def _flat(x: np.ndarray, tail: int) -> tuple[np.ndarray, tuple[int, ...]]:
  x = np.asarray(x, np.float64)
  return x.reshape(-1, *x.shape[x.ndim - tail:]), x.shape[:x.ndim - tail]


def quat_to_matrix(q: np.ndarray, order: str = "xyzw") -> np.ndarray:
  q, lead = _flat(q, 1)
  if order == "wxyz":
    q = q[:, [1, 2, 3, 0]]
  elif order != "xyzw":
    raise ValueError(f"quaternion order must be 'xyzw' or 'wxyz', got {order!r}")
  return Rotation.from_quat(q).as_matrix().reshape(*lead, 3, 3)


def matrix_to_quat(r: np.ndarray, order: str = "xyzw") -> np.ndarray:
  r, lead = _flat(r, 2)
  q = Rotation.from_matrix(r).as_quat(canonical=True)
  if order == "wxyz":
    q = q[:, [3, 0, 1, 2]]
  return q.reshape(*lead, 4)


def rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
  v, lead = _flat(v, 1)
  return Rotation.from_rotvec(v).as_matrix().reshape(*lead, 3, 3)


def matrix_to_rotvec(r: np.ndarray) -> np.ndarray:
  r, lead = _flat(r, 2)
  return Rotation.from_matrix(r).as_rotvec().reshape(*lead, 3)


def euler_to_matrix(e: np.ndarray) -> np.ndarray:
  e, lead = _flat(e, 1)
  return Rotation.from_euler("xyz", e).as_matrix().reshape(*lead, 3, 3)


def matrix_to_euler(r: np.ndarray) -> np.ndarray:
  r, lead = _flat(r, 2)
  return Rotation.from_matrix(r).as_euler("xyz").reshape(*lead, 3)


def matrix_to_6d(r: np.ndarray) -> np.ndarray:
  r = np.asarray(r, np.float64)
  return np.concatenate([r[..., :, 0], r[..., :, 1]], -1)


def sixd_to_matrix(d: np.ndarray) -> np.ndarray:
  """Gram-Schmidt on the two columns; exact for a 6D taken from a rotation matrix."""
  d = np.asarray(d, np.float64)
  a, b = d[..., :3], d[..., 3:6]
  c1 = a / np.linalg.norm(a, axis=-1, keepdims=True)
  b = b - np.sum(c1 * b, -1, keepdims=True) * c1
  c2 = b / np.linalg.norm(b, axis=-1, keepdims=True)
  return np.stack([c1, c2, np.cross(c1, c2)], -1)


# rotation format name -> (to matrix, from matrix, width)
FORMATS = {
    "quat_xyzw": (lambda x: quat_to_matrix(x, "xyzw"), lambda r: matrix_to_quat(r, "xyzw"), 4),
    "quat_wxyz": (lambda x: quat_to_matrix(x, "wxyz"), lambda r: matrix_to_quat(r, "wxyz"), 4),
    "rotvec": (rotvec_to_matrix, matrix_to_rotvec, 3),
    "euler_xyz": (euler_to_matrix, matrix_to_euler, 3),
    "matrix": (lambda x: np.asarray(x, np.float64).reshape(*np.shape(x)[:-1], 3, 3),
               lambda r: np.asarray(r).reshape(*np.shape(r)[:-2], 9), 9),
    "6d": (sixd_to_matrix, matrix_to_6d, 6),
}


def to_matrix(x: np.ndarray, fmt: str) -> np.ndarray:
  if fmt not in FORMATS:
    raise ValueError(f"unknown rotation format {fmt!r}; known: {sorted(FORMATS)}")
  return FORMATS[fmt][0](x)


def from_matrix(r: np.ndarray, fmt: str) -> np.ndarray:
  if fmt not in FORMATS:
    raise ValueError(f"unknown rotation format {fmt!r}; known: {sorted(FORMATS)}")
  return FORMATS[fmt][1](r)


def width(fmt: str) -> int:
  return FORMATS[fmt][2]


def relative_motion(p_t, r_t, p_next, r_next) -> np.ndarray:
  """[..., 6]: (p_next - p_t, rotvec(R_t^T R_next))."""
  dr = np.swapaxes(r_t, -1, -2) @ r_next
  return np.concatenate([np.asarray(p_next) - np.asarray(p_t), matrix_to_rotvec(dr)], -1)


def apply_motion(p_t, r_t, motion) -> tuple[np.ndarray, np.ndarray]:
  """Inverse of `relative_motion`: the next pose from the current one and a motion."""
  motion = np.asarray(motion, np.float64)
  return np.asarray(p_t) + motion[..., :3], np.asarray(r_t) @ rotvec_to_matrix(motion[..., 3:6])


def pose_to_canonical(pos, rot, fmt: str) -> np.ndarray:
  """[..., 9] canonical EEF state: position + 6D rotation."""
  return np.concatenate([np.asarray(pos, np.float64), matrix_to_6d(to_matrix(rot, fmt))], -1)


def canonical_to_pose(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """(position, rotation matrix) from [..., 9]."""
  return np.asarray(x[..., :3], np.float64), sixd_to_matrix(x[..., 3:9])
