"""Multi-process start and per-process batches.

One process per host (TPU, or a GPU host with one process per GPU) joins through
`jax.distributed.initialize`. Arguments win over the environment: `WAM_COORDINATOR`
(host:port of process 0), `WAM_NUM_PROCESSES`, `WAM_PROCESS_ID`; with neither, JAX's own
cluster detection (TPU pods, SLURM, Open MPI) decides, and a single process needs nothing.
CPU processes talk through gloo collectives.
"""

from __future__ import annotations

import os

import jax
import numpy as np


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, local_device_ids=None) -> bool:
  """Join the job; returns whether more than one process takes part."""
  coordinator = coordinator or os.environ.get("WAM_COORDINATOR")
  if num_processes is None and "WAM_NUM_PROCESSES" in os.environ:
    num_processes = int(os.environ["WAM_NUM_PROCESSES"])
  if process_id is None and "WAM_PROCESS_ID" in os.environ:
    process_id = int(os.environ["WAM_PROCESS_ID"])
  explicit = coordinator is not None
  if explicit and (num_processes is None or process_id is None):
    raise ValueError("a coordinator address needs num_processes and process_id "
                     "(flags or WAM_NUM_PROCESSES / WAM_PROCESS_ID)")
  cluster = any(k in os.environ for k in ("SLURM_JOB_ID", "OMPI_COMM_WORLD_SIZE", "TPU_WORKER_ID"))
  if (explicit and num_processes == 1) or not (explicit or cluster):
    return False
  if os.environ.get("JAX_PLATFORMS", jax.config.jax_platforms or "") in ("", "cpu"):
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # before any backend starts
  if explicit:
    jax.distributed.initialize(coordinator, num_processes, process_id,
                               local_device_ids=local_device_ids)
  else:
    jax.distributed.initialize()
  return jax.process_count() > 1


def global_batch(local: dict, shardings: dict) -> dict:
  """This process's rows -> global arrays laid out by `shardings` (batch axis first).

  Each process passes the rows its data iterator produced; the global batch is their
  concatenation in process order, which the stateless sampler makes process-count invariant.
  """
  if jax.process_count() == 1:
    return {k: jax.device_put(v, shardings[k]) for k, v in local.items()}
  return {k: jax.make_array_from_process_local_data(shardings[k], np.asarray(v))
          for k, v in local.items()}
