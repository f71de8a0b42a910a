"""A policy served by `experiments.serve`, from the robot's side. numpy, msgpack and
websockets only (no jax), so it runs in the robot's own environment.

    with PolicyClient("ws://gpu-host:8000") as client:
      reply = client.infer({"observation.images.corner": img0, "observation.images.gripper":
                            img1, "observation.state": state, "task": "push the puck"})
      reply["actions"]                    # [horizon, action_dim], native
      # ... run some, then: client.infer({...views, state, "executed": k})

`RemotePolicy` is `envs.closed_loop`'s policy protocol over one connection per episode, so
`closed_loop.run(make_env, specs, RemotePolicy(url, suite.VIEW_KEYS))` evaluates a served
checkpoint as the in-process `ModelPolicy` does; the lockstep episodes' requests go out
together, and the server plans them in one device call.
"""

from __future__ import annotations

import contextlib
import time

import numpy as np

from experiments import wire


class ServerError(RuntimeError):
  """The server's text reply: a request it could not plan from, or an internal error."""


class PolicyClient:
  """One connection: one episode stream on the server."""

  def __init__(self, url: str, open_timeout: float = 60.0):
    from websockets.sync.client import connect
    self._stack = contextlib.ExitStack()  # websockets >= 17.1 wants connect() entered
    self.ws = self._stack.enter_context(connect(url, compression=None, max_size=None,
                                                open_timeout=open_timeout))
    self.metadata = wire.unpack(self.ws.recv())
    if self.metadata.get("protocol") != wire.PROTOCOL:
      self.close()
      raise ServerError(f"{url} speaks {self.metadata.get('protocol')!r}, not {wire.PROTOCOL}")

  def infer(self, request: dict) -> dict:
    """The server's reply, plus `client_timing.round_trip_ms` (send to receive)."""
    self.send(request)
    return self.receive()

  def send(self, request: dict) -> None:
    """`infer`'s first half: requests sent on several connections before any reply is
    awaited are planned together (the server batches concurrent plans)."""
    self._sent = time.perf_counter()
    self.ws.send(wire.pack(request))

  def receive(self) -> dict:
    reply = self.ws.recv()
    round_trip = (time.perf_counter() - self._sent) * 1e3
    if isinstance(reply, str):
      raise ServerError(reply)
    out = wire.unpack(reply)
    out["client_timing"] = {"round_trip_ms": round_trip}
    return out

  def close(self) -> None:
    self._stack.close()

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()


class RemotePolicy:
  """`envs.closed_loop.Policy` over a served checkpoint: a connection per episode.

  `view_keys`: env view name -> the embodiment's view key (a suite's VIEW_KEYS); the env's
  state vector goes under the first state key (the server concatenates its state keys).
  `embodiment`: the robot the caller drives; a server of another is refused (KeyError, as
  `ModelPolicy.from_workdir` refuses a checkpoint without its statistics)."""

  def __init__(self, url: str, view_keys: dict[str, str], embodiment: str | None = None):
    self.url, self.view_keys = url, dict(view_keys)
    probe = PolicyClient(url)
    self.metadata = probe.metadata
    probe.close()
    if embodiment is not None and self.metadata["embodiment"] != embodiment:
      raise KeyError(f"{url} serves {self.metadata['embodiment']}, not {embodiment}")
    self.horizon = self.metadata["horizon"]
    missing = sorted(set(self.metadata["views"]) - set(self.view_keys.values()))
    if missing:
      raise ValueError(f"the server's {self.metadata['embodiment']} needs views {missing}, "
                       f"which {view_keys} does not give")
    self._clients: list[PolicyClient] = []
    self.timings: list[dict] = []       # per plan and episode: server and client timings

  def reset(self, envs, specs):
    self.close()
    self._clients = [PolicyClient(self.url) for _ in specs]
    self._starts = [{"task": env.instruction, "seed": int(s.seed)} for env, s in zip(envs, specs)]

  def _request(self, obs: dict) -> dict:
    views = {self.view_keys[v]: img for v, img in obs["views"].items() if v in self.view_keys}
    return wire.observation(views, obs["state"], self.metadata["state_keys"])

  def plan(self, obs, live, executed) -> np.ndarray:
    chunks = np.zeros((len(obs), self.horizon, self.metadata["action_dim"]), np.float32)
    live = np.nonzero(live)[0]
    for i in live:  # every episode's request first: the server plans them in one batch
      request = self._request(obs[i])
      if self._starts[i] is not None:
        request |= self._starts[i]
        self._starts[i] = None
      else:
        request["executed"] = int(executed)
      self._clients[i].send(request)
    for i in live:
      reply = self._clients[i].receive()
      chunks[i] = reply["actions"]
      self.timings.append(reply["server_timing"] | reply["client_timing"])
    return chunks

  def close(self) -> None:
    for c in self._clients:
      c.close()
    self._clients = []
