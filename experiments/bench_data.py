"""Input-pipeline throughput: samples/s from canonical shards, cached latents vs JPEG frames.

    python -m experiments.bench_data --workers 0 2

Generates a 3-view bimanual LeRobot v3.0 dataset (real mp4), converts it to a canonical
shard at the wam-5b canvas (256 x 384), caches [16, 24, 48] bf16 latents with the projection
encoder, then times full batches (11 frames or latents per sample, 32x80 chunk, masks,
normalisation) after a warm-up. Target: >= 256 samples/s with cached latents on 2 cores.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import tyro

from experiments import benchlog
from input_pipeline import (convert, embodiments, latents, lerobot, lerobot_write, pipeline,
                            stand_ins, synthetic)
from input_pipeline.shards import Shard


@dataclasses.dataclass(frozen=True)
class Args:
  episodes: int = 8
  batch: int = 32
  batches: int = 60
  warmup: int = 30  # > grain's prefetch buffer (500 elements), so timing sees steady state
  workers: tuple[int, ...] = (0, 2)
  embodiment: str = "robotwin_aloha"
  out: str | None = None
  root: str | None = None  # keep the generated data here (default: a temporary folder)


def build(root: Path, a: Args) -> str:
  emb = embodiments.get(a.embodiment)
  src, dst = root / "lerobot", root / "shard"
  if not (dst / latents.MANIFEST).exists():
    lerobot_write.write(src, synthetic.episodes(emb, a.episodes, (100, 140), size=(240, 320)),
                        fps=15, version="v3.0")
    convert.convert(lerobot.LeRobotReader(src), emb, dst, progress=False)
    fn, fp = stand_ins.projection_encoder()
    latents.write(Shard.open(dst), fn, fp, batch_size=64)
  return str(dst)


def time_path(shard: str, a: Args, use_latents: bool, workers: int) -> dict:
  cfg = pipeline.DataConfig(shards=(shard,), global_batch=a.batch, latents=use_latents,
                            worker_count=workers)
  it = pipeline.DataIterator(cfg)
  for _ in range(a.warmup):
    next(it)
  t0 = time.perf_counter()
  for _ in range(a.batches):
    next(it)
  dt = time.perf_counter() - t0
  it.close()
  n = a.batches * a.batch
  return {"bench": "data", "path": "latents" if use_latents else "jpeg", "workers": workers,
          "batch": a.batch, "samples_per_s": round(n / dt, 1), "ms_per_batch": round(1e3 * dt / a.batches, 1)}


def main(a: Args) -> list[dict]:
  with tempfile.TemporaryDirectory() as tmp:
    shard = build(Path(a.root or tmp), a)
    return [benchlog.emit(time_path(shard, a, lat, w), a.out)
            for lat in (True, False) for w in a.workers]


if __name__ == "__main__":
  main(tyro.cli(Args))
