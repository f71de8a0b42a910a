"""grain pipeline: determinism, exact resume (with workers), process splits, mixture, windows."""

import dataclasses
import json

import numpy as np
import pytest

from input_pipeline import latents, pipeline, sampling, stand_ins
from input_pipeline.shards import Shard
from input_pipeline.window import WindowConfig, chunk, frame_indices
from tests.data_util import shard


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
  root = tmp_path_factory.mktemp("pipe")
  out = (shard(root, "robotwin_aloha", "v3.0", num=3, seed=0),
         shard(root, "libero_franka", "v2.1", num=3, seed=1),
         shard(root, "umi", "v3.0", num=2, seed=2))
  fn, fp = stand_ins.projection_encoder(channels=8, stride=16)
  for s in out:
    latents.write(Shard.open(s), fn, fp, batch_size=32)
  return tuple(map(str, out))


def config(shards, **kw):
  return pipeline.DataConfig(shards=shards, global_batch=4, seed=3, **kw)


def take(it, n):
  return [next(it) for _ in range(n)]


def assert_same(a, b):
  assert a.keys() == b.keys()
  for k in a:
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_frame_indices_and_chunk_at_episode_end():
  cfg = WindowConfig()
  idx, valid = frame_indices(40, 50, cfg)
  assert idx.tolist() == [0, 8, 40, 44, 48, 49, 49, 49, 49, 49, 49]
  assert valid.tolist() == [True, True, False, False, False, False, False, False]
  a = np.arange(50 * 80, dtype=np.float32).reshape(50, 80)
  v = np.ones(50, bool)
  v[-1] = False                                        # derived actions: last step invalid
  m80 = np.zeros(80, bool)
  m80[:14] = True
  act, mask = chunk(a, v, m80, 40, 32)
  assert mask[:, 0].tolist() == [True] * 9 + [False] * 23
  np.testing.assert_array_equal(act[:9, :14], a[40:49, :14])
  assert np.all(act[9:] == 0) and np.all(act[:, 14:] == 0)


def test_batches_fields_and_determinism(shards):
  a = take(pipeline.DataIterator(config(shards)), 3)
  b = take(pipeline.DataIterator(config(shards)), 3)
  for x, y in zip(a, b):
    assert_same(x, y)
  x = a[0]
  assert x["frames"].shape == (4, 11, 64, 96, 3) and x["frames"].dtype == np.uint8
  assert x["actions"].shape == (4, 32, 80) and x["action_mask"].shape == (4, 32, 80)
  assert np.all(x["actions"][~x["action_mask"]] == 0)
  assert x["frames"].std() > 10                           # real decoded pixels, not zeros
  weight = {0: 1.0, 1: 0.5, 2: 0.1, 3: 0.1}               # by batch.SOURCES index
  assert x["loss_weight"].tolist() == [weight[int(s)] for s in x["source"]]
  c = take(pipeline.DataIterator(dataclasses.replace(config(shards), seed=4)), 1)[0]
  assert not np.array_equal(c["t"], x["t"]) or not np.array_equal(c["shard"], x["shard"])


def test_cached_latents_path(shards):
  x = next(pipeline.DataIterator(config(shards, latents=True)))
  assert x["observed_latents"].shape == (4, 3, 4, 6, 8)
  assert x["future_latents"].shape == (4, 8, 4, 6, 8)
  assert "frames" not in x
  with pytest.raises(ValueError, match="encoder"):
    pipeline.DataIterator(config(shards, latents=True, latent_encoder="vae-other"))


@pytest.mark.parametrize("workers", [0, 2])
def test_restore_reproduces_next_batch(shards, workers):
  cfg = config(shards, worker_count=workers)
  it = pipeline.DataIterator(cfg)
  ref = take(it, 6)
  it.close()
  for k in (1, 4):
    it = pipeline.DataIterator(cfg)
    take(it, k)
    state = json.loads(json.dumps(it.get_state()))     # JSON-serialisable, as checkpointed
    it.close()
    fresh = pipeline.DataIterator(cfg)
    fresh.set_state(state)
    assert_same(next(fresh), ref[k])
    fresh.close()


def test_restore_refuses_changed_data(shards):
  it = pipeline.DataIterator(config(shards))
  next(it)
  state = it.get_state()
  other = pipeline.DataIterator(config(shards[:2]))
  with pytest.raises(ValueError, match="manifest or the data config changed"):
    other.set_state(state)


def test_two_processes_give_the_same_global_batch(shards):
  one = take(pipeline.DataIterator(config(shards)), 2)
  halves = [take(pipeline.DataIterator(config(shards), process_index=p, process_count=2), 2)
            for p in range(2)]
  for step in range(2):
    joined = {k: np.concatenate([halves[0][step][k], halves[1][step][k]]) for k in one[step]}
    assert_same(joined, one[step])


def test_mixture_frequencies_match_weights():
  cats = ["robot", "robot", "umi", "ego", "ego2robot"]
  starts = [np.full(10, 50), np.full(30, 50), np.full(5, 50), np.full(5, 50), np.full(5, 50)]
  s = sampling.Sampler(cats, starts, seed=0)
  draws = [s(step, pos) for step in range(1250) for pos in range(8)]   # 10k draws
  shard = np.array([d.shard for d in draws])
  freq = {c: np.mean(np.isin(shard, [i for i, x in enumerate(cats) if x == c])) for c in set(cats)}
  # Binomial std at n = 10k is <= 0.005; 4 sigma = 0.02.
  for c, w in sampling.DEFAULT_WEIGHTS.items():
    assert abs(freq[c] - w) < 0.02, (c, freq[c], w)
  # Within "robot", shards by valid start frames: 10 vs 30 episodes -> 1/4 vs 3/4.
  robot = shard[np.isin(shard, [0, 1])]
  assert abs(np.mean(robot == 0) - 0.25) < 0.03


def test_episode_cap_limits_long_episodes():
  s = sampling.Sampler(["robot"], [np.array([100, 100, 10_000])], seed=0, episode_cap=100)
  eps = np.array([s(i, 0).episode for i in range(6000)])
  assert abs(np.mean(eps == 2) - 1 / 3) < 0.03          # capped to 100: equal thirds
  t = np.array([s(i, 0).t for i in range(6000)])[eps == 2]
  assert t.max() > 5000                                   # t still covers the whole episode
