"""A 2-process CPU run on localhost (jax.distributed, gloo) trains with the 1-device losses."""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "tests", "multiprocess_check.py")
TIMEOUT_S = 400


def free_port() -> int:
  with socket.socket() as s:
    s.bind(("localhost", 0))
    return s.getsockname()[1]


def launch(nproc: int) -> dict:
  port = str(free_port())
  env = dict(os.environ, PYTHONPATH=ROOT)
  procs = [subprocess.Popen([sys.executable, SCRIPT, str(p), str(nproc), port], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
           for p in range(nproc)]
  outs = []
  try:
    for p in procs:
      outs.append(p.communicate(timeout=TIMEOUT_S))
  except subprocess.TimeoutExpired:
    for p in procs:
      p.kill()
    pytest.fail(f"{nproc}-process run did not finish in {TIMEOUT_S} s")
  for p, (_, err) in zip(procs, outs):
    assert p.returncode == 0, err[-3000:]
  return json.loads(outs[0][0].strip().splitlines()[-1])


@pytest.mark.slow
def test_two_processes_match_one_device():
  from tests import multiprocess_check
  two = launch(2)
  assert two["devices"] == 2
  np.testing.assert_allclose(two["losses"], multiprocess_check.reference_losses(), rtol=1e-5)
