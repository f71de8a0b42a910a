"""The entry points' on-disk compilation cache: a second process loads what the first compiled."""

import json
import os
import subprocess
import sys

import jax
import pytest

from experiments import compile_cache

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# A fresh process plans a chunk with the tiny model's Planner, its compiles counted by
# jax's monitoring events, and prints the counts and the chunk's sum.
PROGRAM = """
import json, sys
import jax, jax.numpy as jnp
from flax import nnx
from experiments import compile_cache
events = []
jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
directory = compile_cache.enable(sys.argv[1], min_compile_time_s=0.0)
from wam_jax import configs, inference
from wam_jax.batch import example_batch, observation
from wam_jax.model import WorldActionModel
cfg = configs.get("tiny")
planner = inference.Planner(WorldActionModel(cfg, rngs=nnx.Rngs(0)), num_steps=2)
obs = jax.tree.map(jnp.asarray, observation(example_batch(cfg, 1, seed=0)))
chunk = planner.plan(obs, jax.random.key(0), planner.instruction(obs["t5_embedding"]))
count = lambda e: events.count("/jax/compilation_cache/" + e)
print(json.dumps({"dir": directory, "hits": count("cache_hits"),
                  "misses": count("cache_misses"), "sum": float(chunk.sum())}))
"""


def run(directory: str) -> dict:
  env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
  env.update(JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)
  out = subprocess.run([sys.executable, "-c", PROGRAM, directory], env=env, check=True,
                       capture_output=True, text=True, timeout=300).stdout
  return json.loads(out.strip().splitlines()[-1])


@pytest.mark.timeout(600)
def test_a_second_process_loads_the_planner_from_the_cache(tmp_path):
  directory = str(tmp_path / "xla")
  first, second = run(directory), run(directory)
  assert first["dir"] == second["dir"] == directory and os.listdir(directory)
  assert first["hits"] == 0 and first["misses"] > 0
  # Every program of the second process comes from disk, and computes the same chunk.
  assert second["misses"] == 0 and second["hits"] >= first["misses"]
  assert second["sum"] == first["sum"]
  # Off: nothing is looked up.
  off = run("")
  assert off["dir"] is None and off["hits"] == off["misses"] == 0 and off["sum"] == first["sum"]


def test_enable_keeps_a_directory_jax_was_given_and_turns_the_cache_off(tmp_path):
  before = jax.config.jax_compilation_cache_dir
  jax.jit(lambda x: x - 2.0)(jax.numpy.arange(5.0)).block_until_ready()  # jax has compiled
  try:
    given = str(tmp_path / "given")
    jax.config.update("jax_compilation_cache_dir", given)
    assert compile_cache.enable(None) == given  # JAX_COMPILATION_CACHE_DIR wins over DEFAULT
    assert compile_cache.enable("") is None and jax.config.jax_compilation_cache_dir is None
    mine = str(tmp_path / "mine")
    assert compile_cache.enable(mine, min_compile_time_s=0.0) == mine
    # This process has compiled before: the next compile still goes to the new directory.
    jax.jit(lambda x: x * 3.0 + 1.0)(jax.numpy.arange(7.0)).block_until_ready()
    assert os.listdir(mine)
  finally:
    jax.config.update("jax_compilation_cache_dir", before)
    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", 1.0)))
    compile_cache.compilation_cache.reset_cache()
