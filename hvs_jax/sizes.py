"""Sizes before work: a batch's memory estimated from its shapes, refused beyond the machine's.

The estimate is a lower bound: the bytes a batch must hold at once (each rollout's inputs,
its loop carry or its results), from array shapes only -- nothing is compiled or allocated.
A request whose lower bound exceeds the machine's physical memory (os.sysconf pages) cannot
run, and is refused with a ConfigError (exit 2) that gives the estimate.
"""

from __future__ import annotations

import math
import os

import jax
import numpy as np

from hvs_jax.config import ConfigError

KEY_BYTES = 8  # a threefry PRNG key: 2 x uint32


def machine_bytes() -> int:
    """Physical memory of this machine [bytes] (os.sysconf)."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def leaf_bytes(x) -> int:
    """Bytes of one array or jax.ShapeDtypeStruct (a typed PRNG key counts KEY_BYTES)."""
    n = math.prod(x.shape)
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        return n * KEY_BYTES
    return n * np.dtype(x.dtype).itemsize


def tree_bytes(tree) -> int:
    """Bytes of every array leaf of a pytree."""
    return sum(leaf_bytes(x) for x in jax.tree.leaves(tree) if hasattr(x, "shape"))


def loop_rollout_bytes(task, params, scenarios) -> int:
    """Bytes one loop rollout holds: its LoopParams, its Scenario (one of the batch `scenarios`)
    and its carry (loop.init_state's shapes, traced abstractly)."""
    from hvs_jax import loop

    n = jax.tree.leaves(scenarios)[0].shape[0]
    sc0 = jax.tree.map(lambda x: x[0], scenarios)
    carry = jax.eval_shape(lambda p, sc: loop.init_state(task, p, sc), params, sc0)
    return tree_bytes(params) + tree_bytes(scenarios) // max(n, 1) + tree_bytes(carry)


def fmt_bytes(n: float) -> str:
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n:.0f} B"


def check(n_rollouts: int, bytes_per_rollout: int, what: str, available: int | None = None) -> int:
    """The batch's estimated bytes; ConfigError when they exceed the machine's memory."""
    need = n_rollouts * bytes_per_rollout
    have = machine_bytes() if available is None else available
    if need > have:
        raise ConfigError(
            f"{what}: {n_rollouts} rollouts need at least {fmt_bytes(need)} of memory "
            f"({fmt_bytes(bytes_per_rollout)} each, estimated from their shapes), more than this machine's "
            f"{fmt_bytes(have)}"
        )
    return need
