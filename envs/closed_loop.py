"""Closed-loop rollouts of many episodes in lockstep, with chunked execution and replanning.

All episodes of a batch step together, so a policy plans for every live episode in one call
(the model's inference is batched and jitted across environments); physics and rendering
stay per environment on the CPU. A policy returns native action chunks [N, H, A]; the first
`replan_every` actions of each chunk are executed, then it plans again, told how many actions
of its last chunk ran (what an RTC prefix needs). Finished episodes stop stepping.

    episodes = run(make_env, [EpisodeSpec("reach-v3", seed) for seed in range(8)], policy)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from envs.perturb import Perturbation


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
  task: str
  seed: int
  perturbation: Perturbation = Perturbation()


@dataclasses.dataclass
class Episode:
  spec: EpisodeSpec
  success: bool
  steps: int
  actions: np.ndarray                 # [T, A] executed native actions
  states: np.ndarray                  # [T, S] native states the actions were chosen at
  plan_starts: list[int]              # steps at which a new chunk began executing
  chunks: list[np.ndarray] = dataclasses.field(default_factory=list)   # [H, A] per plan
  views: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # recorded frames


class Policy(Protocol):
  horizon: int

  def reset(self, envs: Sequence, specs: Sequence[EpisodeSpec]) -> None: ...

  def plan(self, obs: Sequence[dict], live: np.ndarray, executed: int) -> np.ndarray:
    """[N, H, A] native chunks for all N episodes (rows of finished ones are ignored)."""


def run(make_env: Callable[[str], object], specs: Sequence[EpisodeSpec], policy: Policy,
        replan_every: int = 8, max_steps: int | None = None,
        record: bool | Callable[[EpisodeSpec], bool] = False) -> list[Episode]:
  """Roll out `specs` together; `record` (or `record(spec)`, per episode) keeps the views and
  every predicted chunk."""
  if replan_every < 1:
    raise ValueError(f"replan_every must be >= 1, got {replan_every}")
  k = min(replan_every, policy.horizon)
  envs = [make_env(s.task) for s in specs]
  obs = [env.reset(s.seed, s.perturbation) for env, s in zip(envs, specs)]
  policy.reset(envs, specs)
  n = len(specs)
  limits = np.array([max_steps or env.task.max_steps for env in envs])
  live = np.ones(n, bool)
  steps = np.zeros(n, int)
  actions = [[] for _ in range(n)]
  states = [[] for _ in range(n)]
  starts = [[] for _ in range(n)]
  chunks = [[] for _ in range(n)]
  rec = [bool(record(s)) if callable(record) else bool(record) for s in specs]
  views = [{v: [] for v in o.get("views", {})} if r else {} for o, r in zip(obs, rec)]
  chunk, executed = None, 0
  for t in range(int(limits.max())):
    if chunk is None or executed == k:
      chunk = np.asarray(policy.plan(obs, live, executed if t else 0))
      executed = 0
      for i in np.nonzero(live)[0]:
        starts[i].append(t)
        if rec[i]:
          chunks[i].append(chunk[i])
    for i in np.nonzero(live)[0]:
      a = chunk[i, executed]
      if rec[i]:
        for v, x in obs[i]["views"].items():
          views[i][v].append(x)
      actions[i].append(a)
      states[i].append(obs[i]["state"])
      obs[i] = envs[i].step(a)
      steps[i] += 1
      if envs[i].success or steps[i] >= limits[i]:
        live[i] = False
    executed += 1
    if not live.any():
      break
  for env in envs:
    env.close()
  return [Episode(s, bool(env.success), int(steps[i]), np.asarray(actions[i], np.float32),
                  np.asarray(states[i], np.float32), starts[i], chunks[i],
                  {v: np.stack(x) for v, x in views[i].items() if x})
          for i, (s, env) in enumerate(zip(specs, envs))]


def continuity_ratio(actions: np.ndarray, plan_starts: Sequence[int]) -> float:
  """Mean action change across chunk boundaries over the mean change within chunks.

  1 means boundaries are as smooth as the plans themselves; action "jetting" at replans
  shows as a ratio well above 1 (the paper's figure on RTC). NaN when either set is empty.
  """
  step = np.linalg.norm(np.diff(actions, axis=0), axis=-1)   # step[t-1]: a_t - a_{t-1}
  boundary = np.zeros(len(step), bool)
  for s in plan_starts:
    if 0 < s < len(actions):
      boundary[s - 1] = True
  if not boundary.any() or boundary.all():
    return float("nan")
  return float(step[boundary].mean() / max(step[~boundary].mean(), 1e-12))


class StepPolicy:
  """A per-step function of one observation as a policy (one action per plan)."""

  horizon = 1

  def __init__(self, fn):
    self.fn = fn

  def reset(self, envs, specs):
    pass

  def plan(self, obs, live, executed):
    return np.stack([np.asarray(self.fn(o), np.float32) for o in obs])[:, None]


class ExpertPolicy:
  """The environment's scripted expert, one action per plan (it reacts every step)."""

  horizon = 1

  def reset(self, envs, specs):
    self._experts = [env.expert() for env in envs]

  def plan(self, obs, live, executed):
    return np.stack([e(o) for e, o in zip(self._experts, obs)])[:, None]


class RandomPolicy:
  """Uniform actions in the native box [low, high], seeded per episode (batch-independent)."""

  def __init__(self, low, high, horizon: int = 8):
    self.low, self.high = np.asarray(low, np.float32), np.asarray(high, np.float32)
    self.horizon = horizon

  def reset(self, envs, specs):
    self._rngs = [np.random.default_rng([s.seed, 99]) for s in specs]

  def plan(self, obs, live, executed):
    return np.stack([r.uniform(self.low, self.high, (self.horizon, self.low.size))
                     for r in self._rngs]).astype(np.float32)
