"""The trained model as a closed-loop policy: observations -> model batch -> native chunks.

Per plan, for all live episodes at once: each episode's views are composed onto the
training canvas and encoded (anchor = the first frame, recent = 32 steps back, current),
the state goes to the canonical space and is normalised with the checkpoint's statistics,
the instruction through the text encoder and the video expert's cross-attention K/V (both
cached per episode) and, with the current latent, through the VLM stand-in. The model runs in
the serving layout through `inference.Planner`: one device call (prefill + Euler loop) over
the batch gives normalised canonical chunks; they are unnormalised and mapped to the embodiment's native
actions (target poses chained along the chunk). With `prefix_len` d > 0 the next plan holds the d actions of the previous chunk
that would have run next (hard RTC prefix). Noise keys are per episode and plan, so an
episode's actions do not depend on what else is in the batch.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
from flax import nnx

from checkpoints.manager import TrainCheckpointer
from input_pipeline import canvas, embodiments, fields, normalization, stand_ins
from input_pipeline.window import WindowConfig
from wam_jax import configs, inference, train
from wam_jax.model import WorldActionModel


def load_checkpoint(workdir: str, step: int | None = None):
  """(model, meta) from a training workdir's latest (or given) checkpoint."""
  ckpt = TrainCheckpointer(str(Path(workdir) / "checkpoints"))
  step = ckpt.latest_step() if step is None else step
  if step is None:
    raise FileNotFoundError(f"no checkpoint in {workdir}/checkpoints")
  meta = ckpt.read_meta(step)
  from experiments import train as train_entry  # the recorded Experiment, rebuilt
  cfg = configs.ModelConfig(**configs.json_tuples(meta["config"]["model"]))
  optim = train_entry.experiment_from_json(meta["config"]["experiment"]).optim
  target = jax.eval_shape(lambda: train.create_train_state(
      WorldActionModel(cfg, rngs=nnx.Rngs(0)), optim))
  state, meta = ckpt.restore(target, step)
  ckpt.close()
  return state.model(), dict(meta, step=step)


def to_native(emb: embodiments.Embodiment, canonical_NHC: np.ndarray,
              native_state_NS: np.ndarray) -> np.ndarray:
  """Canonical chunks [N, H, 80] -> native actions [N, H, A] from the current native state.

  Target-pose actions are motions relative to the state at their own step (DESIGN §2); along
  a chunk that state is the previous commanded target, so they are chained. Deltas and joint
  targets need no state along the chunk.
  """
  state = emb.canonical_state(native_state_NS)
  absolute = (any(isinstance(f, fields.TargetPose) for f in emb.action_fields)
              and emb.action_dim == emb.state_dim)
  if not absolute:
    return emb.native_action(canonical_NHC, state[:, None])
  out = []
  for h in range(canonical_NHC.shape[1]):
    out.append(emb.native_action(canonical_NHC[:, h], state))
    state = emb.canonical_state(out[-1])
  return np.stack(out, 1)


class ModelPolicy:
  def __init__(self, model: WorldActionModel, stats: normalization.EmbodimentStats,
               embodiment: str, view_keys: dict[str, str], flow_steps: int = 10,
               prefix_len: int = 0, seed: int = 0, encoder=None):
    """`view_keys`: env view name -> the embodiment's view key (fixes the canvas order);
    `encoder`: (encode, fingerprint) of the latents the model was trained on."""
    cfg = self.cfg = model.config
    self.stats = stats
    self.emb = embodiments.get(embodiment)
    order = {k: v for v, k in view_keys.items()}
    missing = [k for k in self.emb.views if k not in order]
    if missing:
      raise ValueError(f"embodiment {embodiment} needs views {missing}; env gives {view_keys}")
    self.views = [order[k] for k in self.emb.views]
    self.layout = canvas.default_layout(len(self.views), cfg.canvas_height, cfg.canvas_width)
    self.encode = (encoder or stand_ins.projection_encoder(cfg.latent_channels, cfg.vae_stride))[0]
    self.text = stand_ins.text_encoder(cfg.t5_len, cfg.text_dim)[0]
    self.vlm = stand_ins.vlm_encoder(cfg.vlm_len, cfg.vlm_dim, cfg.latent_channels)[0]
    self.horizon, self.prefix_len = cfg.action_horizon, prefix_len
    if not 0 <= prefix_len < self.horizon:
      raise ValueError(f"prefix_len {prefix_len} must be in [0, {self.horizon})")
    self.recent_offset = WindowConfig().recent_offset
    self.action_mask = np.broadcast_to(self.emb.action_mask, (self.horizon, cfg.canonical_dim))
    self.flow_steps = flow_steps
    self.planner = inference.Planner(model, num_steps=flow_steps)  # serving layout, one call
    base = jax.random.key(seed)
    # One noise key per episode and plan (a row's noise does not depend on its batch).
    self._keys = jax.jit(jax.vmap(lambda i: jax.random.fold_in(base, i)))

  @classmethod
  def from_workdir(cls, workdir: str, embodiment: str, view_keys: dict[str, str],
                   step: int | None = None, **kw) -> "ModelPolicy":
    model, meta = load_checkpoint(workdir, step)
    if embodiment not in meta["stats"]:
      raise KeyError(f"checkpoint {workdir} (step {meta['step']}) has statistics for "
                     f"{sorted(meta['stats'])}, not {embodiment!r}: it was not trained on it")
    return cls(model, normalization.EmbodimentStats.from_json(meta["stats"][embodiment]),
               embodiment, view_keys, **kw)

  # ---- policy protocol -------------------------------------------------------------------
  def reset(self, envs, specs):
    self.start([env.instruction for env in envs], [s.seed for s in specs])

  def start(self, instructions: list[str], seeds: list[int]):
    """New episodes: their instructions, and the seeds their noise keys derive from."""
    self._seeds = list(seeds)
    self._instructions = list(instructions)
    self._t5 = self.text(self._instructions)
    self._text_kv = self.planner.instruction(self._t5)  # once per episode
    self._latents = [{} for _ in seeds]      # env step -> latent, per episode
    self._last, self._plans, self._t = None, 0, 0

  @property
  def step(self) -> int:
    """The env step the episodes are at (the sum of `executed` over the plans)."""
    return self._t

  @property
  def plans(self) -> int:
    """Plans made since `start`."""
    return self._plans

  def _observation(self, obs) -> dict[str, np.ndarray]:
    cfg, n = self.cfg, len(obs)
    canv = [canvas.compose([o["views"][v] for v in self.views], self.layout,
                           cfg.canvas_height, cfg.canvas_width)[0] for o in obs]
    z = self.encode(np.stack(canv))
    t = self._t
    for hist, zi in zip(self._latents, z):
      hist[t] = zi
    # Recent = the frame 32 steps back (exact when the replan interval divides 32, else the
    # latest observed frame before it); anchor = the first frame.
    recent = max([s for s in self._latents[0] if s <= max(t - self.recent_offset, 0)])
    observed = np.stack([np.stack([h[0], h[recent], h[t]]) for h in self._latents]).astype(np.float32)
    native = np.stack([o["state"] for o in obs])
    state = normalization.normalize(self.emb.canonical_state(native), self.stats.state,
                                    self.stats.mode) * self.emb.state_mask
    vlm = self.vlm(list(zip(z, self._instructions)))
    return {"observed_latents": observed, "state": state.astype(np.float32),
            "t5_embedding": self._t5, "vlm_context": vlm[..., :-1], "vlm_mask": vlm[..., -1] > 0.5,
            "action_mask": np.broadcast_to(self.action_mask, (n, *self.action_mask.shape)).copy()}

  def plan(self, obs, live, executed):
    request = self.prepare(obs, executed)
    return self.finish(np.asarray(self.planner.plan(**request)), obs)

  def prepare(self, obs, executed: int) -> dict:
    """The host half of a plan: `Planner.plan`'s keyword arguments for these observations
    (a batcher may stack several episodes' before one device call; `finish` takes the rows
    back). Advances the episode by `executed` steps."""
    self._t += executed
    batch = self._observation(obs)
    n, h = len(obs), self.horizon
    prefix = np.zeros((n, h, self.cfg.canonical_dim), np.float32)
    d = 0
    if self.prefix_len and self._last is not None:
      d = min(self.prefix_len, h - executed)
      prefix[:, :d] = self._last[:, executed:executed + d]
    ids = np.array([s * 100_003 + self._plans for s in self._seeds], np.uint32)
    return {"observation": batch, "rng": self._keys(ids), "instruction": self._text_kv,
            "prefix": prefix, "prefix_len": np.full(n, d, np.int32)}

  def finish(self, chunk: np.ndarray, obs) -> np.ndarray:
    """Normalised canonical chunks [N, H, 80] from `Planner.plan` -> native actions."""
    self._last, self._plans = chunk, self._plans + 1
    canonical = normalization.unnormalize(chunk, self.stats.action, self.stats.mode)
    return to_native(self.emb, canonical, np.stack([o["state"] for o in obs]))
