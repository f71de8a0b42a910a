"""Embodiment registry: each robot's native layout declared once, mapped onto the 80 slots.

An `Embodiment` names the native feature keys whose concatenation forms its state and action
vectors, the fields that map those columns onto canonical slots, its camera views (in canvas
order) and its source category. Masks are derived from the fields, so a slot is valid exactly
when a field writes it. Embodiments without recorded actions (UMI, egocentric human) derive
the action at t from the state at t+1: EEF-local motion and the next gripper target; the last
frame of such an episode has no action and is marked invalid.

Native layouts assumed per entry are written next to it; a dataset whose layout differs
registers its own entry (`register`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from input_pipeline import canonical, rotations
from input_pipeline.fields import (ActionField, Copy, FingertipGripper, FingerWidth, Gripper,
                                   Motion, Pose, StateField, TargetPose)

# Same order as wam_jax.batch.SOURCES: a sample's "source" is an index into it.
CATEGORIES = ("robot", "umi", "ego2robot", "ego")


@dataclasses.dataclass(frozen=True)
class Embodiment:
  name: str
  category: str
  state_keys: tuple[str, ...]
  state_dim: int
  state_fields: tuple[StateField, ...]
  views: tuple[str, ...]
  action_keys: tuple[str, ...] = ()
  action_dim: int = 0
  action_fields: tuple[ActionField, ...] = ()  # empty: actions derived from the next state
  fps: float | None = None

  def __post_init__(self):
    if self.category not in CATEGORIES:
      raise ValueError(f"{self.name}: category {self.category!r} not in {CATEGORIES}")
    for what, fields, width in (("state", self.state_fields, self.state_dim),
                                ("action", self.action_fields, self.action_dim)):
      for f in fields:
        cols = [getattr(f, k) for k in ("cols", "pos", "rot") if hasattr(f, k)]
        if any(b > width or a < 0 for a, b in cols):
          raise ValueError(f"{self.name}: {what} field {f} reads past the native width {width}")

  @property
  def derived(self) -> bool:
    return not self.action_fields

  @property
  def state_mask(self) -> np.ndarray:
    return canonical.mask(f.slots for f in self.state_fields)

  @property
  def action_mask(self) -> np.ndarray:
    if self.derived:
      return canonical.mask(
          canonical.slots(f.component, 0, canonical.EEF_ACTION_DIMS) if isinstance(f, Pose)
          else f.slots for f in self.state_fields)
    return canonical.mask(f.slots for f in self.action_fields)

  # ---- native -> canonical ------------------------------------------------------------
  def canonical_state(self, state_TS: np.ndarray) -> np.ndarray:
    state_TS = self._check(state_TS, self.state_dim, "state")
    out = np.zeros((*state_TS.shape[:-1], canonical.DIM))
    for f in self.state_fields:
      f.state(state_TS, out)
    return out.astype(np.float32)

  def canonical_action(self, action_TA: np.ndarray | None, state_TC: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(canonical actions [T, 80], per-step validity [T]) from native actions or next states."""
    t = state_TC.shape[0]
    out = np.zeros((t, canonical.DIM))
    valid = np.ones(t, bool)
    if self.derived:
      if action_TA is not None:
        raise ValueError(f"{self.name}: actions are derived from the next state; got native ones")
      nxt = np.concatenate([state_TC[1:], state_TC[-1:]], 0)
      for f in self.state_fields:
        a, b = f.slots
        if isinstance(f, Pose):
          p_t, r_t = rotations.canonical_to_pose(state_TC[:, a:b])
          p_n, r_n = rotations.canonical_to_pose(nxt[:, a:b])
          out[:, a:a + canonical.EEF_ACTION_DIMS] = rotations.relative_motion(p_t, r_t, p_n, r_n)
        else:
          out[:, a:b] = nxt[:, a:b]
      valid[-1] = False
    else:
      action_TA = self._check(action_TA, self.action_dim, "action")
      for f in self.action_fields:
        f.action(action_TA, state_TC, out)
    return np.where(self.action_mask, out, 0.0).astype(np.float32), valid

  # ---- canonical -> native ------------------------------------------------------------
  def native_action(self, action_TC: np.ndarray, state_TC: np.ndarray) -> np.ndarray:
    """The embodiment's native action from canonical actions (and the current state).

    Derived embodiments get their executable target: per pose field the next absolute pose
    (position + rotation in the field's format), per gripper field the next opening.
    """
    if self.derived:
      parts = []
      for f in self.state_fields:
        a, b = f.slots
        if isinstance(f, Pose):
          p, r = rotations.apply_motion(*rotations.canonical_to_pose(state_TC[..., a:b]),
                                        action_TC[..., a:a + canonical.EEF_ACTION_DIMS])
          parts += [p, rotations.from_matrix(r, "rotvec")]
        else:
          parts.append(np.asarray(action_TC[..., a:b], np.float64))
      return np.concatenate(parts, -1).astype(np.float32)
    out = np.zeros((*action_TC.shape[:-1], self.action_dim))
    for f in self.action_fields:
      f.to_native(np.asarray(action_TC, np.float64), state_TC, out)
    return out.astype(np.float32)

  def _check(self, x, width: int, what: str) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim < 1 or x.shape[-1] != width:
      raise ValueError(f"{self.name}: native {what} has width {x.shape[-1:]}, expected {width}")
    return x.astype(np.float64)


_REGISTRY: dict[str, Embodiment] = {}


def register(e: Embodiment, overwrite: bool = False) -> Embodiment:
  if e.name in _REGISTRY and not overwrite:
    raise ValueError(f"embodiment {e.name!r} is already registered")
  _REGISTRY[e.name] = e
  return e


def get(name: str) -> Embodiment:
  if name not in _REGISTRY:
    raise KeyError(f"unknown embodiment {name!r}; registered: {sorted(_REGISTRY)}")
  return _REGISTRY[name]


def names() -> list[str]:
  return sorted(_REGISTRY)


def _bimanual_joints(name: str, views: tuple[str, ...], arm: int) -> Embodiment:
  """[left joints (arm), left gripper 0..1, right joints (arm), right gripper]; same for actions."""
  w = 2 * (arm + 1)
  fields = (Copy((0, arm), "left_joints"), Gripper((arm, arm + 1), "left_gripper", 0.0, 1.0),
            Copy((arm + 1, 2 * arm + 1), "right_joints"),
            Gripper((2 * arm + 1, w), "right_gripper", 0.0, 1.0))
  return Embodiment(name, "robot", ("observation.state",), w, fields, views,
                    ("action",), w, fields)


_ALOHA_VIEWS = ("observation.images.cam_high", "observation.images.cam_left_wrist",
                "observation.images.cam_right_wrist")

# LIBERO Franka (LeRobot/openpi export): state = EEF pos (3) + axis-angle (3) + finger qpos (2);
# action = OSC_POSE input in [-1, 1]: dpos (3), drot (3, base frame), gripper (-1 open, +1 close).
register(Embodiment(
    "libero_franka", "robot", ("observation.state",), 8,
    (Pose((0, 3), (3, 6), "rotvec", "left_eef"), FingerWidth((6, 8), "left_gripper", 0.08)),
    ("observation.images.image", "observation.images.wrist_image"),
    ("action",), 7,
    (Motion((0, 6), "left_eef", rot_frame="world", pos_scale=0.05, rot_scale=0.5),
     Gripper((6, 7), "left_gripper", closed=1.0, open=-1.0)), fps=20))

# RoboTwin 2.0 (ALOHA-AgileX), RoboDojo, ARX AC-One: 6 joints + gripper per arm.
register(_bimanual_joints("robotwin_aloha", _ALOHA_VIEWS, 6))
register(_bimanual_joints("robodojo", _ALOHA_VIEWS, 6))
register(_bimanual_joints("ac_one", ("observation.images.head", "observation.images.left_wrist",
                                     "observation.images.right_wrist"), 6))

# EBench: state = per arm pos (3) + quat xyzw (4), grippers (2), base odometry x y yaw (3);
# action = per arm EEF-local motion (6), grippers (2), base velocity (3).
register(Embodiment(
    "ebench", "robot", ("observation.state",), 19,
    (Pose((0, 3), (3, 7), "quat_xyzw", "left_eef"), Pose((7, 10), (10, 14), "quat_xyzw", "right_eef"),
     Gripper((14, 15), "left_gripper", 0.0, 1.0), Gripper((15, 16), "right_gripper", 0.0, 1.0),
     Copy((16, 19), "base")),
    ("observation.images.external", "observation.images.left_wrist",
     "observation.images.right_wrist"),
    ("action",), 17,
    (Motion((0, 6), "left_eef"), Motion((6, 12), "right_eef"),
     Gripper((12, 13), "left_gripper", 0.0, 1.0), Gripper((13, 14), "right_gripper", 0.0, 1.0),
     Copy((14, 17), "base"))))

# Arx5 single arm: state = pos (3) + roll-pitch-yaw (3) + gripper (metres, 0..0.08);
# action = absolute target pose, same layout.
_arx_state = (Pose((0, 3), (3, 6), "euler_xyz", "left_eef"), Gripper((6, 7), "left_gripper", 0.0, 0.08))
register(Embodiment(
    "arx5", "robot", ("observation.state",), 7, _arx_state,
    ("observation.images.front", "observation.images.wrist"), ("action",), 7,
    (TargetPose((0, 3), (3, 6), "euler_xyz", "left_eef"), Gripper((6, 7), "left_gripper", 0.0, 0.08))))

# Franka + XHand, bimanual: per arm pos (3) + rotvec (3) + 12 hand joints; actions are
# absolute targets in the same layout.
register(Embodiment(
    "franka_xhand", "robot", ("observation.state",), 36,
    (Pose((0, 3), (3, 6), "rotvec", "left_eef"), Copy((6, 18), "left_hand"),
     Pose((18, 21), (21, 24), "rotvec", "right_eef"), Copy((24, 36), "right_hand")),
    _ALOHA_VIEWS, ("action",), 36,
    (TargetPose((0, 3), (3, 6), "rotvec", "left_eef"), Copy((6, 18), "left_hand"),
     TargetPose((18, 21), (21, 24), "rotvec", "right_eef"), Copy((24, 36), "right_hand"))))

# TianJi Marvin + Wuji hand, bimanual: per arm 7 joints + 20 hand joints, state = action layout.
# The hand has 20 DoF and the canonical hand block 12: joints 0-11 go to the hand slots,
# 12-16 to that side's reserved block, 17-19 to the torso block (left: torso 0-2; right:
# torso 3-4 and the lift slot), which Marvin does not use. Post-training on Marvin is
# single-embodiment, so reusing those slots collides with no other robot's meaning.
_marvin = (Copy((0, 7), "left_joints"), Copy((7, 19), "left_hand"),
           Copy((19, 24), "left_reserved"), Copy((24, 27), "torso"),
           Copy((27, 34), "right_joints"), Copy((34, 46), "right_hand"),
           Copy((46, 51), "right_reserved"), Copy((51, 53), "torso", offset=3),
           Copy((53, 54), "lift"))
register(Embodiment("marvin_wuji", "robot", ("observation.state",), 54, _marvin, _ALOHA_VIEWS,
                    ("action",), 54, _marvin))

# Meta-World Sawyer (envs/metaworld_suite.py): state = hand position (3, m) + gripper opening
# (0 closed .. 1 open); the hand never rotates, so only the position slots of the EEF state
# are filled. Action = hand displacement (3, 1 cm per unit, in the base frame, which is the
# EEF frame up to the fixed orientation) + gripper effort (-1 open, +1 close).
register(Embodiment(
    "metaworld_sawyer", "robot", ("observation.state",), 4,
    (Copy((0, 3), "left_eef"), Gripper((3, 4), "left_gripper", 0.0, 1.0)),
    ("observation.images.corner", "observation.images.gripper"),
    ("action",), 4,
    (Copy((0, 3), "left_eef", scale=0.01), Gripper((3, 4), "left_gripper", closed=1.0, open=-1.0)),
    fps=80))

# Simulated ALOHA (envs/aloha_suite.py): per arm gripper pose pos (3) + quat wxyz (4) + opening
# 0..1; action = the absolute target pose (mocap) in the same layout.
_aloha_sim = lambda kind: tuple(
    f for side, o in (("left", 0), ("right", 8))
    for f in (kind((o, o + 3), (o + 3, o + 7), "quat_wxyz", f"{side}_eef"),
              Gripper((o + 7, o + 8), f"{side}_gripper", 0.0, 1.0)))
register(Embodiment(
    "aloha_sim", "robot", ("observation.state",), 16, _aloha_sim(Pose),
    ("observation.images.top", "observation.images.left_wrist", "observation.images.right_wrist"),
    ("action",), 16, _aloha_sim(TargetPose), fps=50))

# UMI, bimanual: per gripper pose pos (3) + rotvec (3) + openness (0..1); actions from t+1.
register(Embodiment(
    "umi", "umi", ("observation.state",), 14,
    (Pose((0, 3), (3, 6), "rotvec", "left_eef"), Gripper((6, 7), "left_gripper", 0.0, 1.0),
     Pose((7, 10), (10, 13), "rotvec", "right_eef"), Gripper((13, 14), "right_gripper", 0.0, 1.0)),
    ("observation.images.left_wrist", "observation.images.right_wrist")))

# Egocentric human: per hand wrist pos (3) + wrist rotation matrix (9) in the world frame and
# thumb/index/middle tips (9); then the camera pose pos (3) + quat xyzw (4) in the world.
# Wrists are expressed in the instantaneous camera frame; openness from fingertips.
_cam = ((42, 45), (45, 49), "quat_xyzw")
register(Embodiment(
    "ego_human", "ego", ("observation.state",), 49,
    (Pose((0, 3), (3, 12), "matrix", "left_eef", camera=_cam),
     FingertipGripper((12, 21), "left_gripper"),
     Pose((21, 24), (24, 33), "matrix", "right_eef", camera=_cam),
     FingertipGripper((33, 42), "right_gripper")),
    ("observation.images.ego",)))
