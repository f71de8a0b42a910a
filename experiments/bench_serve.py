"""Policy-server round trip on this machine: what the WebSocket, msgpack and the policy's host
work add to the model's plan.

    python -m experiments.bench_serve --height 480 --width 640      # untrained tiny model
    python -m experiments.bench_serve --workdir runs/demo --calls 100  # a checkpoint
    python -m experiments.bench_serve --clients 1 8 --max-batch 8    # 1, then 8 in lockstep
    python -m experiments.bench_serve --preset wam-5b-serve --height 256 --width 192  # GPU

Serves the policy from a child process (`experiments.serve`, a free port) and times
`--calls` rounds of `--clients` episodes (`experiments.remote_policy`; each round sends
every client's request, then awaits the replies, as lockstep robots would), every view an
image of the given size. Reports the client's round trip (p50/p99), the server's `infer_ms`
(the policy's plan: canvas, encoders, the device call, native actions), the difference
(msgpack and the socket, both ways), the request's size, the rows per device call and the
plans a second. Without `--workdir`: `--preset`'s model untrained (random heads; bf16
weights for the full-size presets, as `bench_infer` times them), with unit Sawyer
statistics. Views at the canvas cell's size (256 x 192 for the 2-view full-size canvas)
skip the letterbox resize, so the server needs no OpenCV (the GPU image has none).
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import queue
import time

import jax
import numpy as np
import tyro
from flax import nnx

from experiments import benchlog, serve, wire
from experiments.batching import PlanBatcher
from experiments.policies import ModelPolicy
from experiments.remote_policy import PolicyClient
from input_pipeline import canonical, embodiments, normalization
from wam_jax import configs
from wam_jax.model import WorldActionModel


@dataclasses.dataclass(frozen=True)
class Args:
  workdir: str | None = None        # a training workdir; None: --preset, untrained
  preset: str = "tiny"
  embodiment: str = "metaworld_sawyer"
  height: int = 480
  width: int = 640
  calls: int = 50
  warmup: int = 3
  flow_steps: int = 10
  clients: tuple[int, ...] = (1,)   # episodes served at once (lockstep rounds), a row each
  max_batch: int = 8                # the server's --max-batch (1: one plan a device call)
  batch_wait_ms: float = 0.0        # the server's --batch-wait-ms
  out: str | None = None


def _unit_stats(emb: embodiments.Embodiment) -> normalization.EmbodimentStats:
  one = lambda mask: normalization.Stats(
      mask=mask, mean=np.zeros(canonical.DIM, np.float32), std=np.ones(canonical.DIM, np.float32),
      q01=-np.ones(canonical.DIM, np.float32), q99=np.ones(canonical.DIM, np.float32),
      min=-np.ones(canonical.DIM, np.float32), max=np.ones(canonical.DIM, np.float32), count=1)
  return normalization.EmbodimentStats(one(emb.state_mask), one(emb.action_mask))


def _policy(a: Args) -> tuple[ModelPolicy, dict]:
  if a.workdir:
    return serve.build_policy(serve.Args(workdir=a.workdir, embodiment=a.embodiment,
                                         flow_steps=a.flow_steps, max_batch=a.max_batch))
  emb = embodiments.get(a.embodiment)
  if a.preset == "tiny":
    model = WorldActionModel(configs.get("tiny"), rngs=nnx.Rngs(0))
  else:  # in bf16, as bench_infer times it
    from experiments.bench_infer import untrained_bf16
    model = nnx.merge(*untrained_bf16(configs.get(a.preset)))
  policy = ModelPolicy(model, _unit_stats(emb), emb.name, {k: k for k in emb.views},
                       flow_steps=a.flow_steps)
  return policy, serve.metadata(policy, None, f"untrained {a.preset}", a.max_batch)


def _serve(a: Args, ports) -> None:
  """The server process: the policy, warmed up, on a free port (sent back through `ports`)."""
  policy, meta = _policy(a)
  batcher = PlanBatcher(policy.planner, a.max_batch, a.batch_wait_ms)
  serve.warm_up(policy, batcher)
  with batcher, serve.make_server(policy, batcher, meta, "127.0.0.1", 0) as server:
    ports.put((server.socket.getsockname()[1], meta["checkpoint"], jax.devices()[0].device_kind))
    server.serve_forever()


def _started(proc, ports, timeout: float = 900.0):
  """The server's (port, checkpoint, device) once it serves; an error as soon as it died."""
  deadline = time.perf_counter() + timeout
  while time.perf_counter() < deadline:
    try:
      return ports.get(timeout=1.0)
    except queue.Empty:
      if not proc.is_alive():
        raise RuntimeError(f"the server process exited with code {proc.exitcode} before "
                           "serving (its traceback is above)") from None
  proc.terminate()
  raise TimeoutError(f"the server did not start serving in {timeout:.0f} s")


def main(a: Args) -> list[dict]:
  """A row per entry of `--clients`, all against one server (compiled once)."""
  # The server in a process of its own, as on a robot's network: no GIL shared with the
  # client, and the only one here to start a jax backend (the device is its).
  ctx = multiprocessing.get_context("spawn")
  ports = ctx.Queue()
  proc = ctx.Process(target=_serve, args=(a, ports), daemon=True)
  proc.start()
  try:
    port, checkpoint, device = _started(proc, ports)
    return [benchlog.emit({"bench": "serve", "device": device, "checkpoint": checkpoint,
                           **_rounds(a, f"ws://127.0.0.1:{port}", n)}, a.out)
            for n in a.clients]
  finally:
    proc.terminate()
    proc.join(timeout=30)


def _rounds(a: Args, url: str, n: int) -> dict:
  """`a.calls` timed rounds of `n` lockstep episodes (each on its own connection)."""
  emb = embodiments.get(a.embodiment)
  rng = np.random.default_rng(0)
  request = lambda: wire.observation(
      {k: rng.integers(0, 256, (a.height, a.width, 3), np.uint8) for k in emb.views},
      1 + 0.1 * rng.standard_normal(emb.state_dim), emb.state_keys)
  clients = [PolicyClient(url) for _ in range(n)]
  rows = []
  for i in range(1 + a.warmup + a.calls):
    if i == 1 + a.warmup:
      t0 = time.perf_counter()
    start = {"task": "benchmark the round trip", "seed": 0} if i == 0 else {"executed": 8}
    for c in clients:
      c.send(request() | start)
    for c in clients:
      reply = c.receive()
      if i > a.warmup:
        rows.append((reply["client_timing"]["round_trip_ms"], reply["server_timing"]["infer_ms"],
                     reply["server_timing"]["batch"]))
  elapsed = time.perf_counter() - t0
  for c in clients:
    c.close()
  trip, infer, batch = np.array(rows).T
  pct = lambda x, q: round(float(np.percentile(x, q)), 3)
  return {
      "embodiment": emb.name, "views": len(emb.views), "image": [a.height, a.width],
      "calls": a.calls, "flow_steps": a.flow_steps, "request_bytes": len(wire.pack(request())),
      "clients": n, "max_batch": a.max_batch, "batch_wait_ms": a.batch_wait_ms,
      "batch_mean": round(float(batch.mean()), 2), "plans_per_s": round(n * a.calls / elapsed, 1),
      "round_trip_ms_p50": pct(trip, 50), "round_trip_ms_p99": pct(trip, 99),
      "infer_ms_p50": pct(infer, 50), "infer_ms_p99": pct(infer, 99),
      "transport_ms_p50": pct(trip - infer, 50), "transport_ms_p99": pct(trip - infer, 99)}


if __name__ == "__main__":
  main(tyro.cli(Args))
