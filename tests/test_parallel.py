"""Sharding: a rollout batch sharded over N forced host devices gives what one device gives."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from hvs_jax import parallel

# One rollout batch (5 ball waypoints, 3 s, kinematic execution: a small compile), its metrics
# printed as JSON. Run in a fresh process per device count: the count is fixed at jax start.
_SCRIPT = """
import json, jax, numpy as np
import hvs_jax
from hvs_jax import config, loop
from hvs_jax.experiments import servo
exp = servo.build("ball", config.Config(), seed=3, horizon_s=3.0, execution="kinematic")
sc = jax.tree.map(lambda x: x[:5], exp.scenarios)
p = loop.default_params(exp.task.wc.config)
params = jax.tree.map(lambda x: np.broadcast_to(x, (5,) + np.shape(x)), p)
m = loop.run_batch(exp.task, params, sc)
print(json.dumps({"devices": len(jax.devices()), **{k: v.tolist() for k, v in m.items()}}))
"""


def _run(devices: int) -> dict:
    env = {**os.environ, "HVS_JAX_HOST_DEVICES": str(devices)}
    env.pop("XLA_FLAGS", None)  # let hvs_jax set the device count
    r = subprocess.run([sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("n", [1, 3, 4])
def test_padded_size_is_a_multiple_of_the_devices(n):
    k = parallel.n_devices()
    size = parallel.padded_size(n)
    assert size % k == 0 and n <= size < n + k


# A shard of 2 rollouts and a batch of 5 are vectorised differently by XLA, so float sums
# may round differently (measured: 3.5e-6 relative at most on final_distance_m, after 30 ticks);
# every discrete outcome must be the same. The same device count is bit for bit (test_loop).
SHARDING_RTOL = 1e-5


def test_sharded_equals_unsharded():
    """5 rollouts on 1 device and on 3 forced host devices (padded to 6): the same metrics."""
    one, three = _run(1), _run(3)
    assert (one.pop("devices"), three.pop("devices")) == (1, 3)
    assert one.keys() == three.keys()
    for k in one:
        a, b = np.asarray(one[k]), np.asarray(three[k])
        if a.dtype.kind == "f":
            np.testing.assert_allclose(a, b, rtol=SHARDING_RTOL, atol=1e-7, err_msg=k)
        else:
            np.testing.assert_array_equal(a, b, err_msg=k)
