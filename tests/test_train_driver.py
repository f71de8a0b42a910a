"""The train entry point: model batches from the data stack, presets, exact resume."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from experiments import train as train_entry
from input_pipeline import assemble, stand_ins

from wam_jax import batch as batch_lib, configs, losses
from wam_jax.model import WorldActionModel


def test_presets_are_documented_and_build():
  for name, (doc, exp) in train_entry.PRESETS.items():
    assert "python -m experiments.train" in doc or name.startswith("posttrain"), name
    cfg = train_entry.model_config(exp)
    assert cfg.canonical_dim == 80
  assert train_entry.PRESETS["pretrain-phase2"][1].loss.fourd_weight == 0.1
  assert train_entry.PRESETS["pretrain-phase1"][1].loss.fourd_weight == 0.0
  assert train_entry.PRESETS["posttrain-real"][1].loss.rtc_max_prefix == 16


@pytest.fixture(scope="module")
def small(tmp_path_factory, embedded_root):
  root = tmp_path_factory.mktemp("driver")
  return train_entry.Experiment(data_root=embedded_root, global_batch=4, steps=12,
                                optim=configs.OptimConfig(learning_rate=2e-3, total_steps=12),
                                save_every=6, log_every=3, eval_flow_steps=2,
                                workdir=str(root / "a"))


def test_model_batch_matches_the_model_spec(small):
  cfg = train_entry.model_config(small)
  it, _ = train_entry.data_iterator(small, cfg)
  ctx = assemble.Contexts(assemble.ContextSpec.of(cfg), it.shards, small.data_root + "/cache",
                          stand_ins.text_encoder(cfg.t5_len, cfg.text_dim),
                          stand_ins.vlm_encoder(cfg.vlm_len, cfg.vlm_dim, cfg.latent_channels),
                          stand_ins.descriptor_teacher(cfg.descriptor_dim), descriptor_every=2)
  b = ctx(next(it))
  batch_lib.validate(b, cfg)
  spec = batch_lib.spec(cfg, 4)
  assert {k: v.dtype for k, v in b.items()} == {k: np.dtype(v.dtype) for k, v in spec.items()}
  n = b["vlm_mask"].sum(1)
  assert np.all(b["vlm_mask"] == (np.arange(cfg.vlm_len)[None] < n[:, None]))  # valid first
  assert np.all(n > 0) and np.all(b["t5_embedding"].any(-1).sum(1) > 0)
  # Phase-2 style: one sample in 2 carries a descriptor, five l2-normalised components.
  assert b["descriptor_valid"].tolist() == [True, False, True, False]
  parts = np.split(b["descriptor"][0], np.cumsum([286] * 4))
  np.testing.assert_allclose([np.linalg.norm(p) for p in parts], 1.0, rtol=1e-5)
  assert np.all(b["descriptor"][1] == 0)
  model = WorldActionModel(cfg, rngs=nnx.Rngs(0))
  _, m = losses.total_loss(model, jax.tree.map(jnp.asarray, b), jax.random.key(0),
                           configs.LossConfig(fourd_weight=0.1))
  none = dict(b, descriptor_valid=np.zeros(4, bool))
  _, m0 = losses.total_loss(model, jax.tree.map(jnp.asarray, none), jax.random.key(0),
                            configs.LossConfig(fourd_weight=0.1))
  assert float(m["loss/4d"]) > 1e-3 and float(m0["loss/4d"]) == 0.0   # only valid rows count
  ctx.flush()


@pytest.mark.slow
def test_resume_continues_bit_exactly(small, tmp_path):
  straight = train_entry.main(small)
  assert straight["trained_steps"] == 12 and straight["checkpoint"] == 12
  assert straight["loss_last"] < straight["loss_first"]
  half = dataclasses.replace(small, workdir=str(tmp_path / "b"))
  first = train_entry.main(dataclasses.replace(half, steps=6))
  rest = train_entry.main(half)                 # same command, longer: resumes at step 6
  assert first["trained_steps"] == 6 and rest["trained_steps"] == 6
  assert first["loss_history"] + rest["loss_history"] == straight["loss_history"]
  assert rest["eval/action_rmse"] == straight["eval/action_rmse"]
  # The evaluation CLI's open loop on the saved checkpoint reproduces the driver's numbers.
  from experiments import evaluate
  ol = evaluate.open_loop(small.workdir, batches=1)
  assert ol["eval/action_rmse"] == pytest.approx(straight["eval/action_rmse"], rel=1e-5)
  assert ol["eval/rmse/eef"] == pytest.approx(straight["eval/rmse/eef"], rel=1e-5)
  assert len(ol["eval/rmse_by_step"]) == 32 and np.isnan(ol["eval/rmse/hand"])


def test_init_from_a_params_checkpoint(tmp_path):
  from checkpoints.params_io import save_params
  exp = train_entry.Experiment()
  cfg = train_entry.model_config(exp)
  source = WorldActionModel(cfg, rngs=nnx.Rngs(5))
  path = save_params(source, str(tmp_path / "init"))
  got = train_entry.initial_model(dataclasses.replace(exp, init_from=path), cfg)
  fresh = train_entry.initial_model(exp, cfg)
  a, b, c = (jax.tree.leaves(nnx.state(m, nnx.Param)) for m in (source, got, fresh))
  assert all(np.array_equal(x, y) for x, y in zip(a, b))
  assert not all(np.array_equal(x, y) for x, y in zip(a, c))
