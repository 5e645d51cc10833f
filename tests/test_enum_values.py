"""Every allowed value of every enum-valued config key makes a working rollout.

Each value runs a four-tick rollout for real (every stage runs, the Kinects fire, a plan is
made) and gives finite metrics of the right shapes; a value that cannot work fails here (the
inverse-variance fusion once raised while tracing, `sim.integrator = implicit` at put_model).

A static value compiles a loop of its own (~20 s cold on 2 cores, ~10 s of tracing and loading
warm), so the values share programs: each program in `PROGRAMS` is one experiment with one
non-default value of several keys at once, in both Master modes (master.mode is traced: one
batch). The default of a static key is the program every other test compiles. The tools come
with the experiments that use them (straw: the straw, hand: the gripper; the others touch):
`servo.build` picks the tool by experiment, so a `workcell.tool` in the config alone would not
reach the rollout.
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
MODES = C.field_meta("master.mode")["choices"]
TOOL_OF = {
    "straw": "straw",
    "hand": "gripper",
    "drifting_head": "straw",
    "moving_hand": "gripper",
}  # servo.build's tool by experiment; the others: touch

# Each value of a key in one program; values that interact in the code share a program
# (prediction and kalman_all: the Kalman filter; ball_order: the ball only).
PROGRAMS = {
    "ball": {
        "experiment.ball_order": "random",
        "experiment.action_end": "contact",
        "sim.integrator": "euler",
        "master.fusion": "all",
        "master.hysteresis_on": "frustum",
        "planner.planning": "parallel",
    },
    "bullseye": {"sim.integrator": "rk4", "master.fusion": "inverse_variance", "planner.path": "joint"},
    "straw": {"sim.physics": "workcell"},
    "hand": {"planner.planning": "velocity", "planner.velocity_converged": "tracking"},
    "free": {"planner.execution": "kinematic"},
    "moving": {"master.prediction": "constant_velocity", "master.fusion": "kalman_all"},
    # the beyond-the-paper targets on their base experiments' values: the same program (HLO) as
    # straw's and hand's, so the compile cache serves them
    "moving_hand": {"planner.planning": "velocity", "planner.velocity_converged": "tracking"},
    "drifting_head": {"sim.physics": "workcell"},
}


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
        "planner.velocity_converged",
        "experiment.name",
        "experiment.ball_order",
        "experiment.action_end",
    }


def _covered() -> set[tuple[str, str]]:
    """(key, value) pairs the programs run, besides the defaults."""
    pairs = {("master.mode", m) for m in MODES} | {("experiment.name", name) for name in PROGRAMS}
    pairs |= {("workcell.tool", TOOL_OF.get(name, "touch")) for name in PROGRAMS}
    return pairs | {kv for values in PROGRAMS.values() for kv in values.items()}


def test_every_value_runs_in_a_program():
    """Each allowed value of each enum key is its default or set in one of PROGRAMS."""
    default, covered = C.Config(), _covered()
    missing = [
        (k, v)
        for k in ENUM_KEYS
        for v in C.field_meta(k)["choices"]
        if v != C.get(default, k) and (k, v) not in covered
    ]
    assert not missing, missing


@pytest.mark.e2e
@pytest.mark.parametrize("name", list(PROGRAMS))
def test_each_program_runs_a_rollout_in_each_mode(name):
    """A four-tick rollout of the experiment with its values, in every Master mode (one batch, one compile)."""
    values = PROGRAMS[name]
    cfg = C.replace(C.Config(), {**values, "experiment.name": name, "experiment.horizon_s": HORIZON_S})
    exp = servo.from_config(cfg)
    task = exp.task
    for key, value in values.items():  # every value reaches the program's config
        assert C.get(task.wc.config, key) == value, (name, key)
    assert task.wc.config.workcell.tool == TOOL_OF.get(name, "touch")
    assert (task.execution, task.planning) == (cfg.planner.execution, cfg.planner.planning)
    sc = jax.tree.map(lambda x: x[:1], exp.scenarios)
    p = loop.default_params(cfg)
    m = loop.run_batch(task, *loop.cross([loop.with_mode(p, mode) for mode in MODES], sc))
    assert m["success"].shape == (len(MODES),) and m["success"].dtype == bool
    for metric, v in m.items():
        assert np.all(np.isfinite(np.asarray(v, float))), (name, metric)
    assert task.n_ticks == 4 and np.all(m["einh_ticks"] <= 4)
    assert int(m["einh_ticks"][MODES.index("kinect_only")]) == 0
