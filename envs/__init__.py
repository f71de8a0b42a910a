"""Simulated manipulation environments: tasks, scripted experts, success checks, cameras.

Two suites with one interface (`reset(seed, perturbation)`, `step(action)`, `expert()`,
`check_success()`, `instruction`, `task.max_steps`, `close()`), and per suite module the
constants a policy needs: EMBODIMENT, VIEWS, VIEW_KEYS, ACTION_LOW / ACTION_HIGH, TASKS.
Rendering is offscreen through EGL; the choice must precede any `import mujoco`.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")


def suite_of(task: str):
  """(suite module, env class) of a task name: Meta-World Sawyer or simulated ALOHA."""
  from envs import aloha_suite, metaworld_suite
  for mod, env in ((metaworld_suite, metaworld_suite.SawyerTask), (aloha_suite, aloha_suite.AlohaTask)):
    if task in mod.TASKS:
      return mod, env
  raise KeyError(f"unknown task {task!r}; known: "
                 f"{sorted(metaworld_suite.TASKS) + sorted(aloha_suite.TASKS)}")
