import jax
import pytest
from flax import nnx
from jax.sharding import PartitionSpec as P

from sharding import rules
from wam_jax import configs
from wam_jax.model import WorldActionModel


def _vars(state):
  return jax.tree_util.tree_flatten_with_path(
      state, is_leaf=lambda x: isinstance(x, nnx.Variable))[0]


def test_every_parameter_names_its_axes():
  abstract = nnx.eval_shape(lambda: WorldActionModel(configs.get("wam-5b"), rngs=nnx.Rngs(0)))
  state = nnx.state(abstract, nnx.Param)
  for path, var in _vars(state):
    names = var.get_metadata().get("logical")
    assert names is not None, path
    stacked = path[0].key == "blocks"
    assert len(names) + stacked == len(var.get_value().shape), (path, names)


def test_default_rules_map_wan_weights():
  abstract = nnx.eval_shape(lambda: WorldActionModel(configs.get("tiny"), rngs=nnx.Rngs(0)))
  specs = rules.param_specs(nnx.state(abstract, nnx.Param))
  blk = specs["blocks"]["video"]
  assert blk["self_attn"]["q"]["kernel"] == P(None, "fsdp", "tensor")
  assert blk["self_attn"]["o"]["kernel"] == P(None, "tensor", "fsdp")
  assert blk["ffn"]["fc1"]["kernel"] == P(None, "fsdp", "tensor")
  assert specs["patch_embedding"]["kernel"] == P(None, "fsdp")


def test_rule_overrides_from_config_strings():
  r = dict(rules.with_overrides(("mlp=none", "batch=data", "embed=fsdp+tensor")))
  assert r["mlp"] is None and r["batch"] == "data" and r["embed"] == ("fsdp", "tensor")
  assert r["heads"] == "tensor"                       # untouched defaults stay
  with pytest.raises(ValueError, match="logical=mesh_axis"):
    rules.with_overrides(("embedding=fsdp",))
  with pytest.raises(ValueError, match="mesh axes must be"):
    rules.with_overrides(("mlp=model",))
