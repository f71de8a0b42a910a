"""Convert one dataset on disk into a canonical shard, with a progress bar and a summary.

    python -m experiments.write_shards --source path/to/lerobot_ds --embodiment robotwin_aloha \
        --out shards/robotwin
    python -m experiments.write_shards --source libero_spatial.hdf5 --format hdf5 --fps 20 \
        --embodiment libero_franka --out shards/libero --flip-views agentview_rgb

Prints a table of episodes, frames, hours and rejected episodes, then each rejection's
episode, field and reason; the manifest in `--out` keeps all of it.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import tyro
from rich.console import Console
from rich.table import Table

from input_pipeline import convert, embodiments, hdf5, lerobot


@dataclasses.dataclass(frozen=True)
class Args:
  source: str
  embodiment: str
  out: str
  format: Literal["lerobot", "hdf5"] = "lerobot"
  name: str | None = None
  height: int = 256
  width: int = 384
  jpeg_quality: int = 90
  norm: Literal["zscore", "minmax"] = "zscore"
  fps: float | None = None         # hdf5 only (LeRobot reads it from info.json)
  task: str | None = None          # hdf5 only, when the file carries no instruction
  flip_views: tuple[str, ...] = ()  # hdf5 only: views stored upside down (LIBERO)
  state_keys: tuple[str, ...] = ()  # override the embodiment's native keys (hdf5 obs keys)
  action_keys: tuple[str, ...] = ()
  view_keys: tuple[str, ...] = ()


def main(a: Args) -> dict:
  emb = embodiments.get(a.embodiment)
  overrides = {k: v for k, v in (("state_keys", a.state_keys), ("action_keys", a.action_keys),
                                 ("views", a.view_keys)) if v}
  emb = dataclasses.replace(emb, **overrides) if overrides else emb
  if a.format == "lerobot":
    reader = lerobot.LeRobotReader(a.source, a.name)
  else:
    if a.fps is None:
      raise SystemExit("--fps is required for hdf5 sources")
    reader = hdf5.Hdf5Reader(a.source, a.fps, a.task, a.name, a.flip_views)
  m = convert.convert(reader, emb, a.out, height=a.height, width=a.width, norm_mode=a.norm,
                      jpeg_quality=a.jpeg_quality, fmt=a.format)
  console = Console()
  table = Table(title=f"canonical shard {a.out}")
  for col in ("dataset", "embodiment", "episodes", "frames", "hours", "rejected"):
    table.add_column(col, justify="right" if col not in ("dataset", "embodiment") else "left")
  for row in convert.summary_rows([m]):
    table.add_row(*map(str, row))
  console.print(table)
  for r in m["rejected"]:
    console.print(f"rejected episode {r['episode']}: {r['field']}: {r['reason']}")
  return m


if __name__ == "__main__":
  main(tyro.cli(Args))
