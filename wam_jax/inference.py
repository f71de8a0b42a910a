"""Cached inference: one video prefill, then an action-only Euler loop in one jitted call.

`prefill(model, observation, instruction=None) -> cache` and `sample_actions(model, cache,
rng, num_steps, prefix=None, prefix_len=0)`; `instruction(model, t5)` once per episode
caches the instruction's cross-attention K/V for every later prefill. All are thin wrappers
over pure functions of (graphdef, params, ...) jitted once per graph definition: shapes are
fixed, `prefix_len` is traced, so replanning with a different prefix never recompiles. For
latency, pass a `serving.prepare`d model (per-layer, fused, compute-dtype weights).
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
from flax import nnx

from wam_jax.model import WorldActionModel


def prefill_fn(graphdef, params, observation: Mapping[str, jax.Array],
               instruction: Mapping[str, jax.Array] | None = None) -> dict[str, jax.Array]:
  return nnx.merge(graphdef, params).prefill(observation, instruction)


def instruction_fn(graphdef, params, t5_BSD: jax.Array) -> dict[str, jax.Array]:
  return nnx.merge(graphdef, params).instruction(t5_BSD)


def sample_fn(graphdef, params, cache: Mapping[str, jax.Array], rng: jax.Array, prefix, prefix_len,
              *, num_steps: int) -> jax.Array:
  """Euler from sigma = 1 to 0; the RTC prefix is held at sigma = 0 and re-clamped each step."""
  model = nnx.merge(graphdef, params)
  mask = cache["action_mask"]
  b, t, _ = mask.shape
  hold = (jnp.arange(t)[None] < jnp.broadcast_to(prefix_len, (b,))[:, None])[..., None]
  prefix = jnp.zeros(mask.shape, jnp.float32) if prefix is None else prefix.astype(jnp.float32)
  sigmas = jnp.linspace(1.0, 0.0, num_steps + 1)
  x = jnp.where(hold, prefix, _noise(rng, mask.shape))

  def step(i, x):
    sigma = jnp.where(hold[..., 0], 0.0, sigmas[i])
    v = model.action_velocity(cache, x, sigma)
    return jnp.where(hold, prefix, x + (sigmas[i + 1] - sigmas[i]) * v)

  if model.config.flow_unroll:  # straight-line: no device loop left in the program
    for i in range(num_steps):
      x = step(i, x)
  else:
    x = jax.lax.fori_loop(0, num_steps, step, x)
  return x * mask


def _noise(rng: jax.Array, shape) -> jax.Array:
  """One key for the batch, or one key per row ([B] keys: a row's noise is independent of
  what else is in the batch, so batched evaluation equals one-by-one evaluation)."""
  if rng.ndim == 1:
    return jax.vmap(lambda k: jax.random.normal(k, shape[1:], jnp.float32))(rng)
  return jax.random.normal(rng, shape, jnp.float32)


_prefill_jit = jax.jit(prefill_fn, static_argnums=0)
_instruction_jit = jax.jit(instruction_fn, static_argnums=0)
_sample_jit = jax.jit(sample_fn, static_argnums=0, static_argnames=("num_steps",))


def prefill(model: WorldActionModel, observation: Mapping[str, jax.Array],
            instruction: Mapping[str, jax.Array] | None = None) -> dict[str, jax.Array]:
  graphdef, params = nnx.split(model)
  return _prefill_jit(graphdef, params, dict(observation),
                      None if instruction is None else dict(instruction))


def instruction(model: WorldActionModel, t5_BSD: jax.Array) -> dict[str, jax.Array]:
  """Per-layer K/V of the instruction's T5 tokens: compute once per episode, pass to `prefill`."""
  graphdef, params = nnx.split(model)
  return _instruction_jit(graphdef, params, t5_BSD)


def sample_actions(model: WorldActionModel, cache: Mapping[str, jax.Array], rng: jax.Array,
                   num_steps: int = 10, prefix: jax.Array | None = None,
                   prefix_len: int | jax.Array = 0) -> jax.Array:
  """[B, H_a, 80] normalized canonical chunk (masked dims zero); `rng` is one key or [B] keys."""
  graphdef, params = nnx.split(model)
  return _sample_jit(graphdef, params, dict(cache), rng, prefix,
                     jnp.asarray(prefix_len, jnp.int32), num_steps=num_steps)
