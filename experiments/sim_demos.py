"""Scripted-expert demonstrations from the simulation suite, exported as LeRobot v3.0.

    python -m experiments.sim_demos --out runs/sim/lerobot --episodes 10

Each episode is one seed of one task (seeds fix object and goal layouts) rolled out by the
task's scripted expert with its rendered views (2 for Sawyer, 3 for ALOHA); only successful
episodes are kept, and the summary says how many were not. The folder converts with
`python -m experiments.write_shards --embodiment metaworld_sawyer` (or `aloha_sim` for
`--tasks transfer-cube`).
"""

from __future__ import annotations

import dataclasses

import tyro

from envs import closed_loop, metaworld_suite, suite_of
from input_pipeline import embodiments, lerobot_write


@dataclasses.dataclass(frozen=True)
class Args:
  out: str
  tasks: tuple[str, ...] = tuple(metaworld_suite.TASKS)   # or "transfer-cube" (ALOHA)
  episodes: int = 10      # per task
  seed: int = 0
  height: int = 96
  width: int = 128


def demos(a: Args) -> tuple[list[lerobot_write.Episode], dict[str, int]]:
  """Expert episodes of every task (one suite per call: one embodiment per dataset)."""
  suites = {suite_of(t)[0].EMBODIMENT for t in a.tasks}
  if len(suites) > 1:
    raise ValueError(f"tasks {a.tasks} span embodiments {sorted(suites)}; one dataset each")
  episodes, failed = [], {}
  for task in a.tasks:
    mod, env_cls = suite_of(task)
    specs = [closed_loop.EpisodeSpec(task, a.seed + k) for k in range(a.episodes)]
    make = lambda t: env_cls(t, size=(a.height, a.width))
    for ep in closed_loop.run(make, specs, closed_loop.ExpertPolicy(), record=True):
      if not ep.success:
        failed[task] = failed.get(task, 0) + 1
        continue
      episodes.append(lerobot_write.Episode(
          mod.TASKS[task].instruction, {"observation.state": ep.states, "action": ep.actions},
          {mod.VIEW_KEYS[v]: x for v, x in ep.views.items()}))
  return episodes, failed


def main(a: Args) -> dict:
  episodes, failed = demos(a)
  emb = suite_of(a.tasks[0])[0].EMBODIMENT
  lerobot_write.write(a.out, episodes, fps=embodiments.get(emb).fps, version="v3.0", robot_type=emb)
  summary = {"episodes": len(episodes), "frames": sum(e.length for e in episodes),
             "failed": failed}
  print(summary)
  return summary


if __name__ == "__main__":
  main(tyro.cli(Args))
