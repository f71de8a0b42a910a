"""Export to the PyTorch reference: parity with JAX, strict loading, bit-exact round trip."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest
from flax import nnx

torch = pytest.importorskip("torch", reason="export tests need the [torch] extra")
diffusers = pytest.importorskip("diffusers", reason="export tests need the [torch] extra")

from conftest import randomize_heads, rel_err  # noqa: E402
from checkpoints import export  # noqa: E402
from wam_jax import inference, losses  # noqa: E402
from wam_jax.batch import observation  # noqa: E402
from wam_jax.model import WorldActionModel  # noqa: E402


@pytest.fixture(scope="module")
def exported(tiny_cfg, tmp_path_factory):
  model = randomize_heads(WorldActionModel(tiny_cfg, rngs=nnx.Rngs(7)), seed=3)
  out = export.export(model, str(tmp_path_factory.mktemp("export")),
                      normalization={"libero_franka": {"mean": [0.0] * 80}})
  return model, export.load_torch(out), out


def _t(x):
  return torch.from_numpy(np.array(x))  # a writable copy: jax arrays view read-only


def test_training_forward_matches(exported, tiny_batch):
  model, ref, _ = exported
  n = losses.noise_batch(tiny_batch, jax.random.key(0), __import__("wam_jax").configs.LossConfig())
  got = model(tiny_batch, n["future"], n["future_sigma"], n["actions"], n["action_sigma"])
  obs = {k: _t(v) for k, v in observation(tiny_batch).items()}
  with torch.no_grad():
    want = ref(obs, _t(n["future"]), _t(n["future_sigma"]), _t(n["actions"]), _t(n["action_sigma"]))
  for name, ours in (("video_velocity", got.video_velocity), ("action_velocity", got.action_velocity),
                     ("delta", got.delta), ("descriptor", got.descriptor),
                     ("align_source", got.taps["align_source"]), ("align_target", got.taps["align_target"])):
    err = rel_err(ours, want[name].numpy())
    print(f"torch reference vs JAX {name}: {err:.2e}")
    assert err <= 1e-5, name


def test_cached_inference_matches(exported, tiny_batch):
  model, ref, _ = exported
  obs = observation(tiny_batch)
  cache = inference.prefill(model, obs)
  rng = jax.random.key(11)
  prefix = jnp.where(tiny_batch["action_mask"], tiny_batch["actions"], 0.0)
  chunk = inference.sample_actions(model, cache, rng, 5, prefix=prefix, prefix_len=4)
  noise = jax.random.normal(rng, cache["action_mask"].shape, jnp.float32)
  with torch.no_grad():
    tcache = ref.prefill({k: _t(v) for k, v in obs.items()})
    want = ref.sample_actions(tcache, _t(noise), 5, prefix=_t(prefix), prefix_len=4).numpy()
  err = rel_err(chunk, want)
  print(f"torch reference vs JAX sample_actions (5 steps, RTC prefix 4): {err:.2e}")
  assert err <= 1e-5


def test_round_trip_is_bit_exact_and_strict(exported, tiny_cfg):
  model, ref, out = exported
  sd = {k: v.numpy() for k, v in ref.state_dict().items()}
  back = WorldActionModel(tiny_cfg, rngs=nnx.Rngs(99))
  export.load_torch_state_dict(back, sd)
  again = export.torch_state_dict(back)
  assert set(again) == set(sd)
  for k in sd:
    np.testing.assert_array_equal(again[k], sd[k], err_msg=k)
  broken = dict(sd)
  del broken["blocks.1.action.ffn.fc2.bias"]
  broken["extra.weight"] = np.zeros(2, np.float32)
  with pytest.raises(ValueError, match="missing blocks.1.action.ffn.fc2.bias.*unexpected extra.weight"):
    export.load_torch_state_dict(back, broken)
  assert export.load_config(out) == tiny_cfg


def test_video_expert_export_loads_into_diffusers(exported, tiny_cfg):
  from safetensors.torch import load_file
  _, _, out = exported
  ref = diffusers.WanTransformer3DModel(
      patch_size=(1, 2, 2), num_attention_heads=tiny_cfg.num_heads,
      attention_head_dim=tiny_cfg.head_dim, in_channels=tiny_cfg.latent_channels,
      out_channels=tiny_cfg.latent_channels, text_dim=tiny_cfg.text_dim, freq_dim=tiny_cfg.freq_dim,
      ffn_dim=tiny_cfg.video_ffn_dim, num_layers=tiny_cfg.num_layers)
  ref.load_state_dict(load_file(f"{out}/video_expert.safetensors"), strict=True)


def test_mapping_covers_wam5b_at_shape_level():
  import dataclasses
  from checkpoints.torch_model import WorldActionModel as TorchWAM
  from wam_jax import configs
  cfg = configs.get("wam-5b")
  ours = export.torch_shapes(nnx.eval_shape(lambda: WorldActionModel(cfg, rngs=nnx.Rngs(0))))
  with torch.device("meta"):
    ref = TorchWAM(dataclasses.asdict(cfg))
  want = {k: tuple(v.shape) for k, v in ref.state_dict().items()}
  assert ours == want
  assert sum(int(np.prod(s)) for s in want.values()) == 5_810_421_926
