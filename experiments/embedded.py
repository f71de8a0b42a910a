"""The embedded default dataset: generated LeRobot v3.0 datasets -> canonical shards -> latents.

Three sources over two categories so the mixture, masks and canvas layouts are all
exercised: a bimanual joint-space robot (robotwin_aloha, 3 views), a single-arm EEF robot
(libero_franka, 2 views) and UMI grippers (2 views, actions from the next pose). Built once
per folder; a rebuild happens only when the recipe below changes (its hash is stored).
Until the simulation suite provides rendered demonstrations, frames come from
`input_pipeline.synthetic` scenes that move with the state.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from input_pipeline import convert, embodiments, latents, lerobot, lerobot_write, stand_ins, synthetic
from input_pipeline.shards import Shard

RECIPE = {"robotwin_aloha": 12, "libero_franka": 12, "umi": 6}   # episodes each
LENGTH = (60, 100)
VIEW_SIZE = (96, 128)


def build(root, height: int, width: int, latent_channels: int, stride: int = 16,
          progress: bool = True) -> list[str]:
  root = Path(root)
  recipe = dict(RECIPE=RECIPE, LENGTH=LENGTH, VIEW=VIEW_SIZE, h=height, w=width,
                c=latent_channels, s=stride)
  tag = hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:12]
  marker = root / f"built-{tag}.json"
  shards = [str(root / "shards" / name) for name in RECIPE]
  if marker.exists():
    return shards
  encode, fp = stand_ins.projection_encoder(latent_channels, stride)
  for seed, (name, num) in enumerate(RECIPE.items()):
    emb = embodiments.get(name)
    src = lerobot_write.write(root / "lerobot" / name,
                              synthetic.episodes(emb, num, LENGTH, seed=seed, size=VIEW_SIZE),
                              fps=15, version="v3.0", robot_type=name)
    convert.convert(lerobot.LeRobotReader(src), emb, root / "shards" / name, height=height,
                    width=width, progress=progress)
    latents.write(Shard.open(root / "shards" / name), encode, fp, batch_size=64)
  marker.write_text(json.dumps({"recipe": recipe, "shards": shards, "encoder": fp}))
  return shards


def latent_encoder(latent_channels: int, stride: int = 16) -> str:
  return stand_ins.projection_encoder(latent_channels, stride)[1]
