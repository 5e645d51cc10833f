"""The experiment registry (experiments/registry.py): every experiment has a builder, unknown
names are refused as before, a new experiment is one registration away, and a name is taken once.
Stage-level: no rollout; the dummy experiment builds no IK."""

import numpy as np
import pytest

from hvs_jax import config as C
from hvs_jax.experiments import BUILDER_MODULES, common, registry, servo


@pytest.fixture
def scratch_registry(monkeypatch):
    """The registry's table, restored after the test (a registration here leaves no trace)."""
    monkeypatch.setattr(registry, "_BUILDERS", dict(registry._BUILDERS))
    return registry


def test_every_experiment_has_a_builder_in_the_order_of_old():
    assert (
        servo.EXPERIMENTS
        == (
            "ball",
            "bullseye",
            "straw",
            "hand",
            "free",
            "moving",
            "moving_hand",
            "drifting_head",
        )
        == registry.EXPERIMENTS
    )
    assert servo.EXPERIMENTS[: len(servo.PAPER_EXPERIMENTS)] == servo.PAPER_EXPERIMENTS
    for name in servo.EXPERIMENTS:
        b = registry.builder(name)
        assert b.name == name and callable(b.build) and b.horizon_s > 0
        assert b.build.__module__ == f"hvs_jax.experiments.{name}"  # one module each
        assert b.build.__doc__ and "Sec. 3." in b.build.__doc__  # each quotes its paper protocol
    assert set(BUILDER_MODULES) == set(servo.EXPERIMENTS)
    assert set(servo.PAPER) == {(e, m) for e in servo.EXPERIMENTS for m in servo.MODES}
    assert servo.PAPER[("ball", "hybrid")]["success_rate"] == 0.95
    assert servo.PAPER[("straw", "kinect_only")] == dict.fromkeys(servo.PAPER[("ball", "hybrid")])  # not reported


def test_unknown_experiment_is_refused_as_before():
    known = "ball, bullseye, straw, hand, free, moving, moving_hand, drifting_head"
    with pytest.raises(ValueError, match=rf"^unknown experiment 'juggle' \(known: {known}\)$"):
        servo.build("juggle")
    with pytest.raises(ValueError, match=r"^unknown experiment 'juggle'"):
        registry.builder("juggle")


def test_a_new_experiment_is_one_registration(scratch_registry):
    """Registering a builder makes servo.build dispatch to it with the resolved Setup; the
    other experiments' builders are the same objects as before."""
    before = {e: scratch_registry.builder(e) for e in servo.EXPERIMENTS}
    seen = {}

    @scratch_registry.register("_test_dummy", horizon_s=1.5, tool="straw")
    def dummy(s: common.Setup) -> common.Experiment:
        seen["setup"] = s
        return common.Experiment(name=s.name, task=None, scenarios=None, labels=["only"])

    assert "_test_dummy" in registry.EXPERIMENTS and registry.EXPERIMENTS[:-1] == servo.EXPERIMENTS
    cfg = C.replace(C.Config(), {"experiment.target_speed_m_s": 0.2})
    exp = servo.build("_test_dummy", cfg, repeats=3, seed=7, planning="stop_and_go")
    assert exp.name == "_test_dummy" and exp.labels == ["only"]
    s = seen["setup"]
    assert s.wc.config.workcell.tool == "straw" and s.cfg is cfg and s.repeats == 3
    assert s.n_ticks == round(1.5 / cfg.sim.tick_s) and s.tick_s == cfg.sim.tick_s and s.speed_m_s == 0.2
    assert s.planning == "stop_and_go" and s.execution == cfg.planner.execution
    assert s.ik_starts is servo._ik_starts
    assert s.rng.integers(1 << 30) == np.random.default_rng(7).integers(1 << 30)
    assert {e: scratch_registry.builder(e) for e in servo.EXPERIMENTS} == before


def test_a_name_is_registered_once(scratch_registry):
    with pytest.raises(ValueError, match=r"'ball' is already registered \(by hvs_jax\.experiments\.ball\.build\)"):
        scratch_registry.register("ball", horizon_s=1.0)(lambda s: None)
    assert scratch_registry.builder("ball").build.__module__ == "hvs_jax.experiments.ball"
