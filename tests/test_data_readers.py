"""LeRobot v2.1 / v3.0 and HDF5 readers, conversion to shards, and bad-input rejection."""

import dataclasses
import json
import subprocess
import sys

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from input_pipeline import convert, embodiments, hdf5, lerobot, lerobot_write, synthetic
from input_pipeline import shards
from input_pipeline.shards import Shard
from tests.data_util import lerobot_dataset


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_lerobot_round_trip(tmp_path, version):
  emb = embodiments.get("robotwin_aloha")
  eps = synthetic.episodes(emb, 3, (20, 30), seed=1, size=(48, 64))
  root = lerobot_write.write(tmp_path / "ds", eps, fps=15, version=version)
  r = lerobot.LeRobotReader(root)
  assert r.version == version and len(r.episodes) == 3
  for i, ep in enumerate(eps):
    raw = r.read(i, emb.state_keys, emb.action_keys, emb.views)
    assert raw.task == ep.task
    np.testing.assert_allclose(raw.state, ep.features["observation.state"], atol=1e-6)
    np.testing.assert_allclose(raw.action, ep.features["action"], atol=1e-6)
    np.testing.assert_allclose(raw.timestamps, np.arange(ep.length) / 15, atol=1e-6)
    views = raw.views()
    for k in emb.views:
      assert views[k].shape == ep.views[k].shape
      err = np.abs(views[k].astype(float) - ep.views[k]).mean()
      assert err < 4.0, (k, err)   # h264 at crf 23 on flat synthetic scenes
      # Frame t decodes to frame t, not a neighbour (the disc moves between frames).
      wrong = np.abs(views[k][1:].astype(float) - ep.views[k][:-1]).mean()
      assert wrong > err or np.allclose(ep.views[k][1:], ep.views[k][:-1])


def libero_hdf5(path, demos=2):
  rng = np.random.default_rng(0)
  with h5py.File(path, "w") as f:
    data = f.create_group("data")
    data.attrs["problem_info"] = json.dumps({"language_instruction": "open the drawer"})
    for d in range(demos):
      g = data.create_group(f"demo_{d}")
      t = 12 + d
      g["actions"] = rng.uniform(-1, 1, (t, 7))
      obs = g.create_group("obs")
      obs["ee_pos"] = rng.standard_normal((t, 3))
      obs["ee_ori"] = rng.uniform(-1, 1, (t, 3))
      obs["gripper_states"] = np.stack([np.full(t, 0.03), np.full(t, -0.03)], -1)
      img = np.zeros((t, 32, 32, 3), np.uint8)
      img[:, :4] = 255                   # stored upside down: a bright top band
      obs["agentview_rgb"] = img
      obs["eye_in_hand_rgb"] = np.full((t, 32, 32, 3), 90, np.uint8)
  return path


def test_hdf5_reader(tmp_path):
  path = libero_hdf5(tmp_path / "libero_task.hdf5")
  r = hdf5.Hdf5Reader(path, fps=20, flip_views=["agentview_rgb"])
  assert r.task == "open the drawer" and len(r.episodes) == 2
  raw = r.read(1, ["ee_pos", "ee_ori", "gripper_states"], ["actions"], ["agentview_rgb"])
  assert raw.state.shape == (13, 8) and raw.action.shape == (13, 7)
  img = raw.views()["agentview_rgb"]
  assert img[:, -4:].min() == 255 and img[:, :4].max() == 0   # flipped on read
  e = embodiments.get("libero_franka")
  sc = e.canonical_state(raw.state)
  np.testing.assert_allclose(sc[:, 16], 0.06 / 0.08)


def _corrupt(root):
  """Damage episodes 1-5 of a 7-episode v2.1 dataset, one kind of damage each."""
  info = json.loads((root / "meta/info.json").read_text())
  data = lambda i: root / info["data_path"].format(episode_chunk=0, episode_index=i)
  vid = lambda i, k: root / info["video_path"].format(episode_chunk=0, video_key=k, episode_index=i)
  data(1).write_bytes(data(1).read_bytes()[:100])                    # truncated parquet
  t = pq.read_table(data(2))                                          # NaN in the state
  s = np.stack(t.column("observation.state").to_numpy(zero_copy_only=False)).copy()
  s[5, 3] = np.nan
  t = t.set_column(t.column_names.index("observation.state"), "observation.state",
                   pa.FixedSizeListArray.from_arrays(pa.array(s.reshape(-1).astype(np.float32)), 14))
  pq.write_table(t, data(2))
  t = pq.read_table(data(3))                                          # timestamps out of order
  ts = t.column("timestamp").to_numpy().copy()
  ts[[4, 5]] = ts[[5, 4]]
  pq.write_table(t.set_column(t.column_names.index("timestamp"), "timestamp", pa.array(ts)), data(3))
  vid(4, "observation.images.cam_left_wrist").unlink()                # missing view
  v = vid(5, "observation.images.cam_high")                           # corrupt mp4
  v.write_bytes(b"\x00" * 64 + v.read_bytes()[64:200])


def test_conversion_rejects_bad_episodes_and_keeps_the_rest(tmp_path):
  root = lerobot_dataset(tmp_path, "robotwin_aloha", "v2.1", num=7)
  _corrupt(root)
  m = convert.convert(lerobot.LeRobotReader(root), embodiments.get("robotwin_aloha"),
                      tmp_path / "shard", height=64, width=96, progress=False)
  rej = {r["episode"]: r for r in m["rejected"]}
  assert sorted(rej) == [1, 2, 3, 4, 5]
  assert rej[1]["field"] == "data" and "parquet" in rej[1]["reason"]
  assert rej[2]["field"] == "state" and "non-finite" in rej[2]["reason"] and "frame 5" in rej[2]["reason"]
  assert rej[3]["field"] == "timestamp" and "not increasing" in rej[3]["reason"]
  assert rej[4]["field"] == "observation.images.cam_left_wrist" and "missing" in rej[4]["reason"]
  assert rej[5]["field"] == "observation.images.cam_high" and "decode" in rej[5]["reason"]
  assert m["counts"]["episodes"] == 2 and m["counts"]["rejected"] == 5
  assert [d["accepted"] for d in m["decisions"]] == [True, False, False, False, False, False, True]
  shard = Shard.open(tmp_path / "shard", verify=True)
  assert shard.index["episode"].tolist() == [0, 6]


def test_wrong_width_and_missing_feature_errors(tmp_path):
  root = lerobot_dataset(tmp_path, "robotwin_aloha", "v3.0", num=2)
  with pytest.raises(ValueError, match="every episode was rejected.*shape"):
    wide = dataclasses.replace(embodiments.get("robotwin_aloha"), name="x", state_dim=16)
    convert.convert(lerobot.LeRobotReader(root), wide, tmp_path / "s", progress=False)
  with pytest.raises(KeyError, match="observation.images.head"):
    convert.convert(lerobot.LeRobotReader(root), embodiments.get("ac_one"), tmp_path / "s2",
                    progress=False)


def test_shard_checksum_detects_corruption(tmp_path):
  root = lerobot_dataset(tmp_path, "umi", "v3.0", num=2)
  m = convert.convert(lerobot.LeRobotReader(root), embodiments.get("umi"), tmp_path / "s",
                      height=64, width=96, progress=False)
  assert m["category"] == "umi" and m["counts"]["frames"] == sum(
      e["length"] for e in lerobot.LeRobotReader(root).episodes)
  f = tmp_path / "s" / "episodes.array_record"
  raw = bytearray(f.read_bytes())
  raw[len(raw) // 2] ^= 0xFF
  f.write_bytes(bytes(raw))
  with pytest.raises(ValueError, match="episodes.array_record does not match"):
    Shard.open(tmp_path / "s", verify=True)


def test_write_shards_cli(tmp_path):
  root = lerobot_dataset(tmp_path, "robotwin_aloha", "v3.0", num=3)
  out = subprocess.run([sys.executable, "-m", "experiments.write_shards", "--source", str(root),
                        "--embodiment", "robotwin_aloha", "--out", str(tmp_path / "cli"),
                        "--height", "64", "--width", "96"], capture_output=True, text=True,
                       timeout=300)
  assert out.returncode == 0, out.stderr[-2000:]
  assert "robotwin_aloha" in out.stdout and "rejected" in out.stdout
  m = json.loads((tmp_path / "cli" / "manifest.json").read_text())
  assert m["counts"]["episodes"] == 3 and m["dataset"]["version"] == "v3.0"
  assert set(m["files"]) >= {"episodes.array_record", "index.npz", "stats.json"}


def test_write_shards_cli_hdf5(tmp_path):
  path = libero_hdf5(tmp_path / "libero_task.hdf5", demos=3)
  out = subprocess.run([sys.executable, "-m", "experiments.write_shards", "--source", str(path),
                        "--format", "hdf5", "--fps", "20", "--embodiment", "libero_franka",
                        "--state-keys", "ee_pos", "ee_ori", "gripper_states",
                        "--action-keys", "actions", "--view-keys", "agentview_rgb",
                        "eye_in_hand_rgb", "--flip-views", "agentview_rgb", "eye_in_hand_rgb",
                        "--out", str(tmp_path / "s"), "--height", "64", "--width", "96"],
                       capture_output=True, text=True, timeout=300)
  assert out.returncode == 0, out.stderr[-2000:]
  m = json.loads((tmp_path / "s" / "manifest.json").read_text())
  assert m["counts"]["episodes"] == 3 and m["counts"]["frames"] == 12 + 13 + 14
  assert m["dataset"]["format"] == "hdf5" and m["tasks"] == ["open the drawer"]
  shard = Shard.open(tmp_path / "s")
  rec = shard.frames(0, [0])[0]
  # agentview 32x32 letterboxed into its 64x48 slot: rows 8..56; stored upside down, so after
  # the flip the bright band (image rows 0..4 as stored) lands at canvas rows 50..56.
  left = shards.decode_jpeg(rec["views"][0])
  assert left[51:55].mean() > 200 and left[9:13].mean() < 30 and left[:6].max() < 30
