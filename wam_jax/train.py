"""Train state, optimizer and the pure jitted train step.

`train_step(state, batch, rng) -> (state, metrics)` is a pure function of pytrees: the
model's graph definition and the optimizer live in the state's static fields, so jit sees
only arrays, and the state's buffers are donated.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx, struct

from wam_jax import losses
from wam_jax.configs import LossConfig, OptimConfig
from wam_jax.model import WorldActionModel


def learning_rate_schedule(cfg: OptimConfig) -> optax.Schedule:
  warmup = max(1, int(cfg.warmup_fraction * cfg.total_steps))
  return optax.warmup_cosine_decay_schedule(
      init_value=0.0, peak_value=cfg.learning_rate, warmup_steps=warmup,
      decay_steps=max(cfg.total_steps, warmup + 1),
      end_value=cfg.learning_rate * cfg.final_lr_fraction)


def _decay_mask(params):
  """Decay linear kernels only: not biases, norm scales, modulation tables or learned tokens."""
  def is_kernel(path, _):
    return any(getattr(k, "key", getattr(k, "name", None)) == "kernel" for k in path[-2:])
  return jax.tree_util.tree_map_with_path(is_kernel, params)


def make_optimizer(cfg: OptimConfig) -> optax.GradientTransformation:
  return optax.chain(
      optax.clip_by_global_norm(cfg.clip_norm),
      optax.adamw(learning_rate_schedule(cfg), b1=cfg.b1, b2=cfg.b2, eps=cfg.eps,
                  weight_decay=cfg.weight_decay, mask=_decay_mask))


class TrainState(struct.PyTreeNode):
  step: jax.Array
  params: nnx.State
  opt_state: Any
  graphdef: nnx.GraphDef = struct.field(pytree_node=False)
  tx: optax.GradientTransformation = struct.field(pytree_node=False)
  schedule: optax.Schedule = struct.field(pytree_node=False)

  def model(self) -> WorldActionModel:
    return nnx.merge(self.graphdef, self.params)


def create_train_state(model: WorldActionModel, optim: OptimConfig) -> TrainState:
  graphdef, params = nnx.split(model, nnx.Param)
  tx = make_optimizer(optim)
  return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params),
                    graphdef=graphdef, tx=tx, schedule=learning_rate_schedule(optim))


def train_step(state: TrainState, batch: Mapping[str, jax.Array], rng: jax.Array,
               loss_cfg: LossConfig = LossConfig()) -> tuple[TrainState, dict[str, jax.Array]]:
  """One AdamW step on the weighted loss; metrics include every loss term and grad norm."""
  rng = jax.random.fold_in(rng, state.step)

  def loss_fn(params):
    return losses.total_loss(nnx.merge(state.graphdef, params), batch, rng, loss_cfg)

  (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
  updates, opt_state = state.tx.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  metrics = dict(metrics, grad_norm=optax.tree.norm(grads),
                 learning_rate=state.schedule(state.step))
  return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics


def jit_train_step(loss_cfg: LossConfig = LossConfig(), **jit_kwargs):
  """`train_step` jitted with the state donated; shardings pass through `jit_kwargs`."""
  fn = functools.partial(train_step, loss_cfg=loss_cfg)
  return jax.jit(fn, donate_argnums=(0,), **jit_kwargs)
