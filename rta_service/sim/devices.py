"""Episodes sharded across JAX devices (and processes): the mesh, the inputs' placement, the outputs' gathering.

``simulate_batch`` runs one vmapped program over a batch of episodes. With ``D`` devices the batch is
``D × batch`` episodes laid out along one mesh axis, so every device runs the very program a single device
runs on ``batch`` episodes (the same width of ``vmap``, hence the same numbers, bit for bit; episodes are
independent, so the partitioned program needs no communication).

More than one host: start every process with :func:`initialize_distributed` (``jax.distributed``) before
anything touches a device; ``jax.devices()`` then lists every process's devices, each process places the
shards it owns (:func:`put`) and gathers the others' results (:func:`fetch`). Every process samples the same
initial states (same seed), so they agree on the work without exchanging it.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import rta_service._x64  # noqa: F401

AXIS = "episodes"


def select_devices(devices=None) -> list:
    """``None``: every device (of every process); an int ``d``: the first ``d``; else the given devices."""
    every = jax.devices()
    if devices is None:
        return list(every)
    if isinstance(devices, int) and not isinstance(devices, bool):
        if not 1 <= devices <= len(every):
            raise ValueError(f"devices={devices}: there are {len(every)} JAX devices ({every[0].platform}); "
                             f"give 1 to {len(every)}")
        return list(every[:devices])
    chosen = list(devices)
    if not chosen:
        raise ValueError("devices= must name at least one device")
    return chosen


def episode_sharding(devices) -> NamedSharding:
    """Episodes (the leading axis) split evenly over ``devices``."""
    return NamedSharding(Mesh(np.asarray(devices), (AXIS,)), PartitionSpec(AXIS))


def put(x: np.ndarray, sharding: NamedSharding):
    """``x`` (the whole batch, identical in every process) as a global array: each process places its own shards."""
    if jax.process_count() == 1:
        return jax.device_put(x, sharding)
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


def fetch(y) -> np.ndarray:
    """A global array's whole value on the host of every process."""
    if jax.process_count() == 1 or y.is_fully_addressable:
        return np.asarray(y)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(y, tiled=True))


def initialize_distributed(coordinator: str | None, num_processes: int | None, process_id: int | None) -> None:
    """``jax.distributed.initialize`` for a run over several hosts (all three given, or none: auto-detection on
    clusters JAX knows, e.g. SLURM). Must run before any JAX computation in the process."""
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)
