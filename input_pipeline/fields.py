"""Declarative native <-> canonical converters, one small class per kind of quantity.

A field reads columns [a, b) of the native state or action vector and writes canonical slots.
State fields map a native state row to canonical slots. Action fields map native actions to
canonical ones and back; the ones that are relative (EEF motion) also see the current
canonical state, because the canonical action is R_t^T R_{t+1} in the EEF-local frame.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from input_pipeline import canonical, rotations

Cols = tuple[int, int]


def _take(x: np.ndarray, cols: Cols) -> np.ndarray:
  return np.asarray(x[..., cols[0]:cols[1]], np.float64)


@dataclasses.dataclass(frozen=True)
class Copy:
  """A quantity copied into a component's slots from `offset`, times `scale` (units).

  Absolute joints, hand, base, torso; also a bare translation delta into an EEF slot
  (Meta-World's hand displacement, scale = metres per action unit).
  """

  cols: Cols
  component: str
  offset: int = 0
  scale: float = 1.0

  @property
  def slots(self) -> Cols:
    return canonical.slots(self.component, self.offset, self.offset + self.cols[1] - self.cols[0])

  def state(self, native, out):
    a, b = self.slots
    out[..., a:b] = _take(native, self.cols) * self.scale

  def action(self, native, state_c, out):
    self.state(native, out)

  def to_native(self, action_c, state_c, out):
    a, b = self.slots
    out[..., self.cols[0]:self.cols[1]] = action_c[..., a:b] / self.scale


class _WholeComponent:
  """Fields that fill their whole (one-slot) component."""

  @property
  def slots(self) -> Cols:
    return canonical.slots(self.component)


@dataclasses.dataclass(frozen=True)
class Gripper(_WholeComponent):
  """Affine map of a 1-D native gripper value onto canonical 0 = closed, 1 = open."""

  cols: Cols
  component: str
  closed: float
  open: float

  def state(self, native, out):
    out[..., self.slots[0]] = (_take(native, self.cols)[..., 0] - self.closed) / (self.open - self.closed)

  def action(self, native, state_c, out):
    self.state(native, out)

  def to_native(self, action_c, state_c, out):
    out[..., self.cols[0]] = self.closed + action_c[..., self.slots[0]] * (self.open - self.closed)


@dataclasses.dataclass(frozen=True)
class FingerWidth(_WholeComponent):
  """State-only gripper opening from two finger joint positions: (q0 - q1) / max_width."""

  cols: Cols
  component: str
  max_width: float

  def state(self, native, out):
    q = _take(native, self.cols)
    out[..., self.slots[0]] = (q[..., 0] - q[..., 1]) / self.max_width


@dataclasses.dataclass(frozen=True)
class FingertipGripper(_WholeComponent):
  """State-only human gripper openness from fingertips (paper, ego action alignment).

  cols hold thumb, index, middle tip positions (9, metres, one frame):
  d = |thumb - (index + middle) / 2|, g = clip((d - 0.05) / 0.02, 0, 1).
  """

  cols: Cols
  component: str

  def state(self, native, out):
    tips = _take(native, self.cols)
    d = np.linalg.norm(tips[..., 0:3] - (tips[..., 3:6] + tips[..., 6:9]) / 2, axis=-1)
    out[..., self.slots[0]] = np.clip((d - 0.05) / 0.02, 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class Pose:
  """Absolute EEF pose (position cols + rotation cols in `fmt`) -> position + 6D.

  With `camera` = (pos cols, rot cols, fmt) of the camera's pose in the same source frame,
  the pose is first expressed in the instantaneous camera frame (egocentric data):
  p^C = R_c^T (p - p_c), R^C = R_c^T R.
  """

  pos: Cols
  rot: Cols
  fmt: str
  component: str
  camera: tuple[Cols, Cols, str] | None = None

  @property
  def slots(self) -> Cols:
    return canonical.slots(self.component, 0, canonical.EEF_STATE_DIMS)

  def pose(self, native) -> tuple[np.ndarray, np.ndarray]:
    p, r = _take(native, self.pos), rotations.to_matrix(_take(native, self.rot), self.fmt)
    if self.camera is not None:
      cp, cr, cf = self.camera
      rc = rotations.to_matrix(_take(native, cr), cf)
      rct = np.swapaxes(rc, -1, -2)
      p = (rct @ (p - _take(native, cp))[..., None])[..., 0]
      r = rct @ r
    return p, r

  def state(self, native, out):
    p, r = self.pose(native)
    a, b = self.slots
    out[..., a:b] = np.concatenate([p, rotations.matrix_to_6d(r)], -1)


def _state_pose(state_c, component) -> tuple[np.ndarray, np.ndarray]:
  a, b = canonical.slots(component, 0, canonical.EEF_STATE_DIMS)
  return rotations.canonical_to_pose(state_c[..., a:b])


@dataclasses.dataclass(frozen=True)
class Motion:
  """Native relative EEF motion (dpos 3 + rotation vector 3) -> canonical EEF-local motion.

  `rot_frame="world"`: the native rotation delta is expressed in the base frame (robosuite's
  OSC controller), so it is rotated into the EEF frame with the current state's R_t.
  `scale` maps normalised controller inputs to metres / radians (robosuite OSC: 0.05, 0.5).
  """

  cols: Cols
  component: str
  rot_frame: str = "local"
  pos_scale: float = 1.0
  rot_scale: float = 1.0

  @property
  def slots(self) -> Cols:
    return canonical.slots(self.component, 0, canonical.EEF_ACTION_DIMS)

  def _rt(self, state_c):
    return _state_pose(state_c, self.component)[1]

  def action(self, native, state_c, out):
    m = _take(native, self.cols)
    dp, w = m[..., :3] * self.pos_scale, m[..., 3:6] * self.rot_scale
    if self.rot_frame == "world":
      w = (np.swapaxes(self._rt(state_c), -1, -2) @ w[..., None])[..., 0]
    a, b = self.slots
    out[..., a:b] = np.concatenate([dp, w], -1)

  def to_native(self, action_c, state_c, out):
    a, b = self.slots
    dp, w = action_c[..., a:a + 3], action_c[..., a + 3:b]
    if self.rot_frame == "world":
      w = (self._rt(state_c) @ np.asarray(w, np.float64)[..., None])[..., 0]
    out[..., self.cols[0]:self.cols[0] + 3] = dp / self.pos_scale
    out[..., self.cols[0] + 3:self.cols[1]] = w / self.rot_scale


@dataclasses.dataclass(frozen=True)
class TargetPose:
  """Native absolute target pose -> canonical motion relative to the current state pose."""

  pos: Cols
  rot: Cols
  fmt: str
  component: str

  @property
  def slots(self) -> Cols:
    return canonical.slots(self.component, 0, canonical.EEF_ACTION_DIMS)

  def action(self, native, state_c, out):
    p_t, r_t = _state_pose(state_c, self.component)
    p, r = _take(native, self.pos), rotations.to_matrix(_take(native, self.rot), self.fmt)
    a, b = self.slots
    out[..., a:b] = rotations.relative_motion(p_t, r_t, p, r)

  def to_native(self, action_c, state_c, out):
    p_t, r_t = _state_pose(state_c, self.component)
    a, b = self.slots
    p, r = rotations.apply_motion(p_t, r_t, action_c[..., a:b])
    out[..., self.pos[0]:self.pos[1]] = p
    out[..., self.rot[0]:self.rot[1]] = rotations.from_matrix(r, self.fmt)


StateField = Copy | Gripper | FingerWidth | FingertipGripper | Pose
ActionField = Copy | Gripper | Motion | TargetPose
