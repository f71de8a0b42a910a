"""Open-loop action error of sampled chunks against data chunks: overall, per component
group (arm, EEF, gripper, hand, body, base) and per horizon step, in the normalised space.

One jitted reduction over the batch; a group or step with no valid entry reports NaN (e.g.
`hand` on a gripper robot), never 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from input_pipeline import canonical


@jax.jit
def _errors(pred_BHC, target_BHC, mask_BHC, groups_GC):
  m = mask_BHC.astype(jnp.float32)
  sq = m * (pred_BHC.astype(jnp.float32) - target_BHC) ** 2
  ratio = lambda num, den: jnp.where(den > 0, jnp.sqrt(num / jnp.maximum(den, 1)), jnp.nan)
  by_group = ratio(jnp.einsum("bhc,gc->g", sq, groups_GC), jnp.einsum("bhc,gc->g", m, groups_GC))
  by_step = ratio(sq.sum((0, 2)), m.sum((0, 2)))
  return ratio(sq.sum(), m.sum()), by_group, by_step


def errors(pred_BHC, target_BHC, mask_BHC) -> dict[str, float | list[float]]:
  """{"eval/action_rmse", "eval/rmse/<group>" per group, "eval/rmse_by_step": [H]}."""
  names = list(canonical.GROUPS)
  groups = np.stack([canonical.group_masks()[g] for g in names]).astype(np.float32)
  total, by_group, by_step = jax.device_get(_errors(pred_BHC, jnp.asarray(target_BHC),
                                                    jnp.asarray(mask_BHC), groups))
  out = {"eval/action_rmse": float(total)}
  out.update({f"eval/rmse/{g}": float(v) for g, v in zip(names, by_group)})
  out["eval/rmse_by_step"] = [float(v) for v in by_step]
  return out
