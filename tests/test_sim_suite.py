"""The Meta-World task suite: experts succeed, random actions do not, checks and determinism."""

import numpy as np
import pytest

from envs import metaworld_suite as suite
from experiments import sim_demos
from input_pipeline import convert, embodiments, lerobot

SEEDS = range(5)


@pytest.mark.parametrize("task", sorted(suite.TASKS))
def test_expert_succeeds_and_random_policy_does_not(task):
  env = suite.SawyerTask(task, render=False)
  wins = [suite.rollout(env, s)["success"] for s in SEEDS]
  assert sum(wins) == len(SEEDS), wins           # measured 5/5 on every task
  rng = np.random.default_rng(0)
  rand = [suite.rollout(env, s, policy=lambda _: rng.uniform(-1, 1, 4), max_steps=150)["success"]
          for s in range(3)]
  assert not any(rand)


def test_success_check_needs_the_goal_state():
  env = suite.SawyerTask("reach-v3", render=False)
  env.reset(0)
  assert not env.check_success()                 # start pose is away from the target
  suite.rollout(env, 0)
  assert env.success and env.check_success()     # the hand is at the target now
  for _ in range(40):                            # drive the hand away
    env.step(np.array([0.0, -1.0, 1.0, 0.0]))
  assert not env.check_success()


def test_rollouts_are_deterministic_per_seed():
  env = suite.SawyerTask("push-v3", size=(48, 64))
  a, b, c = suite.rollout(env, 3), suite.rollout(env, 3), suite.rollout(env, 4)
  env.close()
  np.testing.assert_array_equal(a["state"], b["state"])
  np.testing.assert_array_equal(a["views"]["corner"], b["views"]["corner"])
  assert not np.array_equal(a["state"][:5], c["state"][:5])   # another layout
  assert a["views"]["corner"].std() > 5 and a["views"]["gripperPOV"].std() > 5


def test_demos_export_to_lerobot_and_convert(tmp_path):
  args = sim_demos.Args(out=str(tmp_path / "ds"), tasks=("reach-v3", "drawer-open-v3"),
                        episodes=2, height=48, width=64)
  summary = sim_demos.main(args)
  assert summary["episodes"] == 4 and not summary["failed"]
  emb = embodiments.get("metaworld_sawyer")
  reader = lerobot.LeRobotReader(tmp_path / "ds")
  raw = reader.read(0, emb.state_keys, emb.action_keys, emb.views)
  sc = emb.canonical_state(raw.state)
  ac, _ = emb.canonical_action(raw.action, sc)
  np.testing.assert_allclose(emb.native_action(ac, sc), raw.action, atol=1e-6)
  m = convert.convert(reader, emb, tmp_path / "shard", height=64, width=96, progress=False)
  assert m["counts"]["episodes"] == 4 and m["counts"]["rejected"] == 0
  assert set(m["tasks"]) == {"reach the red target", "open the drawer"}
