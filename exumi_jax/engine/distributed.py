"""Several JAX processes as one run (``distributed=true``): start-up, global batches, host values.

One process per host (or per GPU group), each with its local devices; together they form one
mesh over every device. The rules the training package follows:

- :func:`initialize` runs before the first computation: ``jax.distributed.initialize`` with the
  coordinator from ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID`` when
  they are set, else JAX's own cluster detection (SLURM, Open MPI, TPU pods...). On CPU the
  collectives go through gloo.
- ``trainer.batch_size`` is the global batch; each process loads ``batch_size / processes``
  samples, and :func:`global_batch` assembles the global ``jax.Array`` (process 0's rows first),
  so a group computes on exactly the batch a single process would.
- :func:`host_value` reads a replicated array (metrics, the state to save) on any process;
  :func:`local_rows` reads this process's rows of a batch-sharded one (predictions), and
  :func:`sum_over_processes` adds up per-process sums (eval errors) so every process gets the
  whole validation set's metrics.
- Files (``metrics.jsonl``, ``config.json``, panels, the run_dir lock) are written by process 0;
  orbax coordinates the checkpoint writes, and grain saves each process's iterator.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np
from jax.sharding import NamedSharding

__all__ = [
    "ENV_KEYS",
    "initialize",
    "process_batch_size",
    "global_batch",
    "host_value",
    "local_rows",
    "sum_over_processes",
]

ENV_KEYS = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def initialize(environ: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Join the process group (see the module docstring); returns the arguments it passed to
    ``jax.distributed.initialize``. A partial or malformed set of the ``JAX_*`` variables is a
    ValueError naming them; calling it twice in a process is a no-op."""
    env = os.environ if environ is None else environ
    given = {k: env[k] for k in ENV_KEYS if env.get(k, "") != ""}
    kwargs: dict[str, Any] = {}
    if given:
        if len(given) != len(ENV_KEYS):
            missing = [k for k in ENV_KEYS if k not in given]
            raise ValueError(
                f"distributed=true: {sorted(given)} are set but {missing} are not; set all "
                f"of {list(ENV_KEYS)} (or none, for JAX's cluster detection)"
            )
        try:
            kwargs = {
                "coordinator_address": given["JAX_COORDINATOR_ADDRESS"],
                "num_processes": int(given["JAX_NUM_PROCESSES"]),
                "process_id": int(given["JAX_PROCESS_ID"]),
            }
        except ValueError as err:
            raise ValueError(
                f"distributed=true: JAX_NUM_PROCESSES / JAX_PROCESS_ID: {err}"
            ) from None
        if not 0 <= kwargs["process_id"] < kwargs["num_processes"]:
            raise ValueError(
                f"JAX_PROCESS_ID {kwargs['process_id']} not in [0, {kwargs['num_processes']})"
            )
    if jax.distributed.is_initialized():
        return kwargs
    if env.get("JAX_PLATFORMS", "cpu").split(",")[0] in ("", "cpu"):
        # CPU devices of different processes talk through gloo (no collectives otherwise)
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**kwargs)
    return kwargs


def process_batch_size(global_batch_size: int) -> int:
    """This process's share of a global batch; ValueError when it does not divide evenly."""
    n = jax.process_count()
    if global_batch_size % n:
        raise ValueError(
            f"trainer.batch_size {global_batch_size} (the global batch) must be divisible by "
            f"the {n} processes"
        )
    return global_batch_size // n


def global_batch(local: np.ndarray, sharding: NamedSharding) -> jax.Array:
    """The global array whose rows are every process's ``local`` rows, in process order
    (one process: ``local`` itself, on the sharding's devices)."""
    return jax.make_array_from_process_local_data(sharding, np.asarray(local))


def host_value(x: Any) -> Any:
    """A replicated array (or pytree of them) as numpy on this process; leaves that are not
    ``jax.Array`` pass through."""

    def one(a):
        if isinstance(a, jax.Array):
            return a if a.is_fully_addressable else a.addressable_data(0)
        return a

    return jax.device_get(jax.tree.map(one, x))


def local_rows(x: jax.Array) -> np.ndarray:
    """This process's rows of an array sharded along its leading axis (the rows of the local
    batch it was computed from), as numpy; an array on this process only (numpy, or a
    single-process ``jax.Array``) is returned whole."""
    if not isinstance(x, jax.Array) or x.is_fully_addressable:
        return np.asarray(x)
    shards: dict[int, np.ndarray] = {}
    for s in x.addressable_shards:  # replicas along other axes give the same rows once
        shards.setdefault(s.index[0].start or 0, np.asarray(s.data))
    return np.concatenate([shards[k] for k in sorted(shards)], axis=0)


def sum_over_processes(tree: Any) -> Any:
    """Elementwise sums of a pytree of numbers / arrays over the processes (identity for one)."""
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils

    # float32: what the collectives carry without jax_enable_x64
    gathered = multihost_utils.process_allgather(
        jax.tree.map(lambda a: np.asarray(a, np.float32), tree)
    )
    return jax.tree.map(lambda g: np.sum(np.asarray(g), axis=0), gathered)
