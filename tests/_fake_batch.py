"""A stand-in for `loop.run_batch` of the same contract (tests/test_probe.py), and a driver:

    python tests/_fake_batch.py ARGV...

runs `hvs ARGV` in this process with the fake, so that a sweep's store runs in a subprocess
(e.g. under `ulimit -f`) without compiling the loop.
"""

import sys

import jax
import numpy as np

from hvs_jax import cli, loop


def fake_run_batch(task, ps, scs, pad_to=None):
    """Metrics of a chunk as the loop returns them, deterministic in each row's alpha and index."""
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


if __name__ == "__main__":
    loop.run_batch = fake_run_batch
    sys.exit(cli.main(sys.argv[1:]))
