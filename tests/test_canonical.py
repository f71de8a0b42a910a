"""Canonical space: rotations, embodiment round trips, masks, statistics, canvas."""

import numpy as np
import pytest

from input_pipeline import canonical, canvas, embodiments, normalization, rotations, synthetic
from wam_jax.batch import SOURCES


def random_rotations(n, seed=0):
  return rotations.rotvec_to_matrix(np.random.default_rng(seed).uniform(-2.5, 2.5, (n, 3)))


@pytest.mark.parametrize("fmt", sorted(rotations.FORMATS))
def test_rotation_formats_round_trip(fmt):
  r = random_rotations(64)
  back = rotations.to_matrix(rotations.from_matrix(r, fmt), fmt)
  np.testing.assert_allclose(back, r, atol=1e-9)


def test_6d_is_first_two_columns_column_major():
  r = random_rotations(1)[0]
  np.testing.assert_allclose(rotations.matrix_to_6d(r), [r[0, 0], r[1, 0], r[2, 0], r[0, 1], r[1, 1], r[2, 1]])


def test_relative_motion_is_local_and_inverts():
  r0, r1 = random_rotations(16, 1), random_rotations(16, 2)
  p0, p1 = np.random.default_rng(3).standard_normal((2, 16, 3))
  m = rotations.relative_motion(p0, r0, p1, r1)
  np.testing.assert_allclose(rotations.rotvec_to_matrix(m[:, 3:]), np.swapaxes(r0, 1, 2) @ r1, atol=1e-9)
  p, r = rotations.apply_motion(p0, r0, m)
  np.testing.assert_allclose(p, p1, atol=1e-12)
  np.testing.assert_allclose(r, r1, atol=1e-9)


def test_components_match_design_table():
  c = canonical.COMPONENTS
  assert c["left_joints"] == (0, 7) and c["right_joints"] == (40, 47)
  assert c["left_eef"] == (7, 16) and c["right_eef"] == (47, 56)
  assert c["left_gripper"] == (16, 17) and c["right_gripper"] == (56, 57)
  assert c["left_hand"] == (17, 29) and c["right_hand"] == (57, 69)
  assert c["torso"] == (29, 34) and c["lift"] == (39, 40) and c["head"] == (74, 77)
  assert c["base"] == (77, 80)
  assert embodiments.CATEGORIES == SOURCES


EXPECTED_MASKS = {  # (state dims, action dims)
    "libero_franka": (10, 7), "robotwin_aloha": (14, 14), "robodojo": (14, 14),
    "ac_one": (14, 14), "ebench": (23, 17), "arx5": (10, 7), "franka_xhand": (42, 36),
    "marvin_wuji": (54, 54), "umi": (20, 14), "ego_human": (20, 14), "metaworld_sawyer": (4, 4),
}


def test_registry_and_masks():
  assert set(EXPECTED_MASKS) <= set(embodiments.names())
  for name, (s, a) in EXPECTED_MASKS.items():
    e = embodiments.get(name)
    assert (e.state_mask.sum(), e.action_mask.sum()) == (s, a), name
  # EEF actions use the first 6 of the 9 EEF slots; the last 3 stay masked.
  m = embodiments.get("libero_franka").action_mask
  assert m[7:13].all() and not m[13:16].any() and m[16]


@pytest.mark.parametrize("name", sorted(EXPECTED_MASKS))
def test_native_canonical_native_round_trip(name):
  e = embodiments.get(name)
  rng = np.random.default_rng(0)
  state = synthetic.native_state(e, 50, rng)
  sc = e.canonical_state(state)
  assert np.all(sc[:, ~e.state_mask] == 0)
  native = synthetic.native_action(e, state)
  ac, valid = e.canonical_action(native, sc)
  assert np.all(ac[:, ~e.action_mask] == 0)
  back = e.native_action(ac, sc)
  if e.derived:
    assert not valid[-1] and valid[:-1].all()
    # The executable target is the next state: its pose and gripper, recomputed from canonical.
    nxt = e.canonical_state(state)[1:]
    again = []
    for f in e.state_fields:
      a, b = f.slots
      if hasattr(f, "pos"):
        p, r = rotations.canonical_to_pose(nxt[:, a:b])
        again += [p, rotations.matrix_to_rotvec(r)]
      else:
        again.append(nxt[:, a:b])
    np.testing.assert_allclose(back[:-1], np.concatenate(again, -1), atol=2e-5)
  else:
    assert valid.all()
    np.testing.assert_allclose(back, native, atol=2e-5, rtol=1e-5)


def test_libero_world_rotation_becomes_eef_local():
  e = embodiments.get("libero_franka")
  state = synthetic.native_state(e, 4, np.random.default_rng(1))
  sc = e.canonical_state(state)
  action = np.zeros((4, 7))
  action[:, 3:6] = [0.2, -0.1, 0.4]   # rotation delta in the base frame, controller units
  ac, _ = e.canonical_action(action, sc)
  r_t = rotations.sixd_to_matrix(sc[:, 10:16])
  world = rotations.rotvec_to_matrix(0.5 * action[:, 3:6])
  # R_t^T (W R_t) = the local rotation whose rotation vector the action slot holds.
  local = np.swapaxes(r_t, 1, 2) @ world @ r_t
  np.testing.assert_allclose(rotations.rotvec_to_matrix(ac[:, 10:13].astype(np.float64)), local, atol=1e-5)
  assert np.allclose(ac[:, 16], 0.5)   # gripper 0 (half) -> 0.5 open


def test_ego_gripper_openness_formula():
  e = embodiments.get("ego_human")
  state = np.zeros((3, e.state_dim))
  state[:, 3:12] = state[:, 24:33] = np.eye(3).reshape(9)
  state[:, 45:49] = [0, 0, 0, 1]
  for i, d in enumerate((0.05, 0.06, 0.08)):   # thumb to index/middle midpoint distance
    state[i, 12:15] = [d, 0, 0]
  g = e.canonical_state(state)[:, 16]
  np.testing.assert_allclose(g, [0.0, 0.5, 1.0], atol=1e-6)


def test_ego_pose_in_camera_frame():
  e = embodiments.get("ego_human")
  state = np.zeros((1, e.state_dim))
  state[0, 0:3] = [1.0, 2.0, 3.0]
  state[0, 3:12] = state[0, 24:33] = np.eye(3).reshape(9)
  state[0, 42:45] = [1.0, 0.0, 0.0]                           # camera at x = 1
  state[0, 45:49] = rotations.matrix_to_quat(rotations.rotvec_to_matrix(np.array([0, 0, np.pi / 2])))
  sc = e.canonical_state(state)
  np.testing.assert_allclose(sc[0, 7:10], [2.0, 0.0, 3.0], atol=1e-6)   # R_c^T (p - p_c)


def test_normalization_modes_invert_and_hit_quantiles():
  rng = np.random.default_rng(0)
  x = rng.standard_normal((5000, 80)) * 3 + 1
  mask = canonical.mask([(0, 10), (40, 47)])
  s = normalization.compute(x, mask)
  for mode in normalization.MODES:
    y = normalization.normalize(x, s, mode)
    assert np.all(y[:, ~mask] == 0)
    np.testing.assert_allclose(normalization.unnormalize(y, s, mode)[:, mask], x[:, mask], atol=1e-4)
  y = normalization.normalize(np.stack([s.q01, s.q99]), s, "minmax")
  np.testing.assert_allclose(y[:, mask], [[-1.0] * 17, [1.0] * 17], atol=1e-5)
  z = normalization.normalize(x, s, "zscore")[:, mask]
  np.testing.assert_allclose(z.mean(0), 0, atol=1e-4)
  np.testing.assert_allclose(z.std(0), 1, atol=1e-3)
  back = normalization.Stats.from_json(s.to_json())
  np.testing.assert_array_equal(back.q99, s.q99)


def test_merged_stats_exact_moments():
  rng = np.random.default_rng(1)
  a, b = rng.standard_normal((300, 80)), rng.standard_normal((700, 80)) * 2 + 1
  mask = canonical.mask([(0, 7)])
  merged = normalization.merge([normalization.compute(a, mask), normalization.compute(b, mask)])
  whole = normalization.compute(np.concatenate([a, b]), mask)
  np.testing.assert_allclose(merged.mean, whole.mean, atol=1e-5)
  np.testing.assert_allclose(merged.std, whole.std, atol=1e-4)
  np.testing.assert_array_equal(merged.max, whole.max)


def test_canvas_layouts_and_letterbox():
  assert canvas.default_layout(3) == ((0, 0, 256, 256), (0, 256, 128, 128), (128, 256, 128, 128))
  assert canvas.default_layout(2) == ((0, 0, 256, 192), (0, 192, 256, 192))
  wide = np.full((100, 400, 3), 200, np.uint8)
  out, present = canvas.compose([wide, None], canvas.default_layout(2), 256, 384)
  assert present.tolist() == [True, False]
  assert np.all(out[:, 192:] == 0)                  # missing view is black
  rows = np.nonzero(out[:, :192, 0].max(1))[0]      # 400x100 in 192x256: 48 rows, centred
  assert rows.min() == 104 and rows.max() == 151
  # A view already at its cell's size is placed as it is (no resize: OpenCV is not needed)
  # and equals OpenCV's own resize at scale 1.
  import cv2
  img = np.random.default_rng(0).integers(0, 256, (256, 180, 3), np.uint8)
  cell = canvas.letterbox(img, 256, 192)
  np.testing.assert_array_equal(cell[:, 6:186], img)
  np.testing.assert_array_equal(cell[:, 6:186], cv2.resize(img, (180, 256)))
  assert not cell[:, :6].any() and not cell[:, 186:].any()
