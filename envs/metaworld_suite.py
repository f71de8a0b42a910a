"""Single-arm tasks on Meta-World's Sawyer (MuJoCo): instruction, two cameras, expert, success.

Meta-World ships the robot model, the task physics, a scripted expert per task and a success
check; this module gives them one interface: `reset(seed)` / `step(action)` return the
native state (hand position, gripper opening) and, when asked, rendered views. The native
action is Meta-World's: hand displacement in [-1, 1] (x 1 cm per step) and gripper effort
(-1 open, +1 close). Rendering is offscreen (`MUJOCO_GL=egl`), shadows and reflections off.
"""

from __future__ import annotations

import dataclasses
import os
import warnings

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from envs.perturb import Perturbation  # noqa: E402

# Meta-World's experts warn on every call that their gains exceed the action box (clipped).
warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")

ACTION_SCALE = 0.01  # metres of hand motion per unit of action (Meta-World's action_scale)


@dataclasses.dataclass(frozen=True)
class Task:
  name: str          # Meta-World v3 task id
  instruction: str
  policy: str        # metaworld.policies class name
  paraphrases: tuple[str, ...] = ()  # the language perturbation's levels 1..3
  max_steps: int = 200


TASKS: dict[str, Task] = {t.name: t for t in (
    Task("reach-v3", "reach the red target", "SawyerReachV3Policy",
         ("move the gripper to the red target", "go to the red goal",
          "bring your hand to the red marker")),
    Task("push-v3", "push the puck to the goal", "SawyerPushV3Policy",
         ("slide the puck to the target", "move the puck over to the goal by pushing it",
          "shove the disc onto the marked spot")),
    Task("pick-place-v3", "pick up the puck and place it at the goal", "SawyerPickPlaceV3Policy",
         ("grasp the puck and put it on the target", "lift the puck and set it down at the goal",
          "take the disc and drop it at the marked point")),
    Task("drawer-open-v3", "open the drawer", "SawyerDrawerOpenV3Policy",
         ("pull the drawer open", "slide the drawer out", "pull out the drawer by its handle")),
    Task("button-press-topdown-v3", "press the button from the top",
         "SawyerButtonPressTopdownV3Policy",
         ("push the button down", "press down on the button from above",
          "hit the button with a downward press")),
    Task("door-open-v3", "open the door", "SawyerDoorOpenV3Policy",
         ("swing the door open", "pull the door open by its handle", "open up the cabinet door")),
    Task("window-open-v3", "slide the window open", "SawyerWindowOpenV3Policy",
         ("open the window", "push the window sideways to open it",
          "slide the window pane to the open position")),
)}
VIEWS = ("corner", "gripperPOV")
EMBODIMENT = "metaworld_sawyer"   # input_pipeline's registry entry for this robot
VIEW_KEYS = {"corner": "observation.images.corner", "gripperPOV": "observation.images.gripper"}
ACTION_LOW, ACTION_HIGH = -np.ones(4, np.float32), np.ones(4, np.float32)


class SawyerTask:
  def __init__(self, task: str, size: tuple[int, int] = (96, 128), render: bool = True):
    from metaworld import policies
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE as ENVS
    if task not in TASKS:
      raise KeyError(f"unknown task {task!r}; known: {sorted(TASKS)}")
    self.task = TASKS[task]
    self._make = lambda seed: ENVS[f"{task}-goal-observable"](seed=seed)
    self._policy_cls = getattr(policies, self.task.policy)
    self.size, self.render_views = size, render
    self.env = self._make(0)
    self.perturbation, self._noise = Perturbation(), None
    self._renderer = None

  # ---- episode -------------------------------------------------------------------------
  def reset(self, seed: int, perturbation: Perturbation = Perturbation()) -> dict:
    self.env = self._make(seed)          # the seed fixes the object and goal layout
    self.perturbation, self._noise = perturbation, perturbation.rng(seed + 1)
    if perturbation.axis == "layout" and perturbation.level:
      vec = self.env._last_rand_vec     # frozen per seed; reset_model derives the targets
      self.env._last_rand_vec = vec + perturbation.shift(seed, vec.size, 0.02, xy_only=True)
    if perturbation.axis == "robot_init" and perturbation.level:
      self.env.hand_init_pos = self.env.hand_init_pos + perturbation.shift(seed, 3, 0.03)
    with warnings.catch_warnings():
      warnings.simplefilter("ignore")
      self._obs, _ = self.env.reset(seed=seed)
    perturbation.after_reset(self.env.model, VIEWS, seed)
    mujoco.mj_forward(self.env.model, self.env.data)  # camera/light poses from the edited model
    self.success = False
    return self.observation()

  @property
  def instruction(self) -> str:
    return self.perturbation.instruction(self.task.instruction, self.task.paraphrases)

  def step(self, action: np.ndarray) -> dict:
    action = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
    self._obs, _, _, _, info = self.env.step(action)
    self.success = self.success or bool(info["success"])
    return self.observation()

  def expert(self):
    """The task's scripted expert as a policy. It is privileged: it reads the simulator's full
    39-D observation (object and goal poses), not the observation dict it is handed."""
    policy = self._policy_cls()
    return lambda _obs: np.clip(policy.get_action(self._obs), -1.0, 1.0)

  def check_success(self) -> bool:
    """Meta-World's success predicate on the current physics state (not latched)."""
    _, info = self.env.evaluate_state(self._obs, np.zeros(4))
    return bool(info["success"])

  # ---- observation ---------------------------------------------------------------------
  def observation(self) -> dict:
    out = {"state": np.asarray(self._obs[:4], np.float32)}   # hand xyz (m), gripper 0..1
    if self.render_views:
      out["views"] = {v: self._render(v) for v in VIEWS}
    return self.perturbation.observe(out, self._noise)

  def _render(self, camera: str) -> np.ndarray:
    if self._renderer is None or self._renderer_model is not self.env.model:
      self.close()
      self._renderer = mujoco.Renderer(self.env.model, *self.size)
      self._renderer_model = self.env.model
    self._renderer.update_scene(self.env.data, camera=camera)
    self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    img = self._renderer.render()
    return np.ascontiguousarray(img[::-1]) if camera.startswith("corner") else img  # corner is upside down

  def close(self) -> None:
    if self._renderer is not None:
      self._renderer.close()
      self._renderer = None


def rollout(env: SawyerTask, seed: int, policy=None, max_steps: int | None = None,
            perturbation: Perturbation = Perturbation()) -> dict:
  """One episode on `env` (the lockstep runner with one episode): arrays of states, actions,
  views; `policy(obs) -> action`, or the expert when None."""
  from envs import closed_loop
  pol = closed_loop.ExpertPolicy() if policy is None else closed_loop.StepPolicy(policy)
  ep = closed_loop.run(lambda _: env, [closed_loop.EpisodeSpec(env.task.name, seed, perturbation)],
                       pol, 1, max_steps, record=env.render_views)[0]
  return {"state": ep.states, "action": ep.actions, "success": ep.success, "views": ep.views,
          "steps": ep.steps}
