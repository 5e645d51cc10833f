"""Every config key is read by the code its role says (config.py: STATIC / TRACED / TUNABLE).

STATIC: changing it changes the compiled workcell model, the loop's Task (timing, rates,
latencies, planning, execution, fusion) or the experiment built from the config.
TRACED: the rollout's outputs depend on it, read from `LoopParams.values` or through a
structure derived from it (goal, IK weights, sensor models): found by dead-code
elimination of the rollout's jaxpr, so it is exact, not a numerical accident.
TUNABLE: additionally, a traced value of it gives the same LoopParams as the config does.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax._src.interpreters import partial_eval as pe

from hvs_jax import config as C
from hvs_jax import loop, physics, workcell
from hvs_jax.experiments import servo
from hvs_jax.sensing import sense

# Perturbations that keep the config valid and move its discretised use (ticks, rates).
SPECIAL = {
    "sim.timestep_s": 0.001,
    "sim.control_dt_s": 0.004,
    "sim.tick_s": 0.2,
    "sim.kinect_rays": 32,
    "sim.stereo_rays": 32,
    "kinect.rate_hz": 2.5,
    "kinect.latency_s": 0.2,
    "stereo.rate_hz": 5.0,
    "stereo.latency_s": 0.2,
    "experiment.horizon_s": 3.0,
    "experiment.repeats": 2,
}


def other_value(key: str):
    """A valid value of `key` other than its default."""
    if key in SPECIAL:
        return SPECIAL[key]
    meta, v = C.field_meta(key), C.get(C.Config(), key)
    if meta["choices"]:
        return next(c for c in meta["choices"] if c != v)
    lo, hi = meta["lo"], meta["hi"]

    def move(x):
        y = x * 0.9 if x != 0 else lo + 0.1 * (hi - lo)
        return y if lo <= y <= hi else x * 1.05

    return jax.tree.map(move, v) if isinstance(v, tuple) else move(v)


def test_every_key_has_a_role_and_sweeps_and_tune_derive_from_it():
    keys = C.keys()
    assert set(keys) == set(C.static_keys()) | set(C.traced_keys())
    assert not set(C.static_keys()) & set(C.traced_keys())
    assert set(C.tunable_keys()) <= set(C.traced_keys())
    for k in C.tunable_keys():  # a tunable key has a range to optimise in
        assert C.field_meta(k)["lo"] is not None and C.field_meta(k)["hi"] is not None
    from hvs_jax import sweep, tune

    assert tuple(tune.TUNABLE) == C.tunable_keys()
    assert all(sweep._is_static(k) == (C.role(k) == C.STATIC) for k in keys)


def _model_digest(m) -> str:
    h = hashlib.sha256()
    for name in (
        "body_pos",
        "body_quat",
        "cam_pos",
        "cam_quat",
        "geom_size",
        "jnt_range",
        "actuator_gainprm",
        "actuator_biasprm",
        "qpos0",
        "geom_group",
        "geom_contype",
    ):
        h.update(np.ascontiguousarray(getattr(m, name)).tobytes())
    h.update(np.asarray([m.opt.timestep, m.opt.integrator]).tobytes())
    return h.hexdigest()


def _static_fingerprint(cfg: C.Config, monkeypatch) -> tuple:
    """What static keys may change: the model, the loop's Task, the experiment built from the config."""
    wc = workcell.load(cfg)
    s = sense.sensing_setup(wc, "ball")
    task = loop.Task(wc=wc, sensing=s, n_ticks=1)
    # The experiment, without its start-pose IK (a compile per workcell; not what is checked here).
    monkeypatch.setattr(servo, "_ik_starts", lambda wc_, tips, axes, q: np.tile(wc_.home_q, (len(tips), 1)))
    exp = servo.from_config(cfg)
    return (
        _model_digest(wc.mj_model),
        _model_digest(wc.physics_mj_model),  # what the execute stage steps (sim.physics)
        physics.uses_arm_step(wc),
        tuple(np.round(wc.home_q, 9)),
        wc.ids.tip_site,
        wc.ids.tool_geom_group,
        task.steps_per_tick,
        task.control_every,
        task.schedule,
        task.planning,
        task.path,
        task.execution,
        task.action_end,
        task.prediction,
        task.velocity_converged,
        s.fusion,
        s.hysteresis_on,
        s.pattern.shape,  # sim.kinect_rays
        s.stereo_pattern.shape,  # sim.stereo_rays
        exp.name,
        tuple(exp.labels),  # the protocol's cases (the ball's waypoint order names its starts)
        hashlib.sha256(np.asarray(exp.scenarios.target_pos_m).tobytes()).hexdigest(),  # the targets' paths
        exp.task.n_ticks,
    )


@pytest.mark.parametrize("key", C.static_keys())
def test_static_key_is_read_by_the_static_code(key, monkeypatch):
    base = _static_fingerprint(C.Config(), monkeypatch)
    other = _static_fingerprint(C.replace(C.Config(), {key: other_value(key)}), monkeypatch)
    assert base != other, f"static key {key} changes neither the model, the Task nor the experiment"


@pytest.fixture(scope="module")
def used_leaves():
    """LoopParams leaf paths the ball rollout's metrics depend on (jaxpr dead-code elimination), in the
    default planning or in planning = velocity with prediction on (whose keys only those modes read)."""
    found = set()
    beyond = C.replace(C.Config(), {"planner.planning": "velocity", "master.prediction": "constant_velocity"})
    for cfg in (C.Config(), beyond):
        exp = servo.build("ball", cfg, horizon_s=0.3)
        p = loop.default_params(exp.task.wc.config)
        sc = jax.tree.map(lambda x: x[0], exp.scenarios)
        closed = jax.make_jaxpr(functools.partial(loop.rollout, exp.task, sc=sc))(p)
        _, used = pe.dce_jaxpr(closed.jaxpr, [True] * len(closed.jaxpr.outvars))
        paths = [jax.tree_util.keystr(k) for k, _ in jax.tree_util.tree_flatten_with_path(p)[0]]
        found |= {path for path, u in zip(paths, used) if u}
    return found, paths


def _leaf_paths_that_differ(a: loop.LoopParams, b: loop.LoopParams) -> set:
    flat_a, flat_b = (jax.tree_util.tree_flatten_with_path(x)[0] for x in (a, b))
    return {
        jax.tree_util.keystr(k)
        for (k, x), (_, y) in zip(flat_a, flat_b)
        if not np.array_equal(np.asarray(x), np.asarray(y))
    }


def _set_by_config(key, value) -> loop.LoopParams:
    return loop.default_params(C.replace(C.Config(), {key: value}))


def _set_by_replace_values(key, value) -> loop.LoopParams:
    return loop.replace_values(loop.default_params(C.Config()), {key: value})


def _set_by_override(key, value) -> loop.LoopParams:
    return loop.default_params(C.Config(), {key: jnp.asarray(value, jnp.float32)})


# Every public way of setting a traced key on LoopParams: a config (files, --set, sweeps),
# the setter on a built LoopParams, and a traced override (hvs tune; tunable keys only).
SETTERS = {"config": _set_by_config, "replace_values": _set_by_replace_values, "override": _set_by_override}


def _setter_cases():
    for key in C.traced_keys():
        for name in SETTERS:
            if name != "override" or C.role(key) == C.TUNABLE:
                yield pytest.param(key, name, id=f"{key}-{name}")


@pytest.mark.parametrize("key, setter", list(_setter_cases()))
def test_every_setter_changes_the_key_alone_and_what_the_stages_read(key, setter):
    """The key's one leaf changes, and so does every derived structure that reads it."""
    base = loop.default_params(C.Config())
    p = SETTERS[setter](key, other_value(key))
    section, name = key.split(".")
    assert _leaf_paths_that_differ(base, p) == {f".values.{section}.{name}"}
    derived = {"goal": ("goal", "workspace"), "kinect": ("kinect",), "stereo": ("stereo",)}
    derived["weights"] = ("planner",) if name in ("w1_m", "w2_rad", "c_rad") else ()
    for structure, sections in derived.items():
        moved = bool(_leaf_paths_that_differ(getattr(base, structure), getattr(p, structure)))
        if section in sections and (structure != "goal" or section != "goal" or name in ("alpha", "near_m")):
            assert moved, f"{key} set by {setter} leaves LoopParams.{structure} unchanged"
        else:
            assert not moved, f"{key} set by {setter} changes LoopParams.{structure}"


@pytest.mark.e2e
@pytest.mark.parametrize("key, setter", list(_setter_cases()))
def test_traced_key_is_read_by_the_rollout(key, setter, used_leaves):
    used, _ = used_leaves
    changed = _leaf_paths_that_differ(loop.default_params(C.Config()), SETTERS[setter](key, other_value(key)))
    assert changed, f"traced key {key} set by {setter} does not change LoopParams"
    assert changed & used, f"traced key {key} set by {setter}: the rollout reads none of {sorted(changed)}"


@pytest.mark.parametrize("key", C.tunable_keys())
def test_tunable_key_takes_a_traced_value(key):
    v = other_value(key)
    got = jax.jit(lambda x: loop.default_params(C.Config(), {key: x}))(jnp.float32(v))
    want = loop.default_params(C.replace(C.Config(), {key: v}))
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)


def test_a_traced_override_of_a_non_tunable_key_is_refused():
    with pytest.raises(C.ConfigError, match="is not tunable"):
        loop.default_params(C.Config(), {"kinect.fov_h_deg": jnp.float32(60.0)})


def test_set_items_are_checked_like_the_file():
    cfg = C.with_sets(C.Config(), ["goal.alpha=0.7", "master.mode=kinect_only", "arm.home_q_rad=[0,0,0,0,0,0]"])
    assert cfg.goal.alpha == 0.7 and cfg.master.mode == "kinect_only" and cfg.arm.home_q_rad == (0.0,) * 6
    for item, fragment in [
        ("goal.alfa=0.7", "unknown config key 'goal.alfa'"),
        ("goal.alpha=2", "out of range"),
        ("goal.alpha=high", "must be a number"),
        ("goal.alpha", "expected section.key=value"),
        ("experiment.repeats=1.5", "must be an integer"),
    ]:
        with pytest.raises(C.ConfigError, match=fragment):
            C.with_sets(C.Config(), [item])


def test_loop_params_values_mirror_the_traced_keys():
    p = loop.default_params(C.Config())
    names = [
        f"{s.name}.{f.name}"
        for s in dataclasses.fields(p.values)
        for f in dataclasses.fields(getattr(p.values, s.name))
    ]
    assert tuple(names) == C.traced_keys()
