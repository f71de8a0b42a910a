"""JAX UMT5 encoder vs transformers' UMT5EncoderModel (tiny config, fp32, random weights)."""

import numpy as np
import jax.numpy as jnp
import pytest
from flax import nnx

torch = pytest.importorskip("torch", reason="parity tests need the [torch] extra")
transformers = pytest.importorskip("transformers", reason="parity tests need the [torch] extra")

from conftest import rel_err  # noqa: E402
from wam_jax import umt5  # noqa: E402


@pytest.fixture(scope="module")
def pair():
  hf_cfg = transformers.UMT5Config(vocab_size=120, d_model=64, d_kv=16, d_ff=96, num_heads=4,
                                   num_layers=3, relative_attention_num_buckets=32,
                                   relative_attention_max_distance=20, feed_forward_proj="gated-gelu",
                                   dropout_rate=0.0)
  torch.manual_seed(0)
  ref = transformers.UMT5EncoderModel(hf_cfg).eval()
  with torch.no_grad():
    for p in ref.parameters():
      p.add_(0.1 * torch.randn_like(p))
  cfg = umt5.UMT5Config.from_hf(hf_cfg, text_len=64)
  sd = {k: v.detach().numpy() for k, v in ref.state_dict().items()}
  return ref, umt5.load_hf(umt5.UMT5Encoder(cfg, rngs=nnx.Rngs(0)), sd), cfg


def test_buckets_match_transformers(pair):
  ref, _, cfg = pair
  attn = ref.encoder.block[0].layer[0].SelfAttention
  ctx, mem = torch.arange(48)[:, None], torch.arange(48)[None, :]
  want = attn._relative_position_bucket(mem - ctx).numpy()
  np.testing.assert_array_equal(umt5.relative_buckets(48, cfg.num_buckets, cfg.max_distance), want)
  assert len(np.unique(want)) > 20  # log-spaced buckets are exercised


def test_encoder_matches_transformers(pair):
  ref, ours, _ = pair
  rng = np.random.default_rng(0)
  ids = rng.integers(1, 120, size=(2, 40))
  mask = np.ones((2, 40), np.int64)
  mask[1, 25:] = 0
  with torch.no_grad():
    want = ref(input_ids=torch.from_numpy(ids), attention_mask=torch.from_numpy(mask)).last_hidden_state.numpy()
  got = ours(jnp.asarray(ids), jnp.asarray(mask))
  err = rel_err(got, want)
  print(f"UMT5 JAX vs transformers: max rel err {err:.2e}")
  assert err <= 1e-5
  wan = ours.encode_for_wan(jnp.asarray(ids), jnp.asarray(mask))
  assert wan.shape == (2, 64, 64)
  np.testing.assert_array_equal(wan[1, 25:], 0.0)
  np.testing.assert_allclose(wan[1, :25], want[1, :25], rtol=1e-4, atol=1e-5)
  with pytest.raises(ValueError, match="text_len"):
    ours.encode_for_wan(jnp.zeros((1, 65), jnp.int32), jnp.ones((1, 65)))


def test_strict_loading_names_problems(pair):
  ref, ours, _ = pair
  sd = {k: v.detach().numpy() for k, v in ref.state_dict().items()}
  del sd["encoder.block.1.layer.1.DenseReluDense.wo.weight"]
  sd["encoder.block.0.layer.0.SelfAttention.q.weight"] = np.zeros((3, 3), np.float32)
  with pytest.raises(ValueError) as err:
    umt5.load_hf(ours, sd)
  assert "missing encoder.block.1.layer.1.DenseReluDense.wo.weight" in str(err.value)
  assert "shape of encoder.block.0.layer.0.SelfAttention.q.weight" in str(err.value)


def test_xxl_mapping_is_complete():
  cfg = umt5.UMT5Config()
  with torch.device("meta"):
    ref = transformers.UMT5EncoderModel(transformers.UMT5Config(
        vocab_size=cfg.vocab_size, d_model=cfg.d_model, d_kv=cfg.d_kv, d_ff=cfg.d_ff,
        num_heads=cfg.num_heads, num_layers=cfg.num_layers, feed_forward_proj="gated-gelu"))
  keys = set(ref.state_dict()) - {"encoder.embed_tokens.weight"}
  assert keys == set(umt5.hf_key_map(cfg.num_layers))
