"""Plans of concurrent episodes in one device call: rows come back to their callers, a row
plans what it plans alone (to float rounding: XLA tiles other batch sizes otherwise), the
batch never exceeds its bound, and a failure reaches every caller without stopping the
worker."""

import copy
import threading

import jax
import numpy as np
import pytest
from flax import nnx

from envs import metaworld_suite as suite
from experiments.batching import PlanBatcher
from experiments.policies import ModelPolicy
from tests import data_util
from tests.conftest import randomize_heads
from wam_jax import configs
from wam_jax.model import WorldActionModel

TASKS = ("reach the goal", "push the puck", "stay still", "open the drawer", "press it")


@pytest.fixture(scope="module")
def policy():
  model = randomize_heads(WorldActionModel(configs.get("tiny", attention_impl="xla"),
                                           rngs=nnx.Rngs(0)))
  return ModelPolicy(model, data_util.sawyer_stats(), suite.EMBODIMENT, suite.VIEW_KEYS,
                     flow_steps=2, prefix_len=3)


@pytest.fixture(scope="module")
def observations():
  env = suite.SawyerTask("reach-v3", size=(48, 64))
  out = [env.reset(seed) for seed in range(len(TASKS))]
  env.close()
  return out


def _episodes(policy, n):
  """n episodes at their second plan (so the RTC prefix of the first is in play)."""
  eps = []
  for i in range(n):
    ep = copy.copy(policy)  # as the server's sessions: shared planner, own episode
    ep.start([TASKS[i]], [10 + i])
    eps.append(ep)
  return eps


def _plan_all(policy, observations, plan):
  """Each episode's first plan with `plan` alone, then its second through `plan` from one
  thread per episode at once: (second chunks, timings)."""
  eps = _episodes(policy, len(TASKS))
  for ep, obs in zip(eps, observations):
    ep.finish(np.asarray(ep.planner.plan(**ep.prepare([obs], 0))), [obs])
  requests = [ep.prepare([obs], 2) for ep, obs in zip(eps, observations)]
  out = [None] * len(eps)
  barrier = threading.Barrier(len(eps))
  def worker(i):
    barrier.wait()
    out[i] = plan(requests[i])
  threads = [threading.Thread(target=worker, args=(i,)) for i in range(len(eps))]
  for t in threads:
    t.start()
  for t in threads:
    t.join(timeout=300)
  return out


def test_concurrent_plans_share_calls_and_equal_plans_alone(policy, observations):
  alone = _plan_all(policy, observations, lambda r: np.asarray(policy.planner.plan(**r)))
  assert all(a.shape == (1, policy.horizon, policy.cfg.canonical_dim) for a in alone)
  assert not np.allclose(alone[0], alone[1])  # rows differ, so a mix-up would show
  # A wait long enough for all five to arrive: one call of 4 rows, then one of 1.
  with PlanBatcher(policy.planner, max_batch=4, wait_ms=1000) as batcher:
    assert batcher.sizes == [1, 2, 4]
    batcher.warm_up(_episodes(policy, 1)[0].prepare([observations[0]], 0))
    assert (batcher.calls, batcher.rows) == (0, 0)
    together = _plan_all(policy, observations, batcher.plan)
    assert (batcher.calls, batcher.rows) == (2, 5)
  batches = sorted(t.batch for _, t in together)
  assert batches == [1, 4, 4, 4, 4] and all(t.padded_to == t.batch for _, t in together)
  for (chunk, timing), a in zip(together, alone):
    assert chunk.shape == a.shape and timing.device_ms > 0 and timing.queue_ms >= 0
    np.testing.assert_allclose(chunk, a, atol=2e-5, rtol=0)


def test_a_partial_batch_is_padded_and_rows_still_match(policy, observations):
  """Three requests pad to four with a copy of the first; the copy never reaches a caller,
  and no program compiles after the warm-up."""
  eps = _episodes(policy, 3)
  requests = [ep.prepare([obs], 0) for ep, obs in zip(eps, observations)]
  alone = [np.asarray(policy.planner.plan(**r)) for r in requests]
  with PlanBatcher(policy.planner, max_batch=4, wait_ms=1000) as batcher:
    batcher.warm_up(requests[0])
    compiled = batcher._join._cache_size(), policy.planner.plan_programs
    out = [None] * 3
    threads = [threading.Thread(target=lambda i=i: out.__setitem__(i, batcher.plan(requests[i])))
               for i in range(3)]
    for t in threads:
      t.start()
    for t in threads:
      t.join(timeout=300)
    assert (batcher._join._cache_size(), policy.planner.plan_programs) == compiled
    assert compiled[0] == 4  # joins for sizes 2 and 4: instruction K/V, and the rest
  for (chunk, timing), a in zip(out, alone):
    assert (timing.batch, timing.padded_to) == (3, 4)
    np.testing.assert_allclose(chunk, a, atol=2e-5, rtol=0)


def test_the_instruction_join_is_kept_while_the_episodes_are_the_same(policy, observations):
  eps = _episodes(policy, 3)
  ins = [ep.prepare([obs], 0)["instruction"] for ep, obs in zip(eps, observations)]
  with PlanBatcher(policy.planner, max_batch=4) as batcher:
    joined = batcher._joined_instruction(ins)
    leaves = lambda tree: jax.tree.leaves(jax.tree.map(np.asarray, tree))
    for rows, *parts in zip(leaves(joined), *map(leaves, ins)):  # per layer, k and v
      np.testing.assert_array_equal(rows, np.concatenate(parts))
    assert batcher._joined_instruction(list(ins)) is joined
    assert batcher._joined_instruction(ins[::-1]) is not joined  # another order: joined anew
    eps[0].start([TASKS[4]], [99])  # a new episode on that connection: a new instruction
    fresh = batcher._joined_instruction([eps[0].prepare([observations[0]], 0)["instruction"]]
                                        + ins[1:])
    assert fresh is not joined
    first, now = leaves(joined)[0], leaves(fresh)[0]
    assert not np.array_equal(now[:1], first[:1])
    np.testing.assert_array_equal(now[1:], first[1:])


def test_a_lone_plan_is_the_unbatched_plan_bit_for_bit(policy, observations):
  request = _episodes(policy, 1)[0].prepare([observations[0]], 0)
  with PlanBatcher(policy.planner, max_batch=8) as batcher:
    chunk, timing = batcher.plan(request)
  assert (timing.batch, timing.padded_to) == (1, 1)
  np.testing.assert_array_equal(chunk, np.asarray(policy.planner.plan(**request)))


def test_failures_reach_every_caller_and_the_worker_goes_on(policy, observations):
  request = _episodes(policy, 1)[0].prepare([observations[0]], 0)
  broken = dict(request, prefix=np.zeros((1, 3, 5), np.float32))  # wrong chunk shape
  with PlanBatcher(policy.planner, max_batch=2, wait_ms=500) as batcher:
    errors = []
    def worker():
      try:
        batcher.plan(broken)
      except Exception as err:
        errors.append(err)
    threads = [threading.Thread(target=worker) for _ in range(2)]
    for t in threads:
      t.start()
    for t in threads:
      t.join(timeout=300)
    assert len(errors) == 2
    chunk, _ = batcher.plan(request)  # still serving
    assert chunk.shape == (1, policy.horizon, policy.cfg.canonical_dim)
    with pytest.raises(ValueError, match="one episode, this one 3"):
      batcher.plan(_episodes(policy, 1)[0].prepare(observations[:3], 0))
  with pytest.raises(RuntimeError, match="closed"):
    batcher.plan(request)
  with pytest.raises(ValueError, match="max_batch"):
    PlanBatcher(policy.planner, max_batch=0)
