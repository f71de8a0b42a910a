"""Small generated datasets shared by the data tests."""

from pathlib import Path

import numpy as np

from input_pipeline import convert, embodiments, lerobot, lerobot_write, normalization, synthetic


def lerobot_dataset(root: Path, name: str, version: str, num: int = 4, seed: int = 0,
                    length=(40, 60), size=(48, 64)) -> Path:
  emb = embodiments.get(name)
  return lerobot_write.write(root / f"{name}-{version}", synthetic.episodes(emb, num, length, seed, size),
                             fps=15, version=version)


def shard(root: Path, name: str, version: str = "v3.0", num: int = 4, seed: int = 0,
          length=(40, 60)) -> Path:
  src = lerobot_dataset(root, name, version, num, seed, length)
  out = root / f"shard-{name}-{version}-{seed}"
  convert.convert(lerobot.LeRobotReader(src), embodiments.get(name), out, height=64, width=96,
                  progress=False)
  return out


def sawyer_stats(seed: int = 0) -> normalization.EmbodimentStats:
  """Statistics of random Sawyer states and actions, for a policy of an untrained model."""
  emb = embodiments.get("metaworld_sawyer")
  rng = np.random.default_rng(seed)
  s = emb.canonical_state(rng.uniform(-0.3, 0.3, (50, 4)).astype(np.float32))
  a, _ = emb.canonical_action(rng.uniform(-1, 1, (50, 4)).astype(np.float32), s)
  return normalization.EmbodimentStats(normalization.compute(s, emb.state_mask),
                                       normalization.compute(a, emb.action_mask))
