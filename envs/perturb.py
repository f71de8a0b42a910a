"""Perturbation axes in the spirit of LIBERO-Plus, each with levels 0 (none) to 3.

An axis changes one factor of an episode and nothing else; the draw is seeded by (episode
seed, axis), so level k of an episode is a fixed, repeatable scene:

* camera     — each view camera moved 2.5 cm x level and turned 4° x level about a random axis;
* robot_init — the hand starts 3 cm x level away from its default start;
* language   — the instruction replaced by paraphrase `level` of the task;
* light      — lights dimmed by 20% x level and their direction turned;
* texture    — table, floor and wall materials (or geom colours) tinted towards a random
               colour (level / 4);
* noise      — Gaussian pixel noise (σ = 6 x level grey levels) and state noise (4 mm x level);
* layout     — object and goal positions shifted 2 cm x level in x/y (the task's own targets
               follow, so success stays reachable).

Environments call `before_reset` (changes the task's sampled layout and hand start),
`after_reset` (changes the compiled MuJoCo model: cameras, lights, materials) and `observe`.
"""

from __future__ import annotations

import dataclasses
import zlib

import mujoco
import numpy as np

AXES = ("camera", "robot_init", "language", "light", "texture", "noise", "layout")
LEVELS = (0, 1, 2, 3)
SURFACES = ("table", "floor", "wall")  # material-name fragments the texture axis tints


def _unit(rng: np.random.Generator, n: int = 3) -> np.ndarray:
  v = rng.standard_normal(n)
  return v / np.linalg.norm(v)


@dataclasses.dataclass(frozen=True)
class Perturbation:
  axis: str = "none"
  level: int = 0

  def __post_init__(self):
    if self.axis != "none" and self.axis not in AXES:
      raise ValueError(f"unknown perturbation axis {self.axis!r}; known: {AXES}")
    if self.level not in LEVELS:
      raise ValueError(f"perturbation level {self.level} outside {LEVELS}")

  @classmethod
  def parse(cls, text: str) -> "Perturbation":
    """"camera:2" -> Perturbation("camera", 2); "none" -> no perturbation."""
    if text in ("", "none"):
      return cls()
    axis, _, level = text.partition(":")
    return cls(axis, int(level or 1))

  @property
  def active(self) -> bool:
    return self.axis != "none" and self.level > 0

  def label(self) -> str:
    return f"{self.axis}:{self.level}" if self.active else "none"

  def rng(self, seed: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(self.axis.encode()), 7])

  # ---- hooks -----------------------------------------------------------------------------
  def instruction(self, original: str, paraphrases: tuple[str, ...]) -> str:
    if self.axis != "language" or not self.level:
      return original
    if len(paraphrases) < self.level:
      raise ValueError(f"language level {self.level} needs {self.level} paraphrases of "
                       f"{original!r}, the task has {len(paraphrases)}")
    return paraphrases[self.level - 1]

  def shift(self, seed: int, n: int, metres_per_level: float, xy_only: bool = False) -> np.ndarray:
    """A seeded offset of norm level x metres_per_level (per 3-vector when n > 3)."""
    rng = self.rng(seed)
    out = np.zeros(n)
    for i in range(0, n, 3):
      d = _unit(rng, min(3, n - i))
      if xy_only and d.size == 3:
        d[2] = 0.0
        d /= max(np.linalg.norm(d), 1e-9)
      out[i:i + d.size] = d * self.level * metres_per_level
    return out

  def after_reset(self, model, cameras: tuple[str, ...], seed: int) -> None:
    """Edit the compiled MuJoCo model in place (cameras, lights, materials)."""
    if not self.active:
      return
    rng, k = self.rng(seed), self.level
    if self.axis == "camera":
      for name in cameras:
        cam = model.camera(name)
        move = _unit(rng) * 0.025 * k
        turn, r = np.zeros(4), np.zeros(9)
        mujoco.mju_axisAngle2Quat(turn, _unit(rng), np.deg2rad(4.0 * k))
        mujoco.mju_quat2Mat(r, turn)
        cam.pos[:] = cam.pos + move
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, turn, cam.quat)
        cam.quat[:] = quat
        # Tracking cameras are placed from their initial world-frame offset and orientation.
        model.cam_pos0[cam.id] = model.cam_pos0[cam.id] + move
        model.cam_mat0[cam.id] = (r.reshape(3, 3) @ model.cam_mat0[cam.id].reshape(3, 3)).reshape(-1)
    elif self.axis == "light":
      for i in range(model.nlight):
        model.light_diffuse[i] *= max(0.0, 1.0 - 0.2 * k)
        model.light_ambient[i] *= max(0.0, 1.0 - 0.2 * k)
        d = model.light_dir[i] + _unit(rng) * 0.3 * k
        model.light_dir[i] = d / np.linalg.norm(d)
    elif self.axis == "texture":
      for i in range(model.nmat):
        if any(s in model.mat(i).name for s in SURFACES):
          tint = rng.uniform(0.1, 1.0, 3)
          model.mat_rgba[i, :3] = (1 - k / 4) * model.mat_rgba[i, :3] + (k / 4) * tint
      for i in range(model.ngeom):   # surfaces coloured by their geom, not a material
        if model.geom_matid[i] < 0 and any(s in model.geom(i).name for s in SURFACES):
          tint = rng.uniform(0.1, 1.0, 3)
          model.geom_rgba[i, :3] = (1 - k / 4) * model.geom_rgba[i, :3] + (k / 4) * tint

  def observe(self, obs: dict, rng: np.random.Generator) -> dict:
    if self.axis != "noise" or not self.level:
      return obs
    out = dict(obs, state=(obs["state"] + rng.normal(0, 0.004 * self.level, obs["state"].shape)
                           ).astype(np.float32))
    if "views" in obs:
      out["views"] = {v: np.clip(x + rng.normal(0, 6.0 * self.level, x.shape), 0, 255).astype(np.uint8)
                      for v, x in obs["views"].items()}
    return out
