"""A trained checkpoint as a policy server: robots send observations over a WebSocket and get
native action chunks back.

    python -m experiments.serve --workdir runs/demo --embodiment metaworld_sawyer --port 8000

prints `serving <embodiment> on ws://HOST:PORT` once the model is compiled (a warm-up plan
runs first, so no robot waits on XLA). Each connection is one robot's episode stream: the
policy (`experiments.policies.ModelPolicy`, the closed-loop evaluation's) is shared, its
compiled planner and encoders too, and every connection keeps its own latent history,
instruction cache and RTC prefix. Connections are served in threads; plans that arrive
together go to the device as one batched call (`experiments.batching`, up to `--max-batch`
episodes), so robots served at once wait little longer than one alone.

Protocol (`wire.PROTOCOL`; frames are msgpack maps, arrays as openpi's `msgpack_numpy`, so an
openpi `WebsocketClientPolicy` can talk to it; `experiments.remote_policy` is the client):
- on connect the server sends its metadata (embodiment, view and state keys, horizon, ...);
- a request holds the embodiment's LeRobot keys: each `observation.images.*` view as uint8
  [H, W, 3] (any size: it is letterboxed onto the training canvas) and its state keys as
  float vectors; `task` (the instruction) and optionally `seed` when an episode starts (the
  first request of a connection, or one with `reset: true`); after that `executed`, how many
  actions of the last chunk ran since it came (a repeated `task` must be the episode's);
- the reply: `actions` float32 [horizon, action_dim] in the robot's native action space,
  `episode_step` (the step the chunk starts at), `plan` (its index in the episode) and
  `server_timing` (`infer_ms`: the episode's start, if any, and the plan; `batch`: the
  episodes planned in the same device call; `queue_ms`, `device_ms`: waiting for the device,
  and its call);
- a request the server cannot plan from gets a text frame naming the field, and the
  connection stays open; an internal error gets its traceback and closes the connection
  (code 1011);
- a plain HTTP `GET /healthz` answers 200 (for a container's liveness probe).
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import time
import traceback

import numpy as np
import tyro

from experiments import compile_cache, wire
from experiments.batching import PlanBatcher
from experiments.policies import ModelPolicy, load_checkpoint
from input_pipeline import embodiments, normalization

log = logging.getLogger("wam_jax.serve")


class RequestError(ValueError):
  """A request the server cannot plan from; the message names the field."""


@dataclasses.dataclass(frozen=True)
class Args:
  workdir: str = "runs/demo"        # a training workdir: its latest checkpoint (or --step)
  embodiment: str | None = None     # the robot; default: the checkpoint's only one
  step: int | None = None
  host: str = "127.0.0.1"
  port: int = 8000                  # 0: a free port (printed)
  flow_steps: int = 10
  prefix_len: int = 0               # RTC: actions of the last chunk kept as the next prefix
  seed: int = 0
  max_batch: int = 8                # plans of concurrent connections joined into one call
  batch_wait_ms: float = 0.0        # > 0: wait this long for more plans to join a call
  compile_cache: str | None = None  # XLA's on-disk cache (`compile_cache`; "": off)


class Session:
  """One connection's episode on the shared policy: a shallow copy, so the compiled planner
  and the encoders are shared and the episode state (`ModelPolicy.start`) is its own; its
  device calls go through the shared batcher."""

  def __init__(self, policy: ModelPolicy, batcher: PlanBatcher):
    self.policy, self.batcher = copy.copy(policy), batcher
    self.emb = policy.emb
    self.task = None  # the episode's instruction; None before the first

  def observation(self, request: dict) -> dict:
    """The request's views and native state as a `ModelPolicy` observation."""
    emb = self.emb
    known = set(emb.views) | set(emb.state_keys) | {"task", "seed", "reset", "executed"}
    unknown = sorted(set(request) - known)
    if unknown:
      raise RequestError(f"unknown keys {unknown}; {emb.name} takes {sorted(known)}")
    views = {}
    for key in emb.views:
      img = request.get(key)
      if img is None:
        raise RequestError(f"{key}: missing ({emb.name} needs views {list(emb.views)})")
      if not (isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 3
              and img.shape[-1] == 3 and min(img.shape[:2]) > 0):
        raise RequestError(f"{key}: expected a uint8 [H, W, 3] image, got {_describe(img)}")
      views[key] = img
    parts = []
    for key in emb.state_keys:
      x = request.get(key)
      if x is None:
        raise RequestError(f"{key}: missing ({emb.name} reads state from {list(emb.state_keys)})")
      x = np.asarray(x)
      if x.ndim != 1 or x.dtype.kind not in "fiu":
        raise RequestError(f"{key}: expected a numeric vector, got {_describe(x)}")
      parts.append(x.astype(np.float32))
    state, name = np.concatenate(parts), "+".join(emb.state_keys)
    if state.shape != (emb.state_dim,):
      raise RequestError(f"{name}: {state.shape[0]} values, {emb.name} has {emb.state_dim}")
    if not np.isfinite(state).all():
      raise RequestError(f"{name}: not finite: {state.tolist()}")
    try:
      emb.canonical_state(state[None])
    except ValueError as err:  # e.g. a zero-norm quaternion
      raise RequestError(f"{name}: {err}") from err
    return {"views": views, "state": state}

  def handle(self, request) -> dict:
    if not isinstance(request, dict):
      raise RequestError(f"a request is a msgpack map, got {type(request).__name__}")
    obs = self.observation(request)
    reset = request.get("reset", False)
    if not isinstance(reset, bool):
      raise RequestError(f"reset: expected true or false, got {reset!r}")
    task = request.get("task")
    t0 = time.perf_counter()
    if reset or self.task is None:
      seed = request.get("seed", 0)
      if not isinstance(task, str) or not task.strip():
        raise RequestError("task: an episode starts with its instruction (a non-empty string)")
      if not _is_int(seed) or seed < 0:
        raise RequestError(f"seed: expected an integer >= 0, got {seed!r}")
      self.policy.start([task], [int(seed)])
      self.task, executed = task, 0
    else:
      if task is not None and task != self.task:
        raise RequestError(f"task: {task!r} is not this episode's {self.task!r}; a new "
                           "instruction starts a new episode (reset: true)")
      executed, h = request.get("executed"), self.policy.horizon
      if not _is_int(executed) or not 0 <= executed <= h:
        raise RequestError(f"executed: how many actions of the last chunk ran since it came, "
                           f"an integer in [0, {h}], got {executed!r}")
    chunk, timing = self.batcher.plan(self.policy.prepare([obs], int(executed)))
    actions = self.policy.finish(chunk, [obs])[0]
    infer_ms = (time.perf_counter() - t0) * 1e3
    return {"actions": np.asarray(actions, np.float32), "episode_step": self.policy.step,
            "plan": self.policy.plans - 1,
            "server_timing": {"infer_ms": infer_ms, "batch": timing.batch,
                              "queue_ms": timing.queue_ms, "device_ms": timing.device_ms}}


def _is_int(x) -> bool:
  return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _describe(x) -> str:
  if isinstance(x, np.ndarray):
    return f"{x.dtype} array of shape {list(x.shape)}"
  return type(x).__name__


def metadata(policy: ModelPolicy, step: int | None, workdir: str, max_batch: int) -> dict:
  emb = policy.emb
  return {"protocol": wire.PROTOCOL, "embodiment": emb.name, "views": list(emb.views),
          "state_keys": list(emb.state_keys), "state_dim": emb.state_dim,
          "action_dim": emb.action_dim, "horizon": policy.horizon,
          "prefix_len": policy.prefix_len, "flow_steps": policy.flow_steps,
          "max_batch": max_batch,
          "checkpoint": workdir, "checkpoint_step": step}


def warm_up(policy: ModelPolicy, batcher: PlanBatcher) -> float:
  """Plans on a blank observation, at every batch size the batcher pads to (compiles the
  planner; the state is ones, valid for every registered embodiment where zeros are not: a
  zero quaternion); seconds it took."""
  emb, t0 = policy.emb, time.perf_counter()
  blank = {k: np.zeros((policy.cfg.canvas_height, policy.cfg.canvas_width, 3), np.uint8)
           for k in emb.views}
  request = wire.observation(blank, np.ones(emb.state_dim, np.float32), emb.state_keys)
  session = Session(policy, batcher)
  session.handle(request | {"task": "warm up"})
  batcher.warm_up(session.policy.prepare([session.observation(request)], 0))
  return time.perf_counter() - t0


def build_policy(a: Args) -> tuple[ModelPolicy, dict]:
  model, meta = load_checkpoint(a.workdir, a.step)
  trained = sorted(meta["stats"])
  name = a.embodiment
  if name is None:
    if len(trained) != 1:
      raise ValueError(f"checkpoint {a.workdir} has statistics for {trained}: pass --embodiment")
    name = trained[0]
  if name not in meta["stats"]:
    raise KeyError(f"checkpoint {a.workdir} (step {meta['step']}) has statistics for "
                   f"{trained}, not {name!r}: it was not trained on it")
  emb = embodiments.get(name)
  if emb.derived:
    raise ValueError(f"embodiment {name} has no native actions (its actions derive from the "
                     "next state): it cannot be served as a policy")
  policy = ModelPolicy(model, normalization.EmbodimentStats.from_json(meta["stats"][name]),
                       name, {k: k for k in emb.views}, flow_steps=a.flow_steps,
                       prefix_len=a.prefix_len, seed=a.seed)
  return policy, metadata(policy, meta["step"], a.workdir, a.max_batch)


def make_server(policy: ModelPolicy, batcher: PlanBatcher, meta: dict, host: str, port: int):
  """A `websockets` sync server for `policy`, planning through `batcher` (compile both
  first: `warm_up`); its `serve_forever` blocks, `shutdown` from another thread stops it."""
  from websockets.sync.server import serve

  def health(connection, request):  # plain HTTP GET /healthz: 200 once serving (probes)
    if request.path == "/healthz":
      return connection.respond(200, "OK\n")
    return None

  def handler(ws):
    from websockets.exceptions import ConnectionClosed
    session, peer = Session(policy, batcher), ws.remote_address
    log.info("connection from %s", peer)
    ws.send(wire.pack(meta))
    try:
      for message in ws:
        try:
          if isinstance(message, str):
            raise RequestError("requests are binary msgpack frames, not text")
          try:
            request = wire.unpack(message)
          except Exception as err:
            raise RequestError(f"not a msgpack message: {err}") from err
          ws.send(wire.pack(session.handle(request)))
        except RequestError as err:
          log.info("bad request from %s: %s", peer, err)
          ws.send(f"bad request: {err}")
    except ConnectionClosed as err:  # a robot that went away without a close frame
      log.info("connection from %s lost after %d plans: %s", peer, session.policy.plans, err)
      return
    except Exception:
      log.exception("plan failed for %s", peer)
      ws.send(traceback.format_exc())
      ws.close(1011, "internal error")
      return
    log.info("connection from %s closed after %d plans", peer, session.policy.plans)

  return serve(handler, host, port, compression=None, max_size=None, process_request=health)


def main(a: Args) -> None:
  compile_cache.enable(a.compile_cache)  # a restart loads the planner instead of compiling it
  policy, meta = build_policy(a)
  batcher = PlanBatcher(policy.planner, a.max_batch, a.batch_wait_ms)
  meta["warmup_s"] = round(warm_up(policy, batcher), 3)
  with batcher, make_server(policy, batcher, meta, a.host, a.port) as server:
    host, port = server.socket.getsockname()[:2]
    print(f"serving {meta['embodiment']} on ws://{host}:{port} "
          f"(checkpoint step {meta['checkpoint_step']}, warm-up {meta['warmup_s']} s)",
          flush=True)
    server.serve_forever()


if __name__ == "__main__":
  logging.basicConfig(level=logging.INFO, force=True)  # absl may have set up the root first
  main(tyro.cli(Args))
