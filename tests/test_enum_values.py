"""Every allowed value of every enum-valued config key makes a working rollout.

Each value runs a four-tick rollout for real (every stage runs, the Kinects fire, a plan is
made) and gives finite metrics of the right shapes; a value that cannot work fails here (the
inverse-variance fusion once raised while tracing, `sim.integrator = implicit` at put_model).
Static values compile a loop each (~30 s cold on 2 cores, then the persistent cache);
master.mode is traced, so the fusion test runs both modes in one batch.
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
        "sim.physics",
        "master.mode",
        "master.fusion",
        "master.hysteresis_on",
        "master.prediction",
        "planner.planning",
        "planner.path",
        "planner.execution",
        "experiment.name",
        "experiment.ball_order",
        "experiment.action_end",
    }


def _experiment(key, value):
    cfg = C.replace(C.Config(), {key: value, "experiment.horizon_s": HORIZON_S})
    return cfg, servo.from_config(cfg)


FUSIONS = C.field_meta("master.fusion")["choices"]
MODES = C.field_meta("master.mode")["choices"]
# master.mode and master.fusion run below, every pair of them; the default of a static key is
# the program every other test compiles, so only the other values need a compile of their own.
STATIC_CASES = [(k, v) for k, v in CASES if k not in ("master.mode", "master.fusion") and v != C.get(C.Config(), k)]


@pytest.mark.parametrize("key, value", STATIC_CASES, ids=[f"{k}={v}" for k, v in STATIC_CASES])
def test_each_static_enum_value_runs_a_rollout(key, value):
    cfg, exp = _experiment(key, value)
    assert C.get(cfg, key) == value
    sc = jax.tree.map(lambda x: x[:1], exp.scenarios)
    m = loop.run_batch(exp.task, *loop.cross([loop.default_params(cfg)], sc))
    assert m["success"].shape == (1,) and m["success"].dtype == bool
    for name, v in m.items():
        assert np.all(np.isfinite(np.asarray(v, float))), (key, value, name)
    assert exp.task.n_ticks == 4 and int(m["einh_ticks"][0]) <= 4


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
