"""Parameter counts per component, from shapes only (`nnx.eval_shape`, no allocation)."""

from __future__ import annotations

from flax import nnx

from wam_jax import configs
from wam_jax.configs import ModelConfig
from wam_jax.model import WorldActionModel

# Top-level attribute (or blocks.<expert>) -> component.
COMPONENTS = {
    "patch_embedding": "video_expert", "text_embedding": "video_expert",
    "time_embedding": "video_expert", "head": "video_expert", "blocks.video": "video_expert",
    "video_state": "video_state_encoder",
    "imprint_tokens": "causal_imprint", "delta_head": "causal_imprint",
    "blocks.action": "action_expert", "action_in": "action_expert",
    "action_state": "action_expert", "action_time": "action_expert",
    "vlm_embedding": "action_expert", "action_head": "action_expert",
    "student": "student",
}


def component_of(path: tuple) -> str:
  """Component of a parameter path as `nnx.to_flat_state` gives it."""
  names = [str(k) for k in path]
  key = ".".join(names[:2]) if names[0] == "blocks" else names[0]
  if key not in COMPONENTS:
    raise KeyError(f"parameter {'.'.join(names)} belongs to no component")
  return COMPONENTS[key]


def count_params(cfg: ModelConfig | str) -> dict[str, int]:
  """{'video_expert': ..., 'action_expert': ..., ..., 'total': ...}.

  `video_expert` is exactly the Wan2.2-TI2V-5B parameter set (4,999,787,712 for wam-5b).
  """
  if isinstance(cfg, str):
    cfg = configs.get(cfg)
  abstract = nnx.eval_shape(lambda: WorldActionModel(cfg, rngs=nnx.Rngs(0)))
  counts = {c: 0 for c in dict.fromkeys(COMPONENTS.values())}
  for path, var in nnx.to_flat_state(nnx.state(abstract, nnx.Param)):
    counts[component_of(path)] += var.get_value().size
  counts["total"] = sum(counts.values())
  return counts
