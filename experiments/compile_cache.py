"""XLA's persistent compilation cache for the entry points (train, evaluate, serve).

A restarted server, evaluation sweep or training run loads its compiled programs from disk
instead of compiling them again: the serving `plan` of `wam-5b-serve` compiles for 63 s on
an H100 (its vectors stacked, `inference.Planner`'s default), the full-width train step for
~52 s. jax keys each entry by the program, the compile options, the devices and the
jax/jaxlib versions, so one directory serves several models, cards and versions; on a GPU
XLA's per-fusion autotuning results go there too, so a program that changed only in part
is autotuned only in part.

`compile_cache=None` (the entry points' default) keeps a directory jax was already given
(`JAX_COMPILATION_CACHE_DIR`, as the test suite sets it) and is `DEFAULT` otherwise; an
empty string turns the cache off. Only programs that took at least `min_compile_time_s` to
compile are written, so the many small ones of a start-up stay out.
"""

from __future__ import annotations

import os

import jax
from jax.experimental.compilation_cache import compilation_cache

DEFAULT = "~/.cache/wam_jax/xla"


def enable(path: str | None = None, min_compile_time_s: float = 1.0) -> str | None:
  """Point jax's persistent cache at `path` (created if missing) and return the directory,
  or None where the cache is off.

  Takes effect for the compiles after it, also in a process that has compiled before (jax
  decides whether to use the cache at its first compile: `reset_cache` makes it decide
  again)."""
  if path is None:
    given = jax.config.jax_compilation_cache_dir
    if given:
      return given
    path = DEFAULT
  directory = os.path.abspath(os.path.expanduser(path)) if path else None
  if directory is not None:
    os.makedirs(directory, exist_ok=True)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
  jax.config.update("jax_compilation_cache_dir", directory)
  compilation_cache.reset_cache()
  return directory
