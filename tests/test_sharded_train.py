"""Sharded train steps on 4 fake CPU devices equal the single-device step.

Runs in a subprocess (the fake-device flag must precede JAX's start) with a hard timeout,
so a CPU-collective deadlock fails fast with a message instead of hanging CI.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TIMEOUT_S = 600


@pytest.fixture(scope="module")
def result():
  try:
    r = subprocess.run([sys.executable, os.path.join(ROOT, "tests", "sharded_check.py"), "4"],
                       cwd=ROOT, capture_output=True, text=True, timeout=TIMEOUT_S,
                       env=dict(os.environ, PYTHONPATH=ROOT))
  except subprocess.TimeoutExpired:
    pytest.fail(f"sharded run on 4 fake CPU devices did not finish in {TIMEOUT_S} s "
                "(XLA CPU collectives deadlock when steps are queued without blocking)")
  assert r.returncode == 0, r.stderr[-4000:]
  return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.slow
@pytest.mark.parametrize("shape", ["(1, 2, 2)", "(2, 2, 1)"])
def test_sharded_step_equals_single_device(result, shape):
  got = result[shape]
  print(shape, got)
  np.testing.assert_allclose(got["losses"], result["single"], rtol=1e-5)
  # Two AdamW steps at lr 1e-3 move a parameter by up to 2e-3; agree to 2.5% of one step.
  assert got["param_max_abs_err"] < 2.5e-5
  shard, full = got["fc1_shard"], got["fc1_shape"]
  if shape == "(1, 2, 2)":   # embed over fsdp=2, mlp over tensor=2
    assert got["fc1_spec"].endswith("(None, 'fsdp', 'tensor')")
    assert shard == [full[0], full[1] // 2, full[2] // 2]
  else:                      # data x fsdp: embed over fsdp=2, no tensor axis
    assert shard == [full[0], full[1] // 2, full[2]]


@pytest.mark.slow
@pytest.mark.parametrize("shape", ["(1, 4, 1)", "(1, 1, 1)"])
def test_restore_onto_a_different_mesh(result, shape):
  got = result["restore"][shape]
  assert got["exact"]                                  # bit-identical parameters and Adam state
  np.testing.assert_allclose(got["loss"], result["restore"]["continue_loss"], rtol=1e-5)
  full = result["(2, 2, 1)"]["fc1_shape"]
  expect = [full[0], full[1] // 4, full[2]] if shape == "(1, 4, 1)" else full
  assert got["fc1_shard"] == expect
