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


# ---- simulated ALOHA (bimanual) ----------------------------------------------------------
from envs import aloha_suite, closed_loop  # noqa: E402


def _expert_run(seed: int, render: bool = False):
  return closed_loop.run(lambda t: aloha_suite.AlohaTask(t, size=(48, 64), render=render),
                         [closed_loop.EpisodeSpec("transfer-cube", seed)],
                         closed_loop.ExpertPolicy(), record=render)[0]


def test_aloha_expert_transfers_the_cube_and_random_does_not():
  wins = [_expert_run(s).success for s in range(10)]
  assert sum(wins) >= 8, wins                     # measured 9/10 (seeds 0-9), 18/20 on 0-19
  rand = closed_loop.run(lambda t: aloha_suite.AlohaTask(t, render=False),
                         [closed_loop.EpisodeSpec("transfer-cube", s) for s in range(3)],
                         closed_loop.RandomPolicy(aloha_suite.ACTION_LOW, aloha_suite.ACTION_HIGH),
                         max_steps=200)
  assert not any(e.success for e in rand)


def test_aloha_success_needs_the_cube_in_the_left_gripper():
  env = aloha_suite.AlohaTask("transfer-cube", render=False)
  obs = env.reset(0)
  np.testing.assert_allclose(obs["state"][:3], aloha_suite.MOCAP_START[0], atol=2e-3)
  assert not env.check_success()                  # cube on the table
  policy = env.expert()
  for _ in range(env.task.max_steps):
    obs = env.step(policy(obs))
  assert env.success and env.check_success()
  held = obs["state"].copy()
  held[7] = 1.0                                   # open the left gripper: the cube drops
  for _ in range(40):
    obs = env.step(held)
  assert not env.check_success()


def test_aloha_demos_convert_through_the_aloha_sim_embodiment(tmp_path):
  ep = _expert_run(0, render=True)
  assert set(ep.views) == set(aloha_suite.VIEWS) and ep.views["top"].std() > 5
  again = _expert_run(0, render=True)
  np.testing.assert_array_equal(ep.states, again.states)   # deterministic per seed
  emb = embodiments.get("aloha_sim")
  sc = emb.canonical_state(ep.states)
  ac, _ = emb.canonical_action(ep.actions, sc)
  back = emb.native_action(ac, sc)
  pos_grip = [0, 1, 2, 7, 8, 9, 10, 15]
  np.testing.assert_allclose(back[:, pos_grip], ep.actions[:, pos_grip], atol=1e-5)
  for q in (slice(3, 7), slice(11, 15)):           # quaternions agree up to sign
    np.testing.assert_allclose(np.abs(np.sum(back[:, q] * ep.actions[:, q], -1)), 1.0, atol=1e-5)
  summary = sim_demos.main(sim_demos.Args(out=str(tmp_path / "ds"), tasks=("transfer-cube",),
                                          episodes=1, height=48, width=64))
  assert summary["episodes"] == 1
  m = convert.convert(lerobot.LeRobotReader(tmp_path / "ds"), emb, tmp_path / "shard", height=64,
                      width=96, progress=False)
  assert m["counts"]["episodes"] == 1 and m["embodiment"] == "aloha_sim"
