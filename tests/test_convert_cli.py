"""The conversion CLI end to end, as subprocesses: diffusers folder -> params -> PyTorch export."""

import os
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="conversion tests need the [torch] extra")

from test_wan_weights import diffusers_model  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cli(*args):
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  r = subprocess.run([sys.executable, "-m", "experiments.convert", *args], cwd=ROOT, env=env,
                     capture_output=True, text=True, timeout=600)
  return r


def test_import_then_export(tiny_cfg, tmp_path):
  ref = diffusers_model(tiny_cfg, seed=4)
  ref.save_pretrained(str(tmp_path / "wan" / "transformer"), max_shard_size="200KB")
  assert len(list((tmp_path / "wan" / "transformer").glob("*.safetensors"))) > 1  # sharded
  r = _cli("import-wan", "--wan-dir", str(tmp_path / "wan"), "--out", str(tmp_path / "init"),
           "--preset", "tiny")
  assert r.returncode == 0, r.stderr[-3000:]
  assert "diffusers naming" in r.stdout
  r = _cli("export", "--checkpoint", str(tmp_path / "init"), "--out", str(tmp_path / "export"),
           "--preset", "tiny")
  assert r.returncode == 0, r.stderr[-3000:]
  from safetensors.numpy import load_file
  got = load_file(str(tmp_path / "export" / "video_expert.safetensors"))
  want = {k: v.detach().numpy() for k, v in ref.state_dict().items()}
  assert set(got) == set(want)
  for k in want:
    np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def test_import_rejects_a_mismatched_config(tiny_cfg, tmp_path):
  ref = diffusers_model(tiny_cfg)
  ref.save_pretrained(str(tmp_path / "transformer"))
  r = _cli("import-wan", "--wan-dir", str(tmp_path), "--out", str(tmp_path / "init"))  # wam-5b
  assert r.returncode != 0
  assert "does not match preset 'wam-5b'" in r.stderr
