"""The policy server: a checkpoint served from a real subprocess over a WebSocket plans what the
in-process policy plans, rejects bad requests by field, keeps connections apart and plans
concurrent ones in one device call."""

import queue
import re
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest
from flax import nnx

from checkpoints.manager import TrainCheckpointer
from envs import closed_loop, metaworld_suite as suite
from experiments import train as train_entry
from experiments import serve, wire
from experiments.policies import ModelPolicy
from experiments.remote_policy import PolicyClient, RemotePolicy, ServerError
from input_pipeline import embodiments
from tests import data_util
from tests.conftest import randomize_heads
from wam_jax import configs, train
from wam_jax.model import WorldActionModel

ROOT = Path(__file__).resolve().parents[1]
VIEWS = embodiments.get(suite.EMBODIMENT).views


def test_wire_round_trips_arrays_in_openpi_layout():
  tree = {"a": np.arange(12, dtype=np.float32).reshape(3, 4)[:, ::2],  # not contiguous
          "img": np.random.default_rng(0).integers(0, 255, (5, 7, 3), np.uint8),
          "nested": {"x": np.array(2.5, np.float64), "s": np.int16(-3)}, "t": "text", "n": 7}
  back = wire.unpack(wire.pack(tree))
  np.testing.assert_array_equal(back["a"], tree["a"])
  assert back["a"].dtype == np.float32 and back["img"].shape == (5, 7, 3)
  np.testing.assert_array_equal(back["img"], tree["img"])
  assert back["nested"]["x"].shape == () and float(back["nested"]["x"]) == 2.5
  assert back["nested"]["s"].dtype == np.int16 and int(back["nested"]["s"]) == -3
  assert (back["t"], back["n"]) == ("text", 7)
  raw = msgpack.unpackb(wire.pack({"a": np.ones(2, np.float32)}))  # openpi's field names
  assert raw["a"][b"__ndarray__"] is True and raw["a"][b"dtype"] == "<f4"
  assert raw["a"][b"shape"] == [2] and raw["a"][b"data"] == np.ones(2, np.float32).tobytes()
  with pytest.raises(ValueError, match="dtype object"):
    wire.pack({"o": np.array([None, 1], object)})
  forged = msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]})
  with pytest.raises(ValueError, match="refusing"):
    wire.unpack(forged)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
  """A training workdir as `experiments.train` leaves it: a tiny model (random, heads too, so
  actions depend on the observation) with Sawyer statistics and the run's config."""
  d = tmp_path_factory.mktemp("served")
  cfg = configs.get("tiny", attention_impl="xla")
  model = randomize_heads(WorldActionModel(cfg, rngs=nnx.Rngs(0)))
  stats = data_util.sawyer_stats()
  exp = train_entry.Experiment()
  ckpt = TrainCheckpointer(str(d / "checkpoints"), async_save=False)
  ckpt.save(train.create_train_state(model, exp.optim), {
      "config": train_entry.run_config(exp, cfg), "stats": {suite.EMBODIMENT: stats.to_json()},
      "data": {}})
  ckpt.close()
  return str(d)


@pytest.fixture(scope="module")
def server(workdir):
  """`python -m experiments.serve` in a subprocess on a free port: its ws:// URL. Plans
  wait up to 200 ms for a second to share their device call (two at most), so requests
  sent together are planned together."""
  proc = subprocess.Popen(
      [sys.executable, "-m", "experiments.serve", "--workdir", workdir, "--port", "0",
       "--flow-steps", "2", "--seed", "5", "--max-batch", "2", "--batch-wait-ms", "200"],
      cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
  lines: queue.Queue = queue.Queue()
  threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
  seen = []
  try:
    while True:
      line = lines.get(timeout=300)
      seen.append(line)
      url = re.search(r"serving \S+ on (ws://\S+)", line)
      if url:
        break
      assert proc.poll() is None, "server exited:\n" + "".join(seen)
    yield url.group(1)
  finally:
    proc.terminate()
    proc.wait(timeout=30)


def _request(seed: int = 0, **extra) -> dict:
  env = suite.SawyerTask("reach-v3", size=(48, 64))
  obs = env.reset(seed)
  env.close()
  views = {suite.VIEW_KEYS[v]: img for v, img in obs["views"].items()}
  return wire.observation(views, obs["state"], ["observation.state"]) | extra


def test_served_rollout_equals_the_in_process_one(workdir, server):
  make = lambda task: suite.SawyerTask(task, size=(48, 64))
  spec = [closed_loop.EpisodeSpec("reach-v3", 1000)]
  local = ModelPolicy.from_workdir(workdir, suite.EMBODIMENT, suite.VIEW_KEYS, flow_steps=2, seed=5)
  remote = RemotePolicy(server, suite.VIEW_KEYS)
  assert remote.metadata["embodiment"] == suite.EMBODIMENT and remote.horizon == local.horizon
  assert remote.metadata["flow_steps"] == 2 and remote.metadata["views"] == list(VIEWS)
  here = closed_loop.run(make, spec, local, replan_every=6, max_steps=14)[0]
  there = closed_loop.run(make, spec, remote, replan_every=6, max_steps=14)[0]
  remote.close()
  assert there.plan_starts == here.plan_starts == [0, 6, 12]
  assert np.abs(here.actions).max() > 0.05 and np.ptp(here.actions, axis=0).max() > 0.05
  np.testing.assert_array_equal(there.actions, here.actions)
  for t in remote.timings:
    assert 0 < t["infer_ms"] <= t["round_trip_ms"] and t["batch"] == 1
    assert 0 < t["device_ms"] < t["infer_ms"]
  print("served plans: infer / round trip ms",
        [(round(t["infer_ms"], 1), round(t["round_trip_ms"], 1)) for t in remote.timings])


def test_lockstep_episodes_are_planned_in_one_device_call(workdir, server):
  """Two served episodes in lockstep: their requests go out together and share each device
  call, and each equals the in-process batched rollout (to float rounding: a batch of two
  on the server, XLA may tile otherwise than for the in-process pair)."""
  make = lambda task: suite.SawyerTask(task, size=(48, 64))
  specs = [closed_loop.EpisodeSpec("reach-v3", 1000), closed_loop.EpisodeSpec("push-v3", 1001)]
  local = ModelPolicy.from_workdir(workdir, suite.EMBODIMENT, suite.VIEW_KEYS, flow_steps=2, seed=5)
  remote = RemotePolicy(server, suite.VIEW_KEYS)
  here = closed_loop.run(make, specs, local, replan_every=6, max_steps=8)
  there = closed_loop.run(make, specs, remote, replan_every=6, max_steps=8)
  remote.close()
  assert [t["batch"] for t in remote.timings] == [2] * 4  # 2 plans x 2 episodes
  assert not np.allclose(here[0].actions, here[1].actions)
  for a, b in zip(here, there):
    assert a.plan_starts == b.plan_starts == [0, 6]
    np.testing.assert_allclose(b.actions, a.actions, atol=1e-4, rtol=0)


def test_evaluation_sweep_runs_against_a_served_checkpoint(server, tmp_path):
  """`experiments.evaluate --policies ws://...`: the server's flow steps recorded, a suite
  of another embodiment skipped with the reason, the episodes written like any policy's."""
  from experiments import evaluate
  rows = evaluate.main(evaluate.Args(policies=(server,), tasks=("reach-v3", "transfer-cube"),
                                     episodes=2, max_steps=10, record=1, out=str(tmp_path)))
  assert [(r["policy"], r["task"], r["flow_steps"], r["prefix"]) for r in rows] == [
      (server, "reach-v3", 2, 0)] * 2
  assert all(r["steps"] == 10 for r in rows)
  assert (tmp_path / "rollouts.rrd").stat().st_size > 10_000
  assert server in (tmp_path / "results.md").read_text()


def test_health_probe_answers_plain_http(server):
  host_port = server.removeprefix("ws://")
  with urllib.request.urlopen(f"http://{host_port}/healthz", timeout=30) as r:
    assert (r.status, r.read()) == (200, b"OK\n")


def test_bad_requests_name_their_field_and_keep_the_connection(server):
  good = _request(task="reach the goal")
  with PolicyClient(server) as c:
    bad = [
        ({k: v for k, v in good.items() if k != VIEWS[1]}, f"{VIEWS[1]}: missing"),
        (good | {VIEWS[0]: good[VIEWS[0]].astype(np.float32)}, f"{VIEWS[0]}: expected a uint8"),
        (good | {"observation.state": np.ones(3)}, "observation.state: 3 values"),
        (good | {"observation.state": np.full(4, np.nan)}, "not finite"),
        (good | {"observation.image": good[VIEWS[0]]}, r"unknown keys \['observation.image'\]"),
        ({k: v for k, v in good.items() if k != "task"}, "task: an episode starts"),
        (good | {"seed": -1}, "seed: expected an integer"),
        ([1, 2], "a request is a msgpack map"),
    ]
    for request, message in bad:
      with pytest.raises(ServerError, match=message):
        c.infer(request)
    c.ws.send("plan please")
    assert "binary msgpack frames" in c.ws.recv()
    first = c.infer(good)
    assert first["actions"].shape == (c.metadata["horizon"], c.metadata["action_dim"])
    assert (first["plan"], first["episode_step"]) == (0, 0)
    with pytest.raises(ServerError, match=r"executed: .* in \[0, "):
      c.infer(_request())
    with pytest.raises(ServerError, match="executed"):
      c.infer(_request(executed=c.metadata["horizon"] + 1))
    with pytest.raises(ServerError, match="a new instruction starts a new episode"):
      c.infer(_request(executed=4, task="something else"))
    second = c.infer(_request(executed=4, task="reach the goal"))
    assert (second["plan"], second["episode_step"]) == (1, 4)


def test_connections_keep_their_own_episodes(server):
  """Two robots, interleaved or at once, plan what each plans alone: no episode state leaks
  from one connection to another, and a reset starts an episode over. Interleaved plans go
  alone (bit for bit); plans at once share a device call (to float rounding)."""
  tasks = ("reach the red goal", "stay still")
  # Rendered here, once: the threads below only talk to the server.
  requests = {t: [_request(1, task=t), _request(2, executed=3), _request(3, executed=3)]
              for t in tasks}
  run = lambda client, task: [client.infer(r)["actions"] for r in requests[task]]
  alone = {}
  for task in tasks:
    with PolicyClient(server) as c:
      alone[task] = run(c, task)
  assert not np.allclose(alone[tasks[0]][0], alone[tasks[1]][0])
  interleaved = {t: [] for t in tasks}
  with PolicyClient(server) as a, PolicyClient(server) as b:
    for pair in zip(requests[tasks[0]], requests[tasks[1]]):
      for client, task, r in zip((a, b), tasks, pair):
        interleaved[task].append(client.infer(r)["actions"])
  concurrent = {}
  def worker(task):
    with PolicyClient(server) as c:
      concurrent[task] = run(c, task)
  threads = [threading.Thread(target=worker, args=(t,)) for t in tasks]
  for t in threads:
    t.start()
  for t in threads:
    t.join(timeout=300)
  for task in tasks:
    assert len(interleaved[task]) == len(concurrent[task]) == 3
    for x, y, z in zip(interleaved[task], concurrent[task], alone[task]):
      np.testing.assert_array_equal(x, z, err_msg="interleaved")
      np.testing.assert_allclose(y, z, atol=2e-5, rtol=0, err_msg="concurrent")
  with PolicyClient(server) as c:
    run(c, tasks[1])
    again = c.infer(_request(1, task=tasks[1], reset=True))
  np.testing.assert_array_equal(again["actions"], alone[tasks[1]][0])
  assert (again["plan"], again["episode_step"]) == (0, 0)


def test_build_policy_picks_and_checks_the_embodiment(workdir):
  policy, meta = serve.build_policy(serve.Args(workdir=workdir, flow_steps=2))
  assert meta["embodiment"] == suite.EMBODIMENT and meta["checkpoint_step"] == 0
  assert (meta["horizon"], meta["state_keys"]) == (policy.horizon, ["observation.state"])
  with pytest.raises(KeyError, match=r"\['metaworld_sawyer'\], not 'aloha_sim'"):
    serve.build_policy(serve.Args(workdir=workdir, embodiment="aloha_sim"))
  with pytest.raises(FileNotFoundError, match="no checkpoint"):
    serve.build_policy(serve.Args(workdir=str(Path(workdir) / "nothing")))


def test_round_trip_bench_separates_transport_from_the_plan():
  from experiments import bench_serve
  one, r = bench_serve.main(bench_serve.Args(height=48, width=64, calls=4, warmup=1,
                                             flow_steps=2, clients=(1, 2), max_batch=2,
                                             batch_wait_ms=200))
  assert (one["clients"], one["batch_mean"], r["clients"], r["batch_mean"]) == (1, 1, 2, 2)
  assert r["device"] == "cpu" and r["views"] == 2 and r["calls"] == 4 and r["plans_per_s"] > 0
  assert 2 * 48 * 64 * 3 < r["request_bytes"] < 2 * 48 * 64 * 3 + 1000
  assert 0 < r["infer_ms_p50"] < r["round_trip_ms_p50"]
  assert 0 < r["transport_ms_p50"] <= r["transport_ms_p99"]
