"""Scripted-expert demonstrations from the simulation suite, exported as LeRobot v3.0.

    python -m experiments.sim_demos --out runs/sim/lerobot --episodes 10

Each episode is one seed of one task (seeds fix object and goal layouts) rolled out by the
task's scripted expert with two rendered views; only successful episodes are kept, and the
summary says how many were not. The folder converts with
`python -m experiments.write_shards --embodiment metaworld_sawyer`.
"""

from __future__ import annotations

import dataclasses

import tyro

from envs import metaworld_suite as suite
from input_pipeline import lerobot_write


@dataclasses.dataclass(frozen=True)
class Args:
  out: str
  tasks: tuple[str, ...] = tuple(suite.TASKS)
  episodes: int = 10      # per task
  seed: int = 0
  height: int = 96
  width: int = 128


def demos(a: Args) -> tuple[list[lerobot_write.Episode], dict[str, int]]:
  episodes, failed = [], {}
  for task in a.tasks:
    env = suite.SawyerTask(task, size=(a.height, a.width))
    for k in range(a.episodes):
      r = suite.rollout(env, a.seed + k)
      if not r["success"]:
        failed[task] = failed.get(task, 0) + 1
        continue
      episodes.append(lerobot_write.Episode(
          env.task.instruction, {"observation.state": r["state"], "action": r["action"]},
          {f"observation.images.{'gripper' if v == 'gripperPOV' else v}": x
           for v, x in r["views"].items()}))
    env.close()
  return episodes, failed


def main(a: Args) -> dict:
  episodes, failed = demos(a)
  lerobot_write.write(a.out, episodes, fps=80, version="v3.0", robot_type="sawyer")
  summary = {"episodes": len(episodes), "frames": sum(e.length for e in episodes),
             "failed": failed}
  print(summary)
  return summary


if __name__ == "__main__":
  main(tyro.cli(Args))
