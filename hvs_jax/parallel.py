"""Sharding a rollout batch over every device (JAX's own `jax.sharding`).

On CPU hvs_jax exposes one single-threaded device per core (see `hvs_jax._env`), so a
batch sharded over `jax.devices()` runs one shard per core; on GPUs the same code shards
over the GPUs. Batches are padded to a multiple of the device count and cut back after.

Across hosts: call `initialize_distributed` (jax.distributed, with gloo collectives on CPU)
in every process before anything runs on a device; `jax.devices()`, and so the mesh, then
spans every process's devices. Every process builds the same global batch (the scenarios are
seeded), `shard_batch` places each process's share on its own devices, and `to_host`
gathers the results back to every process. tests/test_parallel.py checks forced host
devices and two local processes against one device.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

BATCH_AXIS = "batch"


@functools.cache
def mesh() -> Mesh:
    """A 1-D mesh over all devices, the rollout batch laid along it."""
    return Mesh(np.array(jax.devices()), (BATCH_AXIS,))


def n_devices() -> int:
    return mesh().devices.size


def padded_size(n: int) -> int:
    """The smallest multiple of the device count that holds `n` rollouts."""
    k = n_devices()
    return -(-n // k) * k


def batch_sharding(ndim: int, axis: int = 0) -> NamedSharding:
    """Sharding of an array of rank `ndim` whose `axis` is the rollout batch."""
    spec = [None] * ndim
    spec[axis] = BATCH_AXIS
    return NamedSharding(mesh(), P(*spec))


def pad_batch(tree, n_to: int, axis: int = 0):
    """Pad every leaf along `axis` to `n_to` by repeating its last entry (a valid rollout)."""

    def pad(x):
        x = jnp.asarray(x)
        extra = n_to - x.shape[axis]
        if extra == 0:
            return x
        last = jax.lax.slice_in_dim(x, x.shape[axis] - 1, x.shape[axis], axis=axis)
        return jnp.concatenate([x, jnp.repeat(last, extra, axis=axis)], axis=axis)

    return jax.tree.map(pad, tree)


def initialize_distributed(coordinator_address: str, num_processes: int, process_id: int) -> None:
    """Join a multi-process run (one process per host, or several on one): jax.distributed.

    On CPU the cross-process collectives are gloo's (the setting touches CPU devices only).
    Call it before anything runs on a device.
    """
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator_address, num_processes=num_processes, process_id=process_id
    )


def to_host(x) -> np.ndarray:
    """A (possibly multi-host) jax array as one numpy array on this process."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def shard_batch(tree, axis: int = 0):
    """Place every leaf with its `axis` split over the devices (sizes must divide)."""
    return jax.tree.map(lambda x: jax.device_put(x, batch_sharding(np.ndim(x), axis)), tree)
