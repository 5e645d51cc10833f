"""A stand-in for `loop.run_batch` of the same contract (tests/test_probe.py), and a driver:

    python tests/_fake_batch.py ARGV...

runs `hvs ARGV` in this process with the fake, as the `hvs` command does (its signal handling
included), so that a sweep's store runs in a subprocess (under `ulimit -f`, or signalled)
without compiling the loop. With FAKE_SLOW_COMPILE=K the K-th chunk (0-based) first prints
"fake: compiling" on stderr and compiles a program of its own for a few seconds (a chain of
1500 ops, unique to the process so that no compilation cache holds it).

A Dask worker started with this file as its preload (`LocalCluster(preload=[this file])`, or
DASK_DISTRIBUTED__WORKER__PRELOAD naming it) computes its chunks with the fake too (`dask_setup`).
"""

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from hvs_jax import _env, cli, loop

_CALLS = [0]


def _slow_compile() -> None:
    c = 1.0 + os.getpid() * 1e-9

    def chain(x):
        for i in range(1500):
            x = jnp.sin(x) * c + jnp.cos(x * i)
        return x

    print("fake: compiling", file=sys.stderr, flush=True)
    jax.jit(chain).lower(jnp.ones(8)).compile()


def fake_run_batch(task, ps, scs, pad_to=None):
    """Metrics of a chunk as the loop returns them, deterministic in each row's alpha and index."""
    if os.environ.get("FAKE_SLOW_COMPILE") == str(_CALLS[0]):
        _slow_compile()
    _CALLS[0] += 1
    n = len(jax.tree.leaves(scs)[0])
    a = np.asarray(ps.values.goal.alpha, float)
    i = np.arange(n)
    return {
        "success": i % 3 != 0,
        "failed": np.zeros(n, bool),
        "time_to_goal_s": 1.0 + a + 0.01 * i,
        "iterations": np.full(n, 5),
        "accuracy_m": 0.01 + 0.001 * i * a,
        "min_distance_m": np.full(n, 0.005),
        "einh_ticks": i,
        "lost_ticks": np.zeros(n, int),
    }


def dask_setup(worker) -> None:
    """Dask's preload hook, run in each worker process at its start: the fake batch there too."""
    loop.run_batch = fake_run_batch


if __name__ == "__main__":
    _env.exit_on_signals()  # as `import hvs_jax` does for the hvs command
    loop.run_batch = fake_run_batch
    sys.exit(cli.main(sys.argv[1:]))
