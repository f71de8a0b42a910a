import dataclasses

import pytest

import wam_jax
from wam_jax import configs
from wam_jax.params import count_params

WAN22_TI2V_5B = 4_999_787_712


def test_wam5b_video_expert_is_exactly_wan22_ti2v_5b():
  counts = wam_jax.count_params("wam-5b")
  print("wam-5b parameter counts:", {k: f"{v:,}" for k, v in counts.items()})
  assert counts["video_expert"] == WAN22_TI2V_5B
  assert 0.74e9 < counts["action_expert"] < 0.78e9
  assert counts["total"] == sum(v for k, v in counts.items() if k != "total")
  # Causal Imprint = 96 tokens x 3072 + Delta head (modulation + 3072 -> 8*48*2*2).
  assert counts["causal_imprint"] == 96 * 3072 + 2 * 3072 + 3072 * 1536 + 1536
  assert counts["video_state_encoder"] == 80 * 3072 + 3072


def test_wam5b_layout_matches_design():
  cfg = configs.get("wam-5b")
  assert cfg.grid == (8, 12) and cfg.tokens_per_frame == 96
  assert cfg.num_video_frames * cfg.tokens_per_frame == 1152
  assert cfg.video_ctx_len == 576 and cfg.action_ctx_len == 704
  assert cfg.delta_out_dim == 8 * 48 * 2 * 2
  assert (cfg.align_source_block, cfg.student_block, cfg.align_target_block) == (8, 15, 20)


def test_tiny_keeps_structure_and_scales_taps():
  tiny, full = configs.get("tiny"), configs.get("wam-5b")
  assert 2 <= tiny.num_layers <= 4
  for field in ("align_source_block", "student_block", "align_target_block"):
    assert getattr(tiny, field) == round(getattr(full, field) * tiny.num_layers / full.num_layers)
  assert tiny.num_future == full.num_future and tiny.action_horizon == full.action_horizon
  assert tiny.canonical_dim == 80 and tiny.patch_dim < tiny.video_dim


def test_presets_are_frozen_and_validated():
  cfg = configs.get("tiny")
  with pytest.raises(dataclasses.FrozenInstanceError):
    cfg.num_layers = 3
  with pytest.raises(KeyError, match="unknown model preset"):
    configs.get("wam-7b")
  with pytest.raises(ValueError, match="student_block"):
    configs.get("tiny", student_block=9)
  with pytest.raises(ValueError, match="head_dim"):
    configs.get("tiny", video_dim=65)


def test_serving_preset_only_changes_execution():
  base, serve = configs.get("wam-5b"), configs.get("wam-5b-serve")
  assert (serve.action_attention_impl, serve.decode_splits, serve.attention_kernel) == (
      "pallas", (6, 11), "dense")
  same = lambda c: dataclasses.replace(c, name="x", action_attention_impl=None,
                                       decode_splits=(1, 1), attention_kernel="groups")
  assert same(serve) == same(base)                # parameters and layout identical
  assert count_params(serve) == count_params(base)
