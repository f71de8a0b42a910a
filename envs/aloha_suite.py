"""Bimanual cube transfer on ALOHA's two ViperX 300s (the MuJoCo model gym-aloha ships).

The arms are driven in end-effector space as in ACT's scripted data collection: each gripper
link is welded to a mocap body whose pose is the action, and the fingers are position
actuated. Native state and action (16-D) are, per arm (left, then right), a pose — position
(3, m) and quaternion wxyz (4) — and the gripper opening, 0 (closed) .. 1 (open). Actions
are mocap targets; states are gripper-link poses mapped through the weld's fixed offset, so
a held action equals the state at rest. Control runs at ACT's 50 Hz (10 physics substeps of
2 ms). The shipped weld is soft (1/10 scripted transfers succeed); stiffened here (solref
0.005, solimp 0.95/0.99) the scripted expert succeeds on 18/20 seeds. Success: the cube
touches the left fingers, not the right ones and not the table.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from envs.perturb import Perturbation  # noqa: E402

GRIPPER_CLOSE, GRIPPER_OPEN = 0.01844, 0.05800    # finger joint positions (gym-aloha)
START_ARM_POSE = np.array([0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239] * 2)
MOCAP_START = (np.array([-0.31718881, 0.5, 0.29525084]), np.array([0.31718881, 0.49999888, 0.29525084]))
SUBSTEPS = 10
RATE = 2  # control steps per waypoint-table step (the table below is ACT's, halved)
VIEWS = ("top", "left_wrist", "right_wrist")
# The random reference policy's box: workspace positions, any quaternion, any opening.
ACTION_LOW = np.array([-0.4, 0.3, 0.05, -1, -1, -1, -1, 0] * 2, np.float32)
ACTION_HIGH = np.array([0.4, 0.7, 0.4, 1, 1, 1, 1, 1] * 2, np.float32)
EMBODIMENT = "aloha_sim"
VIEW_KEYS = {"top": "observation.images.top", "left_wrist": "observation.images.left_wrist",
             "right_wrist": "observation.images.right_wrist"}


@dataclasses.dataclass(frozen=True)
class Task:
  name: str
  instruction: str
  xml: str
  paraphrases: tuple[str, ...] = ()
  max_steps: int = 400


TASKS = {t.name: t for t in (
    Task("transfer-cube", "pick up the red cube with the right arm and hand it to the left arm",
         "bimanual_viperx_end_effector_transfer_cube.xml",
         ("hand the red cube over from the right gripper to the left one",
          "grasp the cube on the right and pass it to the left arm",
          "move the red block from the right hand into the left hand")),
)}


def _assets() -> Path:
  import gym_aloha
  return Path(gym_aloha.__file__).parent / "assets"


def _quat(axis=None, degrees: float = 0.0) -> np.ndarray:
  q = np.array([1.0, 0, 0, 0])
  if axis is not None:
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, float), np.deg2rad(degrees))
  return q


def _qmul(a, b, conj_a: bool = False) -> np.ndarray:
  """a * b (or conj(a) * b), wxyz, through MuJoCo's own quaternion routines."""
  if conj_a:
    na = np.zeros(4)
    mujoco.mju_negQuat(na, a)
    a = na
  out = np.zeros(4)
  mujoco.mju_mulQuat(out, np.asarray(a, float), np.asarray(b, float))
  return out


class AlohaTask:
  def __init__(self, task: str, size: tuple[int, int] = (96, 128), render: bool = True):
    if task not in TASKS:
      raise KeyError(f"unknown task {task!r}; known: {sorted(TASKS)}")
    self.task = TASKS[task]
    self.model = mujoco.MjModel.from_xml_path(str(_assets() / self.task.xml))
    self.model.eq_solref[:] = (0.005, 1.0)
    self.model.eq_solimp[:, :3] = (0.95, 0.99, 0.001)
    self._pristine = self.model.__copy__()
    self.data = mujoco.MjData(self.model)
    self.size, self.render_views = size, render
    self.perturbation, self._noise, self._renderer = Perturbation(), None, None
    g = lambda n: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, n)
    self._box, self._table = g("red_box"), g("table")
    self._fingers = (g("vx300s_left/10_left_gripper_finger"), g("vx300s_right/10_right_gripper_finger"))
    self._links = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, f"vx300s_{s}/gripper_link")
                   for s in ("left", "right")]
    self._box_qpos = self.model.jnt_qposadr[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT,
                                                              "red_box_joint")]
    # The weld holds each mocap body at a fixed pose in its gripper link's frame; measured once
    # at the settled start, it maps link poses to the action's frame (state == action at rest).
    self._tool = None
    self.reset(0)
    self._tool = [(self.data.xmat[b].reshape(3, 3).T @ (self.data.mocap_pos[i] - self.data.xpos[b]),
                   _qmul(self.data.xquat[b], self.data.mocap_quat[i], conj_a=True))
                  for i, b in enumerate(self._links)]

  # ---- episode -------------------------------------------------------------------------
  def reset(self, seed: int, perturbation: Perturbation = Perturbation()) -> dict:
    self.close()
    self.model = self._pristine.__copy__()
    self.data = mujoco.MjData(self.model)
    self.perturbation, self._noise = perturbation, perturbation.rng(seed + 1)
    rng = np.random.RandomState(seed)              # gym-aloha's sample_box_pose ranges
    box = rng.uniform([0.0, 0.4, 0.05], [0.2, 0.6, 0.05])
    if perturbation.axis == "layout" and perturbation.level:
      box = box + perturbation.shift(seed, 3, 0.02, xy_only=True)
    d = self.data
    d.qpos[:16] = START_ARM_POSE
    d.qpos[self._box_qpos:self._box_qpos + 7] = np.concatenate([box, [1, 0, 0, 0]])
    start = [p.copy() for p in MOCAP_START]
    if perturbation.axis == "robot_init" and perturbation.level:
      start = [p + perturbation.shift(seed + i, 3, 0.03) for i, p in enumerate(start)]
    for i in range(2):
      d.mocap_pos[i], d.mocap_quat[i] = start[i], (1, 0, 0, 0)
    d.ctrl[:] = (GRIPPER_CLOSE, -GRIPPER_CLOSE, GRIPPER_CLOSE, -GRIPPER_CLOSE)
    mujoco.mj_forward(self.model, d)
    perturbation.after_reset(self.model, VIEWS, seed)
    for _ in range(SUBSTEPS * 5):                  # let the welds pull the arms to the start
      mujoco.mj_step(self.model, d)
    self.box_start, self.success = box, False
    return self.observation()

  def step(self, action: np.ndarray) -> dict:
    a = np.asarray(action, np.float64).reshape(2, 8)
    for i in range(2):
      q = a[i, 3:7]
      self.data.mocap_pos[i] = a[i, :3]
      self.data.mocap_quat[i] = q / max(np.linalg.norm(q), 1e-9)
    g = GRIPPER_CLOSE + np.clip(a[:, 7], 0, 1) * (GRIPPER_OPEN - GRIPPER_CLOSE)
    self.data.ctrl[:] = (g[0], -g[0], g[1], -g[1])
    for _ in range(SUBSTEPS):
      mujoco.mj_step(self.model, self.data)
    self.success = self.success or self.check_success()
    return self.observation()

  def _contacts(self) -> set[frozenset]:
    c = self.data.contact[:self.data.ncon]
    return {frozenset((int(a), int(b))) for a, b in zip(c.geom1, c.geom2)}

  def check_success(self) -> bool:
    """The cube is held by the left gripper alone, off the table (not latched). Stricter than
    gym-aloha's top reward, which also fires while both grippers still touch the cube."""
    pairs = self._contacts()
    return (frozenset((self._box, self._fingers[0])) in pairs
            and frozenset((self._box, self._fingers[1])) not in pairs
            and frozenset((self._box, self._table)) not in pairs)

  @property
  def instruction(self) -> str:
    return self.perturbation.instruction(self.task.instruction, self.task.paraphrases)

  # ---- expert --------------------------------------------------------------------------
  def expert(self):
    """ACT's scripted cube transfer as end-effector waypoints, at 25 Hz (privileged: it reads
    the cube's start position). Returns a policy of the step index it is called at."""
    s0 = self.observation()["state"]              # the settled start, in the action's frame
    box, meet = self.box_start, np.array([0.0, 0.5, 0.25])
    pick = _qmul(s0[11:15], _quat([0, 1, 0], -60))
    meet_left = _quat([1, 0, 0], 90)
    left = [(0, s0[:3], s0[3:7], 0), (50, meet + [-0.1, 0, -0.02], meet_left, 1),
            (130, meet + [0.02, 0, -0.02], meet_left, 1), (155, meet + [0.02, 0, -0.02], meet_left, 0),
            (180, meet + [-0.1, 0, -0.02], _quat(), 0),
            (200, meet + [-0.1, 0, -0.02], _quat(), 0)]
    right = [(0, s0[8:11], s0[11:15], 0), (45, box + [0, 0, 0.08], pick, 1),
             (65, box + [0, 0, -0.015], pick, 1), (85, box + [0, 0, -0.015], pick, 0),
             (100, meet + [0.05, 0, 0], pick, 0), (110, meet, pick, 0), (155, meet, pick, 1),
             (180, meet + [0.1, 0, 0], pick, 1), (200, meet + [0.1, 0, 0], pick, 1)]
    step = {"t": 0}

    def interp(way, t):
      for (t0, p0, q0, g0), (t1, p1, q1, g1) in zip(way, way[1:]):
        if t0 <= t <= t1:
          f = (t - t0) / (t1 - t0)
          q = (1 - f) * np.asarray(q0) + f * np.asarray(q1)
          return np.concatenate([(1 - f) * np.asarray(p0) + f * np.asarray(p1), q / np.linalg.norm(q),
                                 [(1 - f) * g0 + f * g1]])
      t1, p1, q1, g1 = way[-1]
      return np.concatenate([p1, q1, [g1]])

    def policy(_obs):
      t, step["t"] = step["t"] / RATE, step["t"] + 1
      return np.concatenate([interp(left, t), interp(right, t)]).astype(np.float32)

    return policy

  # ---- observation ---------------------------------------------------------------------
  def observation(self) -> dict:
    parts = []
    for i, body in enumerate(self._links):
      opening = (self.data.qpos[8 * i + 6] - GRIPPER_CLOSE) / (GRIPPER_OPEN - GRIPPER_CLOSE)
      pos, quat = self.data.xpos[body], self.data.xquat[body]
      if self._tool is not None:
        off, rot = self._tool[i]
        pos, quat = pos + self.data.xmat[body].reshape(3, 3) @ off, _qmul(quat, rot)
      parts += [pos, quat * np.sign(quat[0] or 1.0), [opening]]
    out = {"state": np.concatenate(parts).astype(np.float32)}
    if self.render_views:
      out["views"] = {v: self._render(v) for v in VIEWS}
    return self.perturbation.observe(out, self._noise)

  def _render(self, camera: str) -> np.ndarray:
    if self._renderer is None:
      self._renderer = mujoco.Renderer(self.model, *self.size)
    self._renderer.update_scene(self.data, camera=camera)
    self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    return self._renderer.render().copy()

  def close(self) -> None:
    if self._renderer is not None:
      self._renderer.close()
      self._renderer = None
