"""Closed-loop evaluation: perturbation axes, batched rollouts, RTC prefixes, reports."""

import csv
import json
import math

import numpy as np
import pytest
from flax import nnx

from conftest import run_module
from envs import closed_loop, metaworld_suite as suite
from envs.perturb import AXES, Perturbation
from experiments import evaluate, open_loop, report
from experiments.policies import ModelPolicy
from input_pipeline import canonical, embodiments
from tests import data_util
from wam_jax import configs
from wam_jax.model import WorldActionModel

TASK = "pick-place-v3"


def _obs(p: Perturbation, seed: int = 3):
  env = suite.SawyerTask(TASK, size=(48, 64))
  o = env.reset(seed, p)
  full, instr = env._obs.copy(), env.instruction
  env.close()
  return o, full, instr


def test_each_axis_changes_its_factor_only_and_is_repeatable():
  base, base_full, base_instr = _obs(Perturbation())
  changed = {}
  for axis in AXES:
    o, full, instr = _obs(Perturbation(axis, 2))
    again, _, _ = _obs(Perturbation(axis, 2))
    for v in suite.VIEWS:
      np.testing.assert_array_equal(o["views"][v], again["views"][v])   # seeded, repeatable
    changed[axis] = {
        "views": max(np.abs(o["views"][v].astype(int) - base["views"][v]).mean() for v in suite.VIEWS),
        "hand": np.abs(full[:3] - base_full[:3]).max(),
        "object": np.abs(full[4:7] - base_full[4:7]).max(),
        "state": np.abs(o["state"] - base["state"]).max(),
        "instruction": instr != base_instr}
  for axis in ("camera", "light", "texture", "noise"):
    assert changed[axis]["views"] > 1.0, (axis, changed[axis])
  for axis in ("camera", "light", "texture", "language"):
    assert changed[axis]["hand"] == 0 and changed[axis]["object"] == 0, axis
  assert changed["robot_init"]["hand"] > 0.03 and changed["robot_init"]["object"] == 0
  assert changed["layout"]["object"] > 0.02 and changed["layout"]["hand"] == 0
  assert changed["noise"]["state"] > 0 and changed["noise"]["hand"] == 0
  assert changed["language"]["instruction"] and not changed["camera"]["instruction"]
  assert _obs(Perturbation("camera", 0))[0]["views"]["corner"].tobytes() == base["views"]["corner"].tobytes()


def test_perturbation_arguments_are_checked():
  with pytest.raises(ValueError, match="unknown perturbation axis"):
    Perturbation("fog", 1)
  with pytest.raises(ValueError, match="outside"):
    Perturbation("camera", 7)
  assert Perturbation.parse("light:3") == Perturbation("light", 3)
  assert len(evaluate.expand(["none", "all:1"])) == 1 + len(AXES)


def test_expert_still_solves_perturbed_layouts_and_starts():
  # Measured on seeds 1000-1005 of reach/drawer/button/window: 6/6 at layout 1-2 and
  # robot_init 1-3; layout 3 drops reach to 5/6 (the goal can leave the hand's range).
  env = suite.SawyerTask("reach-v3", render=False)
  for p in (Perturbation("layout", 2), Perturbation("robot_init", 3)):
    assert suite.rollout(env, 1003, perturbation=p)["success"], p


def test_wilson_interval_and_continuity_ratio():
  lo, hi = report.wilson(0, 10)
  assert lo == 0 and math.isclose(hi, 0.2775, abs_tol=1e-4)
  lo, hi = report.wilson(5, 10)
  assert math.isclose(lo, 0.2366, abs_tol=1e-4) and math.isclose(hi, 0.7634, abs_tol=1e-4)
  t = np.arange(40, dtype=np.float32)[:, None] * 0.1
  assert math.isclose(closed_loop.continuity_ratio(t, [0, 8, 16, 24, 32]), 1.0, rel_tol=1e-5)
  jumpy = t + (np.arange(40) // 8)[:, None] * 0.5      # +0.5 at every replan
  assert closed_loop.continuity_ratio(jumpy, [0, 8, 16, 24, 32]) == pytest.approx(6.0, rel=1e-5)


def test_open_loop_errors_per_group_and_step():
  rng = np.random.default_rng(0)
  target = rng.standard_normal((2, 4, canonical.DIM)).astype(np.float32)
  mask = np.zeros_like(target, bool)
  eef, grip = canonical.COMPONENTS["left_eef"], canonical.COMPONENTS["left_gripper"]
  mask[:, :, eef[0]:eef[1]] = mask[:, :, grip[0]:grip[1]] = True
  mask[:, 3] = False                                     # last step padded
  pred = target.copy()
  pred[:, :, eef[0]:eef[1]] += 0.5
  pred[:, 1, grip[0]:grip[1]] += 2.0
  e = open_loop.errors(pred, target, mask)
  assert e["eval/rmse/eef"] == pytest.approx(0.5)
  assert e["eval/rmse/gripper"] == pytest.approx(math.sqrt(4 / 3))
  assert math.isnan(e["eval/rmse/hand"]) and math.isnan(e["eval/rmse_by_step"][3])
  assert e["eval/rmse_by_step"][0] == pytest.approx(math.sqrt(9 * 0.25 / 10))
  assert e["eval/rmse_by_step"][1] == pytest.approx(math.sqrt((9 * 0.25 + 4) / 10))


@pytest.fixture(scope="module")
def tiny_policy_parts():
  cfg = configs.get("tiny", attention_impl="xla")
  return WorldActionModel(cfg, rngs=nnx.Rngs(0)), data_util.sawyer_stats()


def _policy(parts, **kw):
  return ModelPolicy(*parts, suite.EMBODIMENT, suite.VIEW_KEYS, flow_steps=2, **kw)


def test_batched_model_rollouts_equal_one_by_one(tiny_policy_parts):
  make = lambda task: suite.SawyerTask(task, size=(48, 64))
  specs = [closed_loop.EpisodeSpec("reach-v3", s) for s in (1000, 1001)] + [
      closed_loop.EpisodeSpec("drawer-open-v3", 1000, Perturbation("light", 2))]
  batched = closed_loop.run(make, specs, _policy(tiny_policy_parts), replan_every=6, max_steps=14)
  for spec, ep in zip(specs, batched):
    alone = closed_loop.run(make, [spec], _policy(tiny_policy_parts), replan_every=6, max_steps=14)[0]
    assert alone.success == ep.success and alone.plan_starts == ep.plan_starts == [0, 6, 12]
    np.testing.assert_allclose(alone.actions, ep.actions, atol=1e-4)
  again = closed_loop.run(make, specs[:1], _policy(tiny_policy_parts), replan_every=6, max_steps=14)[0]
  np.testing.assert_array_equal(again.actions, closed_loop.run(
      make, specs[:1], _policy(tiny_policy_parts), replan_every=6, max_steps=14)[0].actions)
  assert not np.allclose(batched[0].actions, batched[1].actions)   # other seed, other noise


def test_rtc_prefix_continues_the_previous_chunk(tiny_policy_parts):
  make = lambda task: suite.SawyerTask(task, size=(48, 64))
  spec = [closed_loop.EpisodeSpec("reach-v3", 1000)]
  k, d = 5, 3
  policy = _policy(tiny_policy_parts, prefix_len=d)
  ep = closed_loop.run(make, spec, policy, replan_every=k, max_steps=15, record=True)[0]
  assert policy.planner.plan_programs == 1  # prefix lengths 0 and 3: one compiled call
  assert len(ep.chunks) == 3 and ep.views["corner"].shape[0] == 15
  for prev, new in zip(ep.chunks, ep.chunks[1:]):
    np.testing.assert_allclose(new[:d], prev[k:k + d], atol=1e-5)   # held, then executed
    assert not np.allclose(new[d:d + 4], prev[k + d:k + d + 4], atol=1e-3)
  free = closed_loop.run(make, spec, _policy(tiny_policy_parts), replan_every=k, max_steps=15,
                         record=True)[0]
  assert not np.allclose(free.chunks[1][:d], free.chunks[0][k:k + d], atol=1e-3)


def test_sweep_writes_tables_plots_and_recording(tmp_path):
  rows = evaluate.main(evaluate.Args(policies=("random", "expert"), tasks=("reach-v3",),
                                     episodes=2, perturbations=("none", "light:1"), max_steps=60,
                                     record=1, out=str(tmp_path)))
  assert len(rows) == 2 * 2 * 2
  expert = [r for r in rows if r["policy"] == "expert"]
  assert all(r["success"] for r in expert) and not any(r["success"] for r in rows if r["policy"] == "random")
  with open(tmp_path / "episodes.csv") as fh:
    assert len(list(csv.DictReader(fh))) == 8
  md = (tmp_path / "results.md").read_text()
  assert "| expert | 0 | 1 | 0 | 100.0 [34, 100]" in md and "light" in md
  assert (tmp_path / "success_vs_level.png").stat().st_size > 5000
  assert (tmp_path / "rollouts.rrd").stat().st_size > 10_000


@pytest.mark.slow
def test_trained_tiny_model_beats_random_closed_loop(embedded_root, tmp_path):
  """The README main job end to end, as its command runs it: 300 steps on the embedded data,
  then held-out seeds."""
  run_module("experiments.train", "demo", "--data-root", embedded_root,
             "--workdir", str(tmp_path / "demo"), timeout=850)
  r = json.loads((tmp_path / "demo" / "summary.json").read_text())
  print(f"demo: loss {r['loss_first']:.3f} -> {r['loss_last']:.3f}; closed loop "
        f"{r['closed_loop/success']:.3f} vs random {r['closed_loop/random_success']:.3f}")
  assert r["loss_last"] < 0.4 * r["loss_first"]
  # Measured 6/8 (button-press-topdown 3/4, drawer-open 3/4) against 0/8 for random.
  assert r["closed_loop/success"] >= 0.25 > r["closed_loop/random_success"]
  assert (tmp_path / "demo" / "eval" / "results.md").exists()


def test_axes_apply_to_the_bimanual_suite_too():
  from envs import aloha_suite
  env = aloha_suite.AlohaTask("transfer-cube", size=(48, 64))
  base, box0 = env.reset(3), env.box_start.copy()
  for axis in AXES:
    o = env.reset(3, Perturbation(axis, 2))
    views = max(np.abs(o["views"][v].astype(int) - base["views"][v]).mean() for v in aloha_suite.VIEWS)
    moved_box = np.abs(env.box_start - box0).max()
    moved_arm = np.abs(o["state"][:3] - base["state"][:3]).max()
    if axis in ("camera", "light", "texture", "noise"):
      assert views > 1.0, axis
    assert (moved_box > 0.03) == (axis == "layout"), axis
    assert (moved_arm > 0.03) == (axis == "robot_init"), axis
    assert (env.instruction != aloha_suite.TASKS["transfer-cube"].instruction) == (axis == "language")
  env.close()


def test_model_policy_frames_follow_env_steps(tiny_policy_parts):
  cfg = tiny_policy_parts[0].config
  shape = (cfg.latent_height, cfg.latent_width, cfg.latent_channels)
  policy = None
  step_encoder = (lambda x: np.full((len(x), *shape), float(policy._t), np.float32), "step")
  policy = _policy(tiny_policy_parts, encoder=step_encoder)
  env = suite.SawyerTask("reach-v3", size=(48, 64))
  obs = env.reset(1000)
  policy.reset([env], [closed_loop.EpisodeSpec("reach-v3", 1000)])
  env.close()
  for t, recent in ((0, 0), (8, 0), (16, 0), (32, 0), (40, 8), (48, 16), (54, 16)):
    policy._t = t                                   # plans every 8 steps, then one at 54
    z = policy._observation([obs])["observed_latents"][0, :, 0, 0, 0]
    assert z.tolist() == [0, recent, t], (t, z)     # anchor, 32 steps back (or the latest
                                                    # frame before), current


def test_target_pose_chunks_are_chained_along_the_chunk():
  from experiments.policies import to_native
  emb = embodiments.get("aloha_sim")
  state = np.array([[0.1, 0.5, 0.3, 1, 0, 0, 0, 0.5, -0.1, 0.5, 0.3, 1, 0, 0, 0, 0.2]], np.float32)
  chunk = np.zeros((1, 4, canonical.DIM), np.float32)
  a, _ = canonical.COMPONENTS["left_eef"]
  chunk[:, :, a] = 0.01                             # +1 cm in x at every step
  g = canonical.COMPONENTS["right_gripper"][0]
  chunk[:, :, g] = 0.9
  native = to_native(emb, chunk, state)
  np.testing.assert_allclose(native[0, :, 0], 0.1 + 0.01 * np.arange(1, 5), atol=1e-6)
  np.testing.assert_allclose(native[0, :, 8:11], np.broadcast_to(state[0, 8:11], (4, 3)), atol=1e-6)
  np.testing.assert_allclose(native[0, :, 15], 0.9, atol=1e-6)
  sawyer = embodiments.get(suite.EMBODIMENT)           # deltas: no chaining, no state use
  delta = np.zeros((1, 3, canonical.DIM), np.float32)
  delta[:, :, a] = 0.005
  np.testing.assert_allclose(to_native(sawyer, delta, np.zeros((1, 4), np.float32))[0, :, 0], 0.5,
                             atol=1e-6)
