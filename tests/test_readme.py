"""The README's code runs as written: its model, serving and sharded snippets on the tiny
model, with the values its comments state; `.ci/run` runs exactly its test command."""

import ast
import re
from pathlib import Path

import numpy as np
import jax
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def blocks(lang: str) -> list[str]:
  return re.findall(rf"^```{lang}\n(.*?)^```", README, re.S | re.M)


def snippet(marker: str) -> str:
  """The one Python block that contains `marker`."""
  found = [b for b in blocks("python") if marker in b]
  assert len(found) == 1, f"README: {len(found)} Python blocks contain {marker!r}"
  return found[0]


def test_ci_runs_the_readme_test_command():
  main_job, tests = (b.strip() for b in blocks("bash")[:2])
  assert main_job.endswith(".venv/bin/python -m experiments.train demo"), main_job
  assert tests.endswith(".venv/bin/python -m pytest -q"), tests
  assert main_job.split(" && ")[:2] == tests.split(" && ")[:2]  # the same set-up
  ci = (ROOT / ".ci" / "run").read_text().splitlines()
  assert tests in ci and not any("pytest" in line for line in ci if line != tests)


@pytest.mark.slow
def test_readme_python_runs_as_written():
  ns: dict = {}
  use = snippet("WorldActionModel(cfg, rngs=nnx.Rngs(0))")
  exec(compile(use, "README.md (Using the model)", "exec"), ns)
  cfg, batch = ns["cfg"], ns["batch"]
  assert cfg.name == "tiny" and int(ns["state"].step) == 1
  assert np.isfinite(float(ns["loss"])) and np.isfinite(float(ns["metrics"]["loss/total"]))
  assert ns["chunk"].shape == batch["actions"].shape and np.isfinite(ns["chunk"]).all()
  # The parameter counts its comment states are the model's.
  comment = re.search(r'count_params\("wam-5b"\)\s*#\s*(\{.*?), \.\.\.\}', use).group(1)
  stated = ast.literal_eval(comment + "}")
  counts = ns["count_params"]("wam-5b")
  assert {k: counts[k] for k in stated} == stated

  serve = snippet("inference.Planner(")
  exec(compile(serve, "README.md (Planner)", "exec"), ns)
  # Prefill then sample, "to reuse a cache", plans the chunk one `plan` call does.
  planned = ns["planner"].plan(ns["obs"], jax.random.key(2), ns["text_kv"])
  assert planned.shape == batch["actions"].shape
  np.testing.assert_allclose(np.asarray(ns["chunk"]), np.asarray(planned), atol=1e-5)

  sharded = snippet("partition.jit_train_step(")
  exec(compile(sharded, "README.md (Sharded)", "exec"), ns)
  assert int(ns["state"].step) == 2 and np.isfinite(float(ns["metrics"]["loss/total"]))
