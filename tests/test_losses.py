import numpy as np
import jax
import jax.numpy as jnp

from wam_jax import configs, losses

LC = configs.LossConfig(fourd_weight=0.1)


def test_shift_and_sigma_distributions():
  np.testing.assert_allclose(losses.shift(jnp.array([0.0, 0.5, 1.0]), 5.0), [0, 5 / 6, 1], rtol=1e-6)
  sv = losses.sample_video_sigma(jax.random.key(0), 100_000, LC)
  sa = losses.sample_action_sigma(jax.random.key(1), 100_000, LC)
  assert 0 <= float(sv.min()) and float(sv.max()) <= 1
  # E[shift(u)] for s=5: 1 - E[1/(1+4u)]... computed numerically.
  u = np.linspace(0, 1, 200_001)
  assert abs(float(sv.mean()) - np.mean(5 * u / (1 + 4 * u))) < 5e-3
  assert float(sa.min()) >= 0.001 and float(sa.max()) <= 1.0
  assert abs(float(sa.mean()) - (0.999 * 0.6 + 0.001)) < 5e-3  # Beta(1.5, 1) has mean 0.6


def test_rtc_prefix_is_capped_by_valid_steps():
  mask = jnp.zeros((64, 32, 80), bool).at[:, :3, 5].set(True)  # only 3 valid steps
  prefix = losses.rtc_prefix(jax.random.key(0), mask, 16)
  assert int(prefix.sum(1).max()) == 2  # one valid step always stays supervised
  full = jnp.ones((256, 32, 80), bool)
  d = losses.rtc_prefix(jax.random.key(1), full, 16).sum(1)
  assert int(d.min()) == 0 and int(d.max()) == 16
  # prefixes are contiguous from step 0
  p = np.asarray(losses.rtc_prefix(jax.random.key(2), full, 16))
  assert (np.diff(p.astype(int), axis=1) <= 0).all()


def test_noise_batch_follows_flow_convention(tiny_batch):
  n = losses.noise_batch(tiny_batch, jax.random.key(0), configs.LossConfig(rtc_max_prefix=16))
  s = n["future_sigma"][:, 0][:, None, None, None, None]
  z = tiny_batch["future_latents"]
  eps = n["video_target"] + z
  np.testing.assert_allclose(n["future"], (1 - s) * z + s * eps, rtol=1e-5, atol=1e-5)
  held = n["prefix"]
  assert bool(held.any())
  np.testing.assert_array_equal(n["action_sigma"][held], 0.0)
  np.testing.assert_allclose(n["actions"][held], tiny_batch["actions"][held])


def loss(model, batch, seed=0, cfg=LC):
  return losses.total_loss(model, batch, jax.random.key(seed), cfg)


def test_every_term_is_a_metric_and_total_is_the_weighted_sum(tiny_model, tiny_batch):
  total, m = loss(tiny_model, tiny_batch)
  for k in ("video", "action", "delta", "align", "4d", "total"):
    assert np.isfinite(float(m[f"loss/{k}"])), k
  expect = (0.5 * m["loss/video"] + 1.0 * m["loss/action"] + 0.5 * m["loss/delta"]
            + 0.1 * m["loss/align"] + 0.1 * m["loss/4d"])
  np.testing.assert_allclose(total, expect, rtol=1e-6)
  _, m0 = loss(tiny_model, tiny_batch, cfg=configs.LossConfig())  # phase 1: no student
  assert "loss/4d" not in m0


def test_masked_entries_do_not_change_the_loss(tiny_model, tiny_batch):
  base = loss(tiny_model, tiny_batch)[1]
  mask = tiny_batch["action_mask"]
  poked = dict(tiny_batch, actions=jnp.where(mask, tiny_batch["actions"], 7.0))
  np.testing.assert_array_equal(loss(tiny_model, poked)[1]["loss/action"], base["loss/action"])
  # Invalid future slices do not count in L_delta (they stay visible to other F tokens as
  # keys — the data repeats the last frame there — so L_video may move).
  fv = tiny_batch["future_valid"]
  assert not bool(fv.all())
  poked = dict(tiny_batch, future_latents=jnp.where(fv[:, :, None, None, None],
                                                    tiny_batch["future_latents"], 9.0))
  pm = loss(tiny_model, poked)[1]
  np.testing.assert_allclose(pm["loss/delta"], base["loss/delta"], rtol=1e-6)
  # Invalid descriptors do not count in L_4D; valid ones do.
  dv = tiny_batch["descriptor_valid"]
  poked = dict(tiny_batch, descriptor=jnp.where(dv[:, None], tiny_batch["descriptor"], 3.0))
  np.testing.assert_array_equal(loss(tiny_model, poked)[1]["loss/4d"], base["loss/4d"])
  poked = dict(tiny_batch, descriptor=tiny_batch["descriptor"] + 1.0)
  assert float(loss(tiny_model, poked)[1]["loss/4d"]) > float(base["loss/4d"]) + 0.5


def test_source_weights_scale_the_action_loss(tiny_model, tiny_batch):
  robot = dict(tiny_batch, source=jnp.zeros(4, jnp.int32))
  ego = dict(tiny_batch, source=jnp.full(4, 3, jnp.int32))
  lr, le = loss(tiny_model, robot)[1]["loss/action"], loss(tiny_model, ego)[1]["loss/action"]
  np.testing.assert_allclose(le, 0.1 * lr, rtol=1e-5)


def test_delta_target_is_adjacent_differences(tiny_model, tiny_batch):
  """A model whose Delta head outputs the exact differences has zero L_delta."""
  z = tiny_batch["future_latents"]
  prev = jnp.concatenate([tiny_batch["observed_latents"][:, 2:3], z[:, :-1]], 1)
  target = z - prev
  assert float(jnp.abs(target[:, 0] - (z[:, 0] - tiny_batch["observed_latents"][:, 2])).max()) == 0

  class Exact:
    def __call__(self, batch, *a, **k):
      out = tiny_model(batch, *a, **k)
      return out.replace(delta=target)
  _, m = losses.total_loss(Exact(), tiny_batch, jax.random.key(0), LC)
  assert float(m["loss/delta"]) == 0.0
