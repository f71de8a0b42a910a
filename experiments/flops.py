"""FLOP and byte counts of the model's hot paths, for MFU and latency floors.

Matmul FLOPs are counted per stream from the weights each token meets (2 per multiply-add);
attention FLOPs from the query x key pairs each kernel actually computes (the `groups`
kernel skips masked blocks, so both kernels are charged the same useful work). A train step
is 3x the forward (forward + backward); rematerialisation is not useful work and not counted.
"""

from __future__ import annotations

from wam_jax import attention
from wam_jax.configs import ModelConfig


def _attn_pairs(q_layout, k_layout) -> int:
  return sum((q1 - q0) * sum(b - a for a, b in runs)
             for (q0, q1), runs in attention.group_plan(q_layout, k_layout))


def block_forward_flops(cfg: ModelConfig, video_tokens: int, action_tokens: int,
                        video_layout, action_pairs: int | None = None) -> dict[str, float]:
  dv, da, di = cfg.video_dim, cfg.action_dim, cfg.attn_dim
  out = {}
  lv, la, cv, ca = video_tokens, action_tokens, cfg.video_ctx_len, cfg.action_ctx_len
  # per token: self q/k/v/o, cross q/o, FFN in+out; per context token: cross k/v.
  out["video_matmul"] = 2 * (lv * (4 * dv * di + 2 * dv * dv + 2 * dv * cfg.video_ffn_dim)
                             + cv * 2 * dv * dv) if lv else 0
  out["action_matmul"] = 2 * (la * (4 * da * di + 2 * da * da + 2 * da * cfg.action_ffn_dim)
                              + ca * 2 * da * da) if la else 0
  pairs = _attn_pairs(video_layout, video_layout) if action_pairs is None else action_pairs
  out["self_attention"] = 4 * pairs * di
  out["cross_attention"] = 4 * (lv * cv * dv + la * ca * da)
  return out


def train_step_flops(cfg: ModelConfig, batch_size: int) -> dict[str, float]:
  """Useful FLOPs of one training step (3x forward) over the MoT stack, per component."""
  p = cfg.tokens_per_frame
  layout = attention.training_layout(p, cfg.num_future, cfg.action_horizon)
  per_block = block_forward_flops(cfg, cfg.num_video_frames * p, cfg.action_horizon, layout)
  return {k: 3 * batch_size * cfg.num_layers * v for k, v in per_block.items()}


def prefill_flops(cfg: ModelConfig, batch_size: int = 1, instruction_cached: bool = False) -> float:
  """With `instruction_cached`, the T5 tokens' cross K/V come from `model.instruction`; only
  the proprio token's are computed (padding keys are zeros)."""
  layout = attention.prefill_layout(cfg.tokens_per_frame)
  f = block_forward_flops(cfg, 4 * cfg.tokens_per_frame, 0, layout)
  f["action_ctx_kv"] = 2 * cfg.action_ctx_len * 2 * cfg.action_dim ** 2
  if instruction_cached:
    f["video_matmul"] -= 2 * (cfg.video_ctx_len - 1) * 2 * cfg.video_dim ** 2
  return batch_size * cfg.num_layers * sum(f.values())


def action_step_flops(cfg: ModelConfig, batch_size: int = 1) -> float:
  h = cfg.action_horizon
  f = block_forward_flops(cfg, 0, h, (), action_pairs=h * (4 * cfg.tokens_per_frame + h))
  f["action_matmul"] -= 2 * cfg.action_ctx_len * 2 * cfg.action_dim ** 2  # K/V are cached
  return batch_size * cfg.num_layers * sum(f.values())
