"""Every allowed value of every enum-valued config key makes a working rollout.

Each value is traced through a whole rollout (`jax.eval_shape`: every stage, no compile),
where a value that cannot work fails (the inverse-variance fusion once raised there), and
gives Metrics of the right shapes. The values of the keys the loop branches on at run
time or that caused that failure -- master.mode (traced) and master.fusion -- also run a
four-tick rollout for real with finite metrics; compiling a loop for every static value
(~20 compiles, minutes each on 2 cores) would dwarf the rest of the suite.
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
    assert set(ENUM_KEYS) == {
        "workcell.tool",
        "sim.integrator",
        "master.mode",
        "master.fusion",
        "planner.planning",
        "planner.execution",
        "experiment.name",
        "experiment.ball_order",
    }


def _experiment(key, value):
    cfg = C.replace(C.Config(), {key: value, "experiment.horizon_s": HORIZON_S})
    return cfg, servo.from_config(cfg)


@pytest.mark.parametrize("key, value", CASES, ids=[f"{k}={v}" for k, v in CASES])
def test_each_enum_value_traces_a_rollout(key, value):
    cfg, exp = _experiment(key, value)
    sc = jax.tree.map(lambda x: x[0], exp.scenarios)
    out = jax.eval_shape(lambda p: loop.rollout(exp.task, p, sc), loop.default_params(cfg))
    assert out.success.shape == () and out.success.dtype == bool and out.time_to_goal_s.dtype == np.float32


FUSIONS = C.field_meta("master.fusion")["choices"]
MODES = C.field_meta("master.mode")["choices"]


@pytest.mark.parametrize("fusion", FUSIONS)
def test_each_fusion_runs_a_rollout_in_each_mode(fusion):
    """A four-tick rollout per fusion method, in every Master mode (traced: one batch, one compile)."""
    cfg, exp = _experiment("master.fusion", fusion)
    sc = jax.tree.map(lambda x: x[:1], exp.scenarios)
    p = loop.default_params(cfg)
    m = loop.run_batch(exp.task, *loop.cross([loop.with_mode(p, mode) for mode in MODES], sc))
    for name, v in m.items():
        assert np.all(np.isfinite(np.asarray(v, float))), (fusion, name)
    assert exp.task.n_ticks == 4 and np.all(m["einh_ticks"] <= 4)
    assert int(m["einh_ticks"][MODES.index("kinect_only")]) == 0
