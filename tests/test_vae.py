"""JAX Wan2.2 VAE vs diffusers' AutoencoderKLWan (tiny 2.2-style config, fp32, random weights)."""

import numpy as np
import jax.numpy as jnp
import pytest
from flax import nnx

torch = pytest.importorskip("torch", reason="parity tests need the [torch] extra")
diffusers = pytest.importorskip("diffusers", reason="parity tests need the [torch] extra")

from conftest import rel_err  # noqa: E402
from wam_jax import vae  # noqa: E402

Z = 4
MEAN = tuple(np.linspace(-0.3, 0.3, Z).round(3).tolist())
STD = tuple(np.linspace(0.5, 1.5, Z).round(3).tolist())


@pytest.fixture(scope="module")
def pair():
  torch.manual_seed(0)
  ref = diffusers.AutoencoderKLWan(
      base_dim=8, decoder_base_dim=16, z_dim=Z, dim_mult=[1, 2, 4, 4], num_res_blocks=1,
      attn_scales=[], temperal_downsample=[False, True, True], is_residual=True, in_channels=12,
      out_channels=12, patch_size=2, scale_factor_temporal=4, scale_factor_spatial=16,
      latents_mean=list(MEAN), latents_std=list(STD)).eval()
  with torch.no_grad():
    for p in ref.parameters():
      p.add_(0.05 * torch.randn_like(p))
  cfg = vae.VAEConfig(base_dim=8, decoder_base_dim=16, z_dim=Z, num_res_blocks=1,
                      latents_mean=MEAN, latents_std=STD)
  ours = vae.load_diffusers(vae.WanVAE(cfg, rngs=nnx.Rngs(0)),
                            {k: v.detach().numpy() for k, v in ref.state_dict().items()})
  return ref, ours


def _video(frames, seed=0):
  return np.random.default_rng(seed).uniform(-1, 1, (1, 3, frames, 32, 48)).astype(np.float32)


def _ref_encode(ref, x):
  with torch.no_grad():
    mu = ref.encode(torch.from_numpy(x)).latent_dist.mean.numpy()
  return ((mu - np.array(MEAN)[:, None, None, None]) / np.array(STD)[:, None, None, None])


@pytest.mark.parametrize("frames", [1, 9])
def test_encode_matches_diffusers(pair, frames):
  ref, ours = pair
  x = _video(frames)
  want = _ref_encode(ref, x)
  got = ours.encode(jnp.asarray(x.transpose(0, 2, 3, 4, 1)))
  assert got.shape == (1, 1 + (frames - 1) // 4, 2, 3, Z)
  err = rel_err(np.asarray(got).transpose(0, 4, 1, 2, 3), want)
  print(f"VAE encode {frames} frames: max rel err {err:.2e}")
  assert err <= 1e-5


def test_first_latent_is_causal(pair):
  _, ours = pair
  x = jnp.asarray(_video(9, seed=1).transpose(0, 2, 3, 4, 1))
  z9 = ours.encode(x)
  z1 = ours.encode(x[:, :1])
  np.testing.assert_allclose(z9[:, :1], z1, rtol=1e-6, atol=1e-6)
  z5 = ours.encode(x[:, :5])
  np.testing.assert_allclose(z9[:, :2], z5, rtol=1e-5, atol=1e-6)


def test_decode_matches_diffusers(pair):
  ref, ours = pair
  z = np.random.default_rng(2).standard_normal((1, Z, 3, 2, 3)).astype(np.float32)
  with torch.no_grad():
    raw = z * np.array(STD)[:, None, None, None] + np.array(MEAN)[:, None, None, None]
    want = ref.decode(torch.from_numpy(raw.astype(np.float32))).sample.numpy()
  got = ours.decode(jnp.asarray(z.transpose(0, 2, 3, 4, 1)))
  assert got.shape == (1, 9, 32, 48, 3)  # 1 + 4 (T' - 1) frames
  err = rel_err(np.asarray(got).transpose(0, 4, 1, 2, 3), want)
  print(f"VAE decode 3 latents: max rel err {err:.2e}")
  assert err <= 1e-5


def test_frame_count_and_strictness(pair):
  ref, ours = pair
  with pytest.raises(ValueError, match="1 \\+ 4k"):
    ours.encode(jnp.zeros((1, 4, 32, 48, 3)))
  sd = {k: v.detach().numpy() for k, v in ref.state_dict().items()}
  del sd["decoder.conv_out.bias"]
  sd["encoder.conv_in.weight"] = sd["encoder.conv_in.weight"][:, :3]
  with pytest.raises(ValueError) as err:
    vae.load_diffusers(ours, sd)
  assert "missing decoder.conv_out.bias" in str(err.value)
  assert "shape of encoder.conv_in.weight" in str(err.value)


def test_vae_fills_the_latent_cache_of_a_shard(pair, tmp_path):
  from experiments.encoders import wan_vae_encoder
  from input_pipeline import latents, window
  from input_pipeline.shards import Shard
  from tests.data_util import shard as make_shard
  _, ours = pair
  root = make_shard(tmp_path, "libero_franka", "v3.0", num=1, length=(10, 12))
  s = Shard.open(root)
  encode, fp = wan_vae_encoder(ours)
  latents.write(s, encode, fp, batch_size=8, dtype="float32")
  store = latents.LatentStore.open(s, fp)
  z = store.read(0, [0, 5])
  c = s.manifest["canvas"]
  canvas = window.compose(s.frames(0, [5])[0], c["layout"], c["height"], c["width"])
  direct = ours.encode(jnp.asarray(canvas[None, None], jnp.float32) / 127.5 - 1.0)[0, 0]
  assert z.shape == (2, 4, 6, Z)
  np.testing.assert_allclose(z[1], np.asarray(direct), rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match="encoder"):
    latents.LatentStore.open(s, "wan22-vae-otherweights")
