"""Closed-loop evaluation sweeps on the simulation suite.

    python -m experiments.evaluate --policies runs/demo random expert --episodes 10
    python -m experiments.evaluate --policies runs/demo --flow-steps 5 10 --replan-every 4 8 \
        --prefix 0 4 --perturbations none all:1 all:3 --out runs/eval

Tasks come from both suites (Meta-World Sawyer, simulated ALOHA); each suite gets its own
policy instance (embodiment, statistics, action box). The grid is policies (training
workdirs; `ws://host:port`, a checkpoint served by `experiments.serve`, whose flow steps and
prefix are the server's; `expert` / `random` as references) x flow steps x replan interval x
RTC prefix x perturbation; each cell rolls out `--episodes` held-out seeds
(from embedded.HELD_OUT_SEED) of every task, all episodes of a cell in one lockstep batch so
the model plans for all of them in one jitted call. `all:k` expands to every axis at level k.
Writes `episodes.csv` (one row per episode), `summary.csv`, `results.md` (success % with 95%
Wilson intervals per task and per perturbation axis), `success_vs_level.png`, and
`rollouts.rrd` (rerun: views, executed actions and every predicted chunk of the first
`--record` episodes of each policy). References ignore flow steps and prefixes.
`--open-loop-batches N` adds each checkpoint's held-out open-loop error (overall, per
component group, per horizon step) in `open_loop-<name>.json`.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import time
from pathlib import Path

import tyro

from envs import closed_loop, suite_of
from envs.perturb import AXES, Perturbation
from experiments import compile_cache, embedded, report

CONFIG_KEYS = ("policy", "flow_steps", "replan_every", "prefix")


@dataclasses.dataclass(frozen=True)
class Args:
  policies: tuple[str, ...] = ("random", "expert")   # workdirs, ws:// servers, "random", "expert"
  tasks: tuple[str, ...] = embedded.SIM_TASKS
  episodes: int = 10                                 # per task and cell
  flow_steps: tuple[int, ...] = (10,)
  replan_every: tuple[int, ...] = (8,)
  prefix: tuple[int, ...] = (0,)
  perturbations: tuple[str, ...] = ("none",)         # "none", "camera:2", "all:1", ...
  max_steps: int | None = None
  seed: int = 0
  record: int = 2
  open_loop_batches: int = 0   # > 0: also the open-loop error of each checkpoint (held-out)
  out: str = "runs/eval"
  compile_cache: str | None = None   # XLA's on-disk cache (`compile_cache`; "": off)


def expand(perturbations) -> list[Perturbation]:
  out = []
  for text in perturbations:
    if text.startswith("all:"):
      out += [Perturbation(a, int(text[4:])) for a in AXES]
    else:
      out.append(Perturbation.parse(text))
  return list(dict.fromkeys(out))


def served(name: str) -> bool:
  return name.startswith(("ws://", "wss://"))


def _label(name: str) -> str:
  """A policy's name in the recording's entity paths."""
  return name.split("://", 1)[1].replace(":", "-") if served(name) else Path(name).name


def make_policy(name: str, flow_steps: int, prefix: int, seed: int, suite):
  if name == "expert":
    return closed_loop.ExpertPolicy()
  if name == "random":
    return closed_loop.RandomPolicy(suite.ACTION_LOW, suite.ACTION_HIGH)
  if served(name):
    from experiments.remote_policy import RemotePolicy
    return RemotePolicy(name, suite.VIEW_KEYS, suite.EMBODIMENT)
  from experiments.policies import ModelPolicy  # jax only when a model is evaluated
  return ModelPolicy.from_workdir(name, suite.EMBODIMENT, suite.VIEW_KEYS, flow_steps=flow_steps,
                                  prefix_len=prefix, seed=seed)


def open_loop(workdir: str, batches: int) -> dict:
  """Held-out open-loop error of a checkpoint on the shards it was trained on."""
  from experiments import train as train_entry
  from experiments.policies import load_checkpoint
  model, meta = load_checkpoint(workdir)
  exp = train_entry.experiment_from_json(meta["config"]["experiment"])
  it, _ = train_entry.data_iterator(exp, model.config)
  try:
    return train_entry.held_out_open_loop(exp, model, it, train_entry.make_contexts(
        exp, model.config, it.shards), batches)
  finally:
    it.close()


def cells(a: Args):
  """(policy, flow_steps, replan, prefix) configurations; references collapse to one each,
  a served policy to one per replan interval (its flow steps and prefix are the server's)."""
  seen = set()
  for pol, f, k, d in itertools.product(a.policies, a.flow_steps, a.replan_every, a.prefix):
    if pol in ("expert", "random") or served(pol):
      f, d = 0, 0
      k = 1 if pol == "expert" else k
    if (pol, f, k, d) not in seen:
      seen.add((pol, f, k, d))
      yield pol, f, k, d


def main(a: Args) -> list[dict]:
  compile_cache.enable(a.compile_cache)
  out = Path(a.out)
  out.mkdir(parents=True, exist_ok=True)
  groups: dict = {}
  for task in a.tasks:
    groups.setdefault(suite_of(task), []).append(task)
  rows, recorded = [], []
  for pol in a.policies:
    if a.open_loop_batches and pol not in ("expert", "random") and not served(pol):
      ol = open_loop(pol, a.open_loop_batches)
      (out / f"open_loop-{Path(pol).name}.json").write_text(json.dumps(ol, indent=1))
      print(f"{pol} open loop:", {k: round(v, 4) for k, v in ol.items() if not isinstance(v, list)})
  for (mod, env_cls), tasks in groups.items():
    for pol, f, k, d in cells(a):
      try:
        policy = make_policy(pol, f, d, a.seed, mod)
      except KeyError as err:   # a checkpoint without this embodiment's statistics
        print(f"skipping {tasks} for {pol}: {err}")
        continue
      if served(pol):
        f, d = policy.metadata["flow_steps"], policy.metadata["prefix_len"]
      for p in expand(a.perturbations):
        rows_before = len(rows)
        specs = [closed_loop.EpisodeSpec(task, embedded.HELD_OUT_SEED + i, p)
                 for task in tasks for i in range(a.episodes)]
        keep = lambda s: (s.perturbation == Perturbation()
                          and s.seed < embedded.HELD_OUT_SEED + a.record)
        t0 = time.perf_counter()
        eps = closed_loop.run(env_cls, specs, policy, k, a.max_steps, record=keep)
        wall = time.perf_counter() - t0
        for ep in eps:
          rows.append({"policy": pol, "flow_steps": f, "replan_every": k, "prefix": d,
                       "axis": p.axis, "level": p.level, "task": ep.spec.task,
                       "seed": ep.spec.seed, "success": int(ep.success), "steps": ep.steps,
                       "continuity": closed_loop.continuity_ratio(ep.actions, ep.plan_starts)})
        recorded += [(f"{_label(pol)}/f{f}-k{k}-d{d}/{e.spec.task}-{e.spec.seed}", e)
                     for e in eps if keep(e.spec)]
        ok = sum(r["success"] for r in rows[rows_before:])
        print(f"{pol} f={f} k={k} d={d} {p.label()} {tasks}: {ok}/{len(eps)} in {wall:.1f}s",
              flush=True)
      if served(pol):
        policy.close()
  report.write_csv(rows, out / "episodes.csv")
  summary = report.aggregate(rows, [*CONFIG_KEYS, "task", "axis", "level"])
  report.write_csv(summary, out / "summary.csv")
  (out / "results.md").write_text(report.markdown(rows, CONFIG_KEYS))
  report.plot(rows, CONFIG_KEYS, out / "success_vs_level.png")
  if recorded:
    report.record_rerun(recorded, out / "rollouts.rrd")
  (out / "args.json").write_text(json.dumps(dataclasses.asdict(a), indent=1))
  print(report.markdown(rows, CONFIG_KEYS))
  return rows


if __name__ == "__main__":
  main(tyro.cli(Args))
