"""The training entry point: one `Experiment`, named presets, sharded steps, resumable runs.

    python -m experiments.train demo                      # the README's main job
    python -m experiments.train pretrain-phase1 --shards shards/a shards/b --workdir runs/p1
    python -m experiments.train demo --steps 50 --global-batch 4   # any field overrides

A run builds (or reuses) the data, fills the text cache, initialises the model (or restores
`--init-from`, e.g. an `import-wan` checkpoint), and trains with a progress bar, TensorBoard
events (loss terms, lr, grad norm, samples/s, MFU estimate, cache stats), periodic
checkpoints holding state + data-iterator state + statistics + config, and a final summary.
Re-running the same command resumes from the latest checkpoint, bit-exactly on CPU.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np
import tqdm
import tyro
from flax import nnx
from rich.console import Console
from rich.table import Table
from tensorboardX import SummaryWriter

from checkpoints.manager import TrainCheckpointer
from checkpoints.params_io import restore_model
from experiments import compile_cache, embedded, flops, loop, open_loop
from input_pipeline import assemble, pipeline, stand_ins
from input_pipeline.window import WindowConfig
from sharding import distributed, mesh as mesh_lib, partition, rules as rules_lib
from wam_jax import configs, inference, train
from wam_jax import batch as batch_lib
from wam_jax.batch import SOURCES, observation
from wam_jax.model import WorldActionModel


@dataclasses.dataclass(frozen=True)
class Experiment:
  model: str = "tiny"
  num_layers: int | None = None
  remat: str | None = None
  loss: configs.LossConfig = configs.LossConfig()
  optim: configs.OptimConfig = configs.OptimConfig()
  shards: tuple[str, ...] = ()          # empty: the embedded dataset, built under data_root
  data_root: str = "runs/embedded"
  latent_encoder: str | None = None     # fingerprint the shards' cached latents must carry
  global_batch: int = 8
  # Mixture weights in batch.SOURCES order (robot, umi, ego2robot, ego).
  category_weights: tuple[float, float, float, float] = (0.8, 0.08, 0.1, 0.02)
  episode_cap: int = 2000
  workers: int = 0
  steps: int = 300
  epochs: float | None = None           # post-training: steps = epochs x valid starts / batch
  workdir: str = "runs/demo"
  save_every: int = 100
  log_every: int = 10
  keep: int = 3
  mesh: tuple[int, int, int] = (1, -1, 1)   # (data, fsdp, tensor); -1: the remaining devices
  rules: tuple[str, ...] = ()           # logical-axis rule overrides, e.g. mlp=none embed=fsdp
  seed: int = 0
  init_from: str | None = None
  peak_flops: float = 0.0               # per device, for MFU; 0: not reported
  eval_flow_steps: int = 10
  # Closed-loop check after training (simulation suite, held-out seeds, against random).
  closed_loop_tasks: tuple[str, ...] = ()
  closed_loop_episodes: int = 4
  closed_loop_max_steps: int = 120
  descriptor_every: int = 0             # one sample in N carries a 4D teacher descriptor
  # Multi-process start (else WAM_COORDINATOR / WAM_NUM_PROCESSES / WAM_PROCESS_ID, or JAX's
  # cluster detection): one process per host; each reads only its share of every batch.
  coordinator: str | None = None
  num_processes: int | None = None
  process_id: int | None = None
  compile_cache: str | None = None      # XLA's on-disk cache (`compile_cache`; "": off)


def _posttrain(epochs: float, rtc: int = 0, **kw) -> Experiment:
  """Post-training shape; the normalisation mode is chosen when the shards are written."""
  return Experiment(model="wam-5b", global_batch=16, epochs=epochs, workers=8,
                    loss=configs.LossConfig(rtc_max_prefix=rtc), save_every=1000,
                    optim=configs.OptimConfig(learning_rate=5e-5), **kw)


PRESETS: dict[str, tuple[str, Experiment]] = {
    "demo": ("Tiny model on the embedded dataset, CPU, a few minutes: `python -m "
             "experiments.train demo`. Builds the data (Meta-World expert demonstrations + "
             "generated bimanual/UMI episodes), trains 300 steps at batch 8 and prints a falling "
             "loss, checkpoints in runs/demo, the open-loop action error per component group, "
             "and closed-loop success on two held-out-seed tasks against the random policy.",
             Experiment(optim=configs.OptimConfig(learning_rate=2e-3, total_steps=300,
                                                  warmup_fraction=0.05),
                        closed_loop_tasks=("button-press-topdown-v3", "drawer-open-v3"))),
    "pretrain-phase1": ("wam-5b pretraining without L_4D (paper Table 4): AdamW 5e-5, wd 1e-2, "
                        "5% warm-up + cosine, batch 16 per device, 235K steps: `python -m "
                        "experiments.train pretrain-phase1 --shards ... --init-from runs/wam5b-init`.",
                        Experiment(model="wam-5b", global_batch=16, steps=235_000, workers=8,
                                   save_every=2000, optim=configs.OptimConfig(total_steps=245_000),
                                   workdir="runs/pretrain")),
    "pretrain-phase2": ("Continue phase 1 for 10K steps adding L_4D (weight 0.1) on the samples "
                        "with a cached 4D descriptor: `python -m experiments.train pretrain-phase2 "
                        "--shards ...` in the phase-1 workdir (it resumes at step 235K).",
                        Experiment(model="wam-5b", global_batch=16, steps=245_000, workers=8,
                                   save_every=2000, loss=configs.LossConfig(fourd_weight=0.1),
                                   descriptor_every=16,
                                   optim=configs.OptimConfig(total_steps=245_000),
                                   workdir="runs/pretrain")),
    "posttrain-libero": ("LIBERO (2 views, min-max normalisation chosen at shard writing), "
                         "15 epochs.", _posttrain(15, workdir="runs/post-libero")),
    "posttrain-robotwin": ("RoboTwin 2.0 clean split, 3 views, z-score, 10 epochs.",
                           _posttrain(10, workdir="runs/post-robotwin")),
    "posttrain-robodojo": ("RoboDojo, 3 views, z-score, 10 epochs.",
                           _posttrain(10, workdir="runs/post-robodojo")),
    "posttrain-ebench": ("EBench, 3 views, z-score, 10 epochs.",
                         _posttrain(10, workdir="runs/post-ebench")),
    "posttrain-real": ("Real robots (AC-One, Arx5, Franka+XHand, Marvin+Wuji): 10-100 epochs "
                       "by task (paper Table 7), training-time RTC prefixes up to 16 steps.",
                       _posttrain(10, rtc=16, workdir="runs/post-real")),
}


def model_config(exp: Experiment) -> configs.ModelConfig:
  cfg = configs.get(exp.model, **({"remat": exp.remat} if exp.remat else {}))
  return configs.with_layers(cfg, exp.num_layers) if exp.num_layers else cfg


def data_iterator(exp: Experiment, cfg: configs.ModelConfig) -> tuple[pipeline.DataIterator, str | None]:
  shards, encoder = exp.shards, exp.latent_encoder
  if not shards:
    shards = tuple(embedded.build(exp.data_root, cfg.canvas_height, cfg.canvas_width,
                                  cfg.latent_channels, cfg.vae_stride))
    encoder = embedded.latent_encoder(cfg.latent_channels, cfg.vae_stride)
  dc = pipeline.DataConfig(
      shards=tuple(shards), global_batch=exp.global_batch, seed=exp.seed,
      category_weights=dict(zip(SOURCES, exp.category_weights)), episode_cap=exp.episode_cap,
      window=WindowConfig(horizon=cfg.action_horizon, num_future=cfg.num_future,
                          future_stride=cfg.future_stride),
      latents=True, latent_encoder=encoder, worker_count=exp.workers)
  return pipeline.DataIterator(dc, jax.process_index(), jax.process_count()), encoder


def total_steps(exp: Experiment, it: pipeline.DataIterator) -> int:
  if exp.epochs is None:
    return exp.steps
  starts = sum(int(s.index["num_starts"].sum()) for s in it.shards)
  return max(1, round(exp.epochs * starts / exp.global_batch))


def initial_model(exp: Experiment, cfg: configs.ModelConfig) -> WorldActionModel:
  """Fresh (seeded) or from a params checkpoint, e.g. Wan2.2 weights from `convert import-wan`."""
  if exp.init_from:
    return restore_model(cfg, exp.init_from)
  return nnx.jit(lambda: WorldActionModel(cfg, rngs=nnx.Rngs(exp.seed)))()


def make_contexts(exp: Experiment, cfg: configs.ModelConfig, shards) -> assemble.Contexts:
  contexts = assemble.Contexts(
      assemble.ContextSpec.of(cfg), shards, Path(exp.data_root) / "cache",
      text=stand_ins.text_encoder(cfg.t5_len, cfg.text_dim),
      vlm=stand_ins.vlm_encoder(cfg.vlm_len, cfg.vlm_dim, cfg.latent_channels),
      teacher=stand_ins.descriptor_teacher(cfg.descriptor_dim),
      descriptor_every=exp.descriptor_every)
  contexts.fill_text()
  return contexts


def held_out_open_loop(exp: Experiment, model: WorldActionModel, it: pipeline.DataIterator,
                       contexts: assemble.Contexts, batches: int = 1) -> dict[str, float]:
  """Open-loop error (`experiments.open_loop`: overall, per component group, per horizon
  step; normalised space) on `batches` held-out batches: windows drawn with a sampler seed no
  training step used."""
  held_out = dataclasses.replace(it.cfg, seed=exp.seed + 10_007, worker_count=0)
  data = pipeline.DataIterator(held_out)
  parts = {"chunk": [], "actions": [], "action_mask": []}
  for i in range(batches):
    batch = contexts(next(data))
    parts["chunk"].append(np.asarray(inference.sample_actions(
        model, inference.prefill(model, observation(batch)), jax.random.key(exp.seed + 1 + i),
        num_steps=exp.eval_flow_steps)))
    parts["actions"].append(batch["actions"])
    parts["action_mask"].append(batch["action_mask"])
  data.close()
  chunk, a, m = (np.concatenate(parts[k]) for k in ("chunk", "actions", "action_mask"))
  rms = float(np.sqrt(np.sum(m * a.astype(np.float64) ** 2) / m.sum()))
  return dict(open_loop.errors(chunk, a, m), **{"eval/action_rms": rms})


def run_config(exp: Experiment, cfg: configs.ModelConfig) -> dict:
  """The `config` a checkpoint's metadata records (`experiment_from_json` reads it back)."""
  return {"experiment": json.loads(json.dumps(dataclasses.asdict(exp), default=str)),
          "model": dataclasses.asdict(cfg)}


def experiment_from_json(d: dict) -> Experiment:
  """The Experiment a checkpoint's metadata recorded (nested configs rebuilt)."""
  tuples = configs.json_tuples
  return Experiment(**dict(tuples(d), loss=configs.LossConfig(**tuples(d["loss"])),
                           optim=configs.OptimConfig(**tuples(d["optim"]))))


def closed_loop_eval(exp: Experiment) -> dict[str, float]:
  """Success of the final checkpoint and of the random policy on held-out seeds."""
  from experiments import evaluate  # MuJoCo only when asked
  rows = evaluate.main(evaluate.Args(
      policies=(exp.workdir, "random"), tasks=exp.closed_loop_tasks,
      episodes=exp.closed_loop_episodes, max_steps=exp.closed_loop_max_steps, record=1,
      flow_steps=(exp.eval_flow_steps,), out=str(Path(exp.workdir) / "eval"), seed=exp.seed))
  rate = lambda pol: float(np.mean([r["success"] for r in rows if r["policy"] == pol]))
  return {"closed_loop/success": rate(exp.workdir), "closed_loop/random_success": rate("random")}


def main(exp: Experiment) -> dict:
  distributed.initialize(exp.coordinator, exp.num_processes, exp.process_id)
  compile_cache.enable(exp.compile_cache)  # a resumed run loads its train step from disk
  console = Console()
  cfg = model_config(exp)
  workdir = Path(exp.workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  it, _ = data_iterator(exp, cfg)
  steps = total_steps(exp, it)
  # The schedule spans the run; a preset's longer schedule (phase 1 of 245K steps) is kept.
  optim = dataclasses.replace(exp.optim, total_steps=(
      steps if exp.epochs is not None else max(exp.optim.total_steps, steps)))
  contexts = make_contexts(exp, cfg, it.shards)

  model = initial_model(exp, cfg)
  state = train.create_train_state(model, optim)
  del model
  mesh = mesh_lib.make_mesh(*exp.mesh)
  step_fn, state_sh, batch_sh = partition.jit_train_step(
      state, batch_lib.spec(cfg, exp.global_batch), mesh, rules_lib.with_overrides(exp.rules),
      loss_cfg=exp.loss)
  state = partition.shard(state, state_sh)

  ckpt = TrainCheckpointer(str(workdir / "checkpoints"), max_to_keep=exp.keep)
  config_json = run_config(exp, cfg)
  start = ckpt.latest_step()
  if start is not None:
    state, meta = ckpt.restore(state, shardings=state_sh)
    it.set_state(meta["data"])
    console.print(f"resumed from step {start} in {ckpt.directory}")
  stats_json = {k: v.to_json() for k, v in it.stats.items()}

  tb = SummaryWriter(str(workdir / "tb"))
  per_step = sum(flops.train_step_flops(cfg, exp.global_batch).values())
  bar = tqdm.tqdm(total=steps, initial=int(jax.device_get(state.step)), desc=exp.model, unit="step")
  clock = {"t": time.perf_counter()}

  def batch_fn(step):
    return distributed.global_batch(contexts(next(it)), batch_sh)

  def log(step, m):
    now = time.perf_counter()
    dt, clock["t"] = now - clock["t"], now
    m["throughput/samples_per_s"] = exp.global_batch / dt
    m["throughput/tflops"] = per_step / dt / 1e12
    if exp.peak_flops:
      m["throughput/mfu"] = per_step / dt / (exp.peak_flops * jax.device_count())
    bar.update(1)
    bar.set_postfix(loss=f"{m['loss/total']:.4f}")
    if step % exp.log_every == 0 or step == steps:
      m.update(contexts.metrics())
      for k, v in m.items():
        tb.add_scalar(k, v, step)

  def meta_fn(step):
    contexts.flush()
    return {"data": it.get_state(), "stats": stats_json, "config": config_json}

  t0 = time.perf_counter()
  state, history = loop.run(state, step_fn, batch_fn, steps, exp.seed, ckpt, exp.save_every,
                            meta_fn, log)
  wall = time.perf_counter() - t0
  bar.close()
  if int(jax.device_get(state.step)) % exp.save_every:
    ckpt.save(state, meta_fn(steps) | {"seed": exp.seed})
  ckpt.wait()
  contexts.flush()
  ev = {}
  if jax.process_count() == 1:
    ev = held_out_open_loop(exp, state.model(), it, contexts)
  if exp.closed_loop_tasks and jax.process_count() == 1:
    ev.update(closed_loop_eval(exp))
  for k, v in ev.items():
    for h, x in (enumerate(v) if isinstance(v, list) else [(None, v)]):
      if np.isfinite(x):  # a group the embodiments lack (e.g. hand) is NaN
        tb.add_scalar(k if h is None else f"{k}/{h:02d}", x, steps)
  tb.close()
  losses = [h["loss/total"] for h in history]
  k = max(1, min(20, len(losses) // 5))
  summary = {"steps": steps, "trained_steps": len(history),
             "loss_first": float(np.mean(losses[:k])) if losses else float("nan"),
             "loss_last": float(np.mean(losses[-k:])) if losses else float("nan"),
             "samples_per_s": round(len(history) * exp.global_batch / max(wall, 1e-9), 2),
             "checkpoint": ckpt.latest_step(), "workdir": str(workdir), **ev,
             **{k: v for k, v in contexts.metrics().items() if k.endswith("hit_rate")}}
  table = Table(title=f"{exp.model} on {len(it.shards)} shards")
  table.add_column("metric")
  table.add_column("value", justify="right")
  for key, v in summary.items():
    if not isinstance(v, list) and not (isinstance(v, float) and np.isnan(v)):
      table.add_row(key, f"{v:.4f}" if isinstance(v, float) else str(v))
  console.print(table)
  (workdir / "summary.json").write_text(json.dumps(summary, indent=1))
  ckpt.close()
  it.close()
  return dict(summary, loss_history=losses)


def cli() -> Experiment:
  return tyro.extras.overridable_config_cli({k: v for k, v in PRESETS.items()})


if __name__ == "__main__":
  main(cli())
