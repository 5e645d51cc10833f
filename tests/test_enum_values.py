"""Every allowed value of every enum-valued config key runs: a four-tick rollout of finite metrics.

Values that are static (tool, integrator, fusion, planning, execution, experiment) compile
a loop each; master.mode is traced and runs in one batch. A value that cannot work fails
here, not as a traceback in a user's sweep (e.g. the inverse-variance fusion once did).
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from hvs_jax import config as C
from hvs_jax import loop
from hvs_jax.experiments import servo

HORIZON_S = 0.4  # four ticks: every stage runs, the Kinects fire, a plan is made (free motion needs 4)

ENUM_KEYS = [k for k in C.keys() if C.field_meta(k)["choices"]]
CASES = [(k, v) for k in ENUM_KEYS for v in C.field_meta(k)["choices"]]


def test_the_enum_keys_are_the_ones_covered():
    assert set(ENUM_KEYS) == {"workcell.tool", "sim.integrator", "master.mode", "master.fusion",
                              "planner.planning", "planner.execution", "experiment.name"}


@pytest.mark.parametrize("key, value", CASES, ids=[f"{k}={v}" for k, v in CASES])
def test_each_enum_value_runs_a_rollout(key, value):
    cfg = C.replace(C.Config(), {key: value, "experiment.horizon_s": HORIZON_S})
    exp = servo.from_config(cfg)
    sc = jax.tree.map(lambda x: x[:1], exp.scenarios)
    p = loop.default_params(cfg)
    m = loop.run_batch(exp.task, *loop.cross([p], sc))
    for name, v in m.items():
        assert np.all(np.isfinite(np.asarray(v, float))), (key, value, name)
    assert exp.task.n_ticks == 4 and 0 <= int(m["einh_ticks"][0]) <= 4
    if key == "master.mode" and value == "kinect_only":
        assert int(m["einh_ticks"][0]) == 0
