"""Test-wide settings: fast XLA CPU compiles (and a shared compilation cache), shared tiny fp32
model and batch."""

import atexit
import os
import shutil
import subprocess
import sys
import tempfile

import filelock

# LLVM optimisation barely matters for test-size programs but halves compile time on 2 cores.
FAST_COMPILE = "--xla_backend_optimization_level=0"
os.environ.setdefault("XLA_FLAGS", FAST_COMPILE)
# One persistent compilation cache per test run, made by pytest's main process before the
# xdist workers start, so they and the tests' subprocesses all inherit it:
# many tests and processes compile the same tiny programs (the train step, each parameter
# initialiser), and a hit loads the executable instead (2 cores: the tiny train step's
# compile 19 -> 3 s, a fresh process's model construction 11 -> 4 s). Every entry is kept,
# however quick its compile: most of the construction time is ~100 small ones.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
  os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE = tempfile.mkdtemp(prefix="wam-jax-xla-")
  atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import jax
import jax.numpy as jnp
import pytest
from flax import nnx

from wam_jax import configs
from wam_jax.batch import example_batch
from wam_jax.model import WorldActionModel


def randomize_heads(model: WorldActionModel, seed: int = 1) -> WorldActionModel:
  """Wan zero-initialises its output heads; tests need non-trivial outputs to compare."""
  rng = jax.random.key(seed)
  for i, head in enumerate((model.head, model.delta_head, model.action_head)):
    k = head.head.kernel
    k[...] = 0.3 * jax.random.normal(jax.random.fold_in(rng, i), k[...].shape)
  return model


@pytest.fixture(scope="session")
def tiny_cfg():
  return configs.get("tiny")


@pytest.fixture(scope="session")
def tiny_model(tiny_cfg):
  return randomize_heads(WorldActionModel(tiny_cfg, rngs=nnx.Rngs(0)))


@pytest.fixture(scope="session")
def tiny_batch(tiny_cfg):
  return jax.tree.map(jnp.asarray, example_batch(tiny_cfg, 4, seed=0))


def run_module(*args: str, timeout: float) -> subprocess.CompletedProcess:
  """`python -m args...` from the repository root at XLA's default LLVM optimisation, for a
  test that runs one program for many steps: O0 (above) saves compile time but makes the
  tiny train step ~2.6x slower a step (2 cores, alone: the main job 263 -> 211 s, the
  overfit 154 -> 93 s, the same losses). The compilation cache is inherited."""
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  flags = os.environ.get("XLA_FLAGS", "").replace(FAST_COMPILE, "")
  r = subprocess.run([sys.executable, "-m", *args], cwd=root, capture_output=True, text=True,
                     timeout=timeout, env=dict(os.environ, XLA_FLAGS=flags, PYTHONPATH=root))
  assert r.returncode == 0, f"python -m {' '.join(args)} failed:\n{r.stderr[-4000:]}"
  return r


def rel_err(a, b) -> float:
  a, b = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
  return float(jnp.max(jnp.abs(a - b)) / (jnp.max(jnp.abs(b)) + 1e-12))


@pytest.fixture(scope="session")
def embedded_root(tmp_path_factory, worker_id):
  """The README main job's embedded dataset (Meta-World demos + generated), built once a test
  run: under xdist the first worker to need it builds it in the run's shared temp folder
  while the other waits on a file lock (two builds cost ~70 s of CPU each), then each worker
  takes a copy of its own (~11 MB), as the tests write caches into it."""
  from experiments import embedded
  cfg = configs.get("tiny")
  build = lambda root: embedded.build(root, cfg.canvas_height, cfg.canvas_width,
                                      cfg.latent_channels, cfg.vae_stride, progress=False)
  root = tmp_path_factory.mktemp("embedded")
  if worker_id == "master":  # one process: no one to share with
    build(root)
    return str(root)
  shared = tmp_path_factory.getbasetemp().parent / "embedded"  # this run's, common to workers
  with filelock.FileLock(f"{shared}.lock"):
    build(shared)                                              # a no-op once it is built
  shutil.copytree(shared, root, dirs_exist_ok=True)
  return str(root)
