"""Video expert == Wan2.2-TI2V DiT: weight import/export and parity with diffusers (fp32, CPU)."""


import numpy as np
import jax
import jax.numpy as jnp
import pytest
from flax import nnx

torch = pytest.importorskip("torch", reason="parity tests need the [torch] extra")
diffusers = pytest.importorskip("diffusers", reason="parity tests need the [torch] extra")

from conftest import rel_err  # noqa: E402
from wam_jax import configs, param_io, rope, wan_weights  # noqa: E402
from wam_jax.model import WorldActionModel, wan_forward  # noqa: E402

# diffusers' scripts/convert_wan_to_diffusers.py TRANSFORMER_KEYS_RENAME_DICT (official ->
# diffusers), applied as sequential str.replace: an independent check of our two columns.
RENAME = [
    ("time_embedding.0", "condition_embedder.time_embedder.linear_1"),
    ("time_embedding.2", "condition_embedder.time_embedder.linear_2"),
    ("text_embedding.0", "condition_embedder.text_embedder.linear_1"),
    ("text_embedding.2", "condition_embedder.text_embedder.linear_2"),
    ("time_projection.1", "condition_embedder.time_proj"),
    ("head.modulation", "scale_shift_table"), ("head.head", "proj_out"),
    ("modulation", "scale_shift_table"), ("ffn.0", "ffn.net.0.proj"), (".ffn.2", ".ffn.net.2"),
    ("norm2", "norm__placeholder"), ("norm3", "norm2"), ("norm__placeholder", "norm3"),
    ("self_attn.q", "attn1.to_q"), ("self_attn.k", "attn1.to_k"), ("self_attn.v", "attn1.to_v"),
    ("self_attn.o", "attn1.to_out.0"), ("self_attn.norm_q", "attn1.norm_q"),
    ("self_attn.norm_k", "attn1.norm_k"),
    ("cross_attn.q", "attn2.to_q"), ("cross_attn.k", "attn2.to_k"), ("cross_attn.v", "attn2.to_v"),
    ("cross_attn.o", "attn2.to_out.0"), ("cross_attn.norm_q", "attn2.norm_q"),
    ("cross_attn.norm_k", "attn2.norm_k"),
]


def official_to_diffusers(key: str) -> str:
  for a, b in RENAME:
    key = key.replace(a, b)
  return key


def diffusers_model(cfg, seed=0):
  torch.manual_seed(seed)
  m = diffusers.WanTransformer3DModel(
      patch_size=(1, 2, 2), num_attention_heads=cfg.num_heads, attention_head_dim=cfg.head_dim,
      in_channels=cfg.latent_channels, out_channels=cfg.latent_channels, text_dim=cfg.text_dim,
      freq_dim=cfg.freq_dim, ffn_dim=cfg.video_ffn_dim, num_layers=cfg.num_layers,
      cross_attn_norm=True, qk_norm="rms_norm_across_heads", eps=cfg.eps).eval()
  with torch.no_grad():  # nothing left at a trivial init value
    for p in m.parameters():
      p.add_(0.05 * torch.randn_like(p))
  return m


def test_official_and_diffusers_columns_agree_with_the_converter():
  off = wan_weights.key_map(30, "official")
  dif = wan_weights.key_map(30, "diffusers")
  renamed = {official_to_diffusers(k): v for k, v in off.items()}
  assert renamed == dif
  assert len(dif) == 825  # tensors in Wan2.2-TI2V-5B (both namings)


def test_mapping_covers_wam5b_exactly_at_shape_level():
  cfg = configs.get("wam-5b")
  with torch.device("meta"):
    ref = diffusers.WanTransformer3DModel(
        patch_size=(1, 2, 2), num_attention_heads=24, attention_head_dim=128, in_channels=48,
        out_channels=48, text_dim=4096, freq_dim=256, ffn_dim=14336, num_layers=30,
        cross_attn_norm=True, qk_norm="rms_norm_across_heads", eps=1e-6)
  shapes = {k: tuple(v.shape) for k, v in ref.state_dict().items()}
  assert sum(np.prod(s) for s in shapes.values()) == 4_999_787_712
  mapping = wan_weights.key_map(cfg.num_layers, "diffusers")
  assert set(shapes) == set(mapping)
  ours = nnx.state(nnx.eval_shape(lambda: WorldActionModel(cfg, rngs=nnx.Rngs(0))), nnx.Param)
  for key, (path, layer, kind) in mapping.items():
    var = param_io.get_path(ours, path)
    target = var.get_value().shape[1:] if layer is not None else var.get_value().shape
    assert wan_weights.to_ours(kind, np.empty(shapes[key], np.float32)).shape == target, key


def test_rope_tables_equal_diffusers():
  from diffusers.models.transformers.transformer_wan import WanRotaryPosEmbed
  cfg = configs.get("wam-5b")
  emb = WanRotaryPosEmbed(cfg.head_dim, (1, 2, 2), 1024)
  cos_ref, sin_ref = emb(torch.zeros(1, 48, 5, 16, 24))
  cos_ref, sin_ref = cos_ref[0, :, 0].numpy(), sin_ref[0, :, 0].numpy()
  cos, sin = rope.tables(rope.frame_positions(cfg, range(5)), cfg.head_dim, cfg.rope_theta)
  np.testing.assert_array_equal(cos, cos_ref[:, 0::2].astype(np.float32))
  np.testing.assert_array_equal(sin, sin_ref[:, 0::2].astype(np.float32))
  np.testing.assert_array_equal(cos_ref[:, 0::2], cos_ref[:, 1::2])  # pairs share an angle


@pytest.mark.parametrize("naming", ["diffusers", "official"])
def test_video_expert_matches_diffusers(tiny_cfg, naming):
  ref = diffusers_model(tiny_cfg)
  sd = {k: v.detach().numpy() for k, v in ref.state_dict().items()}
  if naming == "official":
    inverse = {official_to_diffusers(k): k for k in wan_weights.key_map(tiny_cfg.num_layers, "official")}
    sd = {inverse[k]: v for k, v in sd.items()}
  model = wan_weights.load_video_expert(WorldActionModel(tiny_cfg, rngs=nnx.Rngs(1)), sd)

  rng = np.random.default_rng(0)
  b, t = 2, 3
  z = rng.standard_normal((b, tiny_cfg.latent_channels, t, tiny_cfg.latent_height,
                           tiny_cfg.latent_width)).astype(np.float32)
  sigma = np.stack([np.zeros(b), rng.uniform(0.2, 1, b), rng.uniform(0.2, 1, b)], 1).astype(np.float32)
  text = rng.standard_normal((b, tiny_cfg.t5_len, tiny_cfg.text_dim)).astype(np.float32)
  per_token = np.repeat(1000 * sigma, tiny_cfg.tokens_per_frame, axis=1)  # clean first frame
  with torch.no_grad():
    want = ref(torch.from_numpy(z), torch.from_numpy(per_token), torch.from_numpy(text),
               return_dict=False)[0].numpy()
  got = wan_forward(model, jnp.asarray(z.transpose(0, 2, 3, 4, 1)), jnp.asarray(sigma), jnp.asarray(text))
  err = rel_err(np.asarray(got).transpose(0, 4, 1, 2, 3), want)
  print(f"{naming}: JAX video expert vs diffusers WanTransformer3DModel, max rel err {err:.2e}")
  assert err <= 1e-5


def test_export_round_trips_and_loads_strictly_into_diffusers(tiny_cfg):
  model = WorldActionModel(tiny_cfg, rngs=nnx.Rngs(3))
  sd = wan_weights.export_video_expert(model, "diffusers")
  ref = diffusers_model(tiny_cfg, seed=1)
  missing, unexpected = ref.load_state_dict(
      {k: torch.from_numpy(v.copy()) for k, v in sd.items()}, strict=True)  # writable copies
  assert not missing and not unexpected
  back = wan_weights.load_video_expert(WorldActionModel(tiny_cfg, rngs=nnx.Rngs(4)), sd)
  a = nnx.state(model.blocks.video, nnx.Param)
  b = nnx.state(back.blocks.video, nnx.Param)
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(x, y)


def test_bad_checkpoints_are_named(tiny_cfg):
  model = WorldActionModel(tiny_cfg, rngs=nnx.Rngs(0))
  sd = wan_weights.export_video_expert(model, "official")
  broken = dict(sd)
  del broken["blocks.1.ffn.0.bias"]
  broken["blocks.0.self_attn.q.weight"] = broken["blocks.0.self_attn.q.weight"][:, :5]
  broken["blocks.0.extra.weight"] = np.zeros(3, np.float32)
  with pytest.raises(ValueError) as err:
    wan_weights.load_video_expert(model, broken)
  msg = str(err.value)
  assert "missing blocks.1.ffn.0.bias" in msg and "unexpected blocks.0.extra.weight" in msg
  assert "shape of blocks.0.self_attn.q.weight" in msg
  with pytest.raises(ValueError, match="not a Wan2.2 DiT"):
    wan_weights.load_video_expert(model, {"foo": np.zeros(1)})


def test_safetensors_shards_stream(tiny_cfg, tmp_path):
  from safetensors.numpy import save_file
  model = WorldActionModel(tiny_cfg, rngs=nnx.Rngs(5))
  sd = wan_weights.export_video_expert(model, "diffusers")
  keys = sorted(sd)
  save_file({k: sd[k] for k in keys[::2]}, str(tmp_path / "diffusion_pytorch_model-00001-of-00002.safetensors"))
  save_file({k: sd[k] for k in keys[1::2]}, str(tmp_path / "diffusion_pytorch_model-00002-of-00002.safetensors"))
  back = wan_weights.load_video_expert(WorldActionModel(tiny_cfg, rngs=nnx.Rngs(6)),
                                       wan_weights.SafetensorsDir(str(tmp_path)))
  np.testing.assert_array_equal(back.head.head.kernel.get_value(), model.head.head.kernel.get_value())
