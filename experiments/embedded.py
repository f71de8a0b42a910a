"""The embedded default dataset: simulated and generated LeRobot v3.0 datasets -> shards -> latents.

Three sources over two categories, so the mixture, masks and canvas layouts are all
exercised: Meta-World Sawyer demonstrations from the simulation suite's scripted experts
(single arm, 2 rendered views, `SIM_TASKS` x `SIM_EPISODES` seeds), a bimanual joint-space
robot (robotwin_aloha, 3 views) and UMI grippers (2 views, actions from the next pose); the
last two have `input_pipeline.synthetic` scenes that move with the state. Built once per
folder; a rebuild happens only when the recipe below changes (its hash is stored). Seeds
from `HELD_OUT_SEED` on are never used for demonstrations: evaluation runs there.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

from input_pipeline import convert, embodiments, latents, lerobot, lerobot_write, stand_ins, synthetic
from input_pipeline.shards import Shard

SIM_TASKS = ("reach-v3", "button-press-topdown-v3", "drawer-open-v3", "window-open-v3")
SIM_EPISODES = 6        # per task, seeds 0..5
HELD_OUT_SEED = 1000
SYNTHETIC = {"robotwin_aloha": 8, "umi": 6}   # episodes each
LENGTH = (60, 100)
VIEW_SIZE = (96, 128)


def _sim_episodes(progress: bool) -> list[lerobot_write.Episode]:
  from experiments import sim_demos  # MuJoCo only when the dataset is (re)built
  if progress:
    print(f"rendering expert demonstrations: {len(SIM_TASKS)} Meta-World tasks x "
          f"{SIM_EPISODES} seeds (about a minute on 2 cores)", flush=True)
  episodes, failed = sim_demos.demos(sim_demos.Args(out="", tasks=SIM_TASKS, episodes=SIM_EPISODES,
                                                    height=VIEW_SIZE[0], width=VIEW_SIZE[1]))
  if failed:
    raise RuntimeError(f"scripted experts failed on seeds of {failed}; the recipe expects all")
  return episodes


def build(root, height: int, width: int, latent_channels: int, stride: int = 16,
          progress: bool = True) -> list[str]:
  root = Path(root)
  recipe = dict(SIM=[SIM_TASKS, SIM_EPISODES], SYNTHETIC=SYNTHETIC, LENGTH=LENGTH,
                VIEW=VIEW_SIZE, h=height, w=width, c=latent_channels, s=stride)
  tag = hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:12]
  marker = root / f"built-{tag}.json"
  names = ("metaworld_sawyer", *SYNTHETIC)
  shards = [str(root / "shards" / name) for name in names]
  if marker.exists():
    return shards
  for stale in ("lerobot", "shards"):        # an older recipe's files must not mix in
    shutil.rmtree(root / stale, ignore_errors=True)
  encode, fp = stand_ins.projection_encoder(latent_channels, stride)
  for seed, name in enumerate(names):
    emb = embodiments.get(name)
    if name == "metaworld_sawyer":
      eps, fps = _sim_episodes(progress), emb.fps
    else:
      eps, fps = synthetic.episodes(emb, SYNTHETIC[name], LENGTH, seed=seed, size=VIEW_SIZE), 15
    src = lerobot_write.write(root / "lerobot" / name, eps, fps=fps, version="v3.0", robot_type=name)
    convert.convert(lerobot.LeRobotReader(src), emb, root / "shards" / name, height=height,
                    width=width, progress=progress)
    latents.write(Shard.open(root / "shards" / name), encode, fp, batch_size=64)
  marker.write_text(json.dumps({"recipe": recipe, "shards": shards, "encoder": fp}))
  return shards


def latent_encoder(latent_channels: int, stride: int = 16) -> str:
  return stand_ins.projection_encoder(latent_channels, stride)[1]
