"""hvs tune: the parameter mapping, the spec's checks, the gradient check and a small tuning that must pay off."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hvs_jax import cli, loop, tune
from hvs_jax import config as config_lib
from hvs_jax.experiments import servo

DATA = Path(__file__).parent / "data"

# A value inside each tunable key's range, away from the default.
TUNED_VALUES = {
    "goal.alpha": 0.55,
    "goal.near_m": 0.031,
    "goal.yaw_hold_m": 0.07,
    "master.hysteresis_m": 0.12,
    "planner.w1_m": 2e-3,
    "planner.w2_rad": 0.03,
    "planner.c_rad": 0.5,
    "planner.velocity_gain_1_s": 6.0,
    "planner.velocity_damping_m": 0.08,
    "planner.velocity_switch_m": 0.1,
    "planner.velocity_lead_s": 0.2,
}
WEIGHT_RTOL = 1e-6  # 1 / v^2 in float32 on the device against float64 on the host, then cast


FWD_RTOL = 1e-6  # float32: forward mode against the closed-form derivative


def test_value_and_grad_fwd_is_the_gradient():
    """Forward mode's value, aux and gradient of f(u, s) = sum(s sin(u) u^2), aux s.sum(),
    against the closed form df/du_i = s_i (cos(u_i) u_i^2 + 2 u_i sin(u_i)), vmapped over s
    as the Objective takes it."""
    u = jnp.array([0.3, -1.2, 2.0], jnp.float32)
    s = jnp.array([[1.0, 2.0, -0.5], [0.1, 0.0, 3.0]], jnp.float32)

    def f(u, s):
        return jnp.sum(s * jnp.sin(u) * u**2), s.sum()

    (value, aux), grad = jax.jit(jax.vmap(lambda x: tune.value_and_grad_fwd(f, u, x)))(s)
    un, sn = np.asarray(u, np.float64), np.asarray(s, np.float64)
    np.testing.assert_allclose(value, (sn * np.sin(un) * un**2).sum(1), rtol=FWD_RTOL)
    np.testing.assert_allclose(aux, sn.sum(1), rtol=FWD_RTOL)
    np.testing.assert_allclose(grad, sn * (np.cos(un) * un**2 + 2 * un * np.sin(un)), rtol=FWD_RTOL, atol=1e-7)


class _LinearObjective:
    """Stand-in for tune.Objective: rollout r's term J_r(u) = slope_r u, exact gradients, the
    same discrete path everywhere; rollout 0 jumps by `jump` just above u0 (a jump the
    discrete path does not show)."""

    def __init__(self, u0, jump):
        self.spec = type("Spec", (), {"params": ("goal.alpha",)})()
        self.slope = np.array([0.5, -0.2, 0.3, 0.1], np.float32)
        self.u0, self.jump = float(u0), jump

    def terms(self, u):
        v = (self.slope * np.float32(u[0])).astype(np.float32)
        v[0] += self.jump * (float(u[0]) > self.u0)
        return v, np.zeros(4, np.int64)

    def per_rollout(self, u):
        v, ev = self.terms(u)
        return v, self.slope[:, None].copy(), ev


@pytest.mark.parametrize("jump", [0.0, 1e-3])
def test_gradient_check_leaves_out_a_one_sided_jump(jump):
    """A rollout that jumps on one side of u0 without changing its discrete path is not compared
    (its second difference is above GRAD_CHECK_JUMP); the others' finite difference is exact."""
    u0 = np.array([0.4], np.float32)
    check = tune.gradient_check(_LinearObjective(u0[0], jump), u0, tune.FD_STEP)
    (row,) = check["params"]
    assert check["passed"], check
    assert row["rollouts_compared"] == (4 if jump == 0 else 3)
    assert row["autodiff"] == pytest.approx(row["finite_difference"], rel=1e-2)
    if jump:  # with the jump, the whole batch's difference is far off
        assert abs(row["finite_difference_all"] - row["autodiff_all"]) > 1.0


def test_every_tunable_key_is_covered_here():
    assert set(TUNED_VALUES) == set(tune.TUNABLE)


@pytest.mark.parametrize("key", sorted(TUNED_VALUES))
def test_traced_mapping_matches_the_config(key):
    """with_values(cfg, key=v), traced, == default_params(cfg with key = v), leaf by leaf."""
    cfg = config_lib.Config()
    v = TUNED_VALUES[key]
    got = jax.jit(lambda x: tune.with_values(cfg, "hybrid", [key], [x]))(jnp.float32(v))
    want = loop.default_params(config_lib.replace(cfg, {key: v}))
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=WEIGHT_RTOL)


@pytest.mark.parametrize("name", tune.SUCCESS_EXPERIMENTS)
def test_tuned_experiments_are_judged_by_the_touch(name):
    """The surrogate is a soft minimum of the distance to the ball's surface against the
    tolerance: every experiment hvs tune accepts is judged by that criterion, "touch"."""
    assert servo.build(name, config_lib.Config(), horizon_s=1.0).task.criterion == "touch"


def test_tune_moving_starts_at_the_package_defaults():
    """sweeps/tune_moving.toml tunes the moving ball at 20 cm/s with the law on EtoH and the
    prediction on, from the package defaults of the keys it tunes (docs/estimators.md)."""
    spec = tune.load_spec(DATA.parent.parent / "sweeps" / "tune_moving.toml")
    assert spec.experiment == "moving" and spec.base.experiment.name == "moving"
    assert spec.base.experiment.target_speed_m_s == 0.2 and spec.base.planner.velocity_switch_m == 1.0
    assert (spec.base.planner.planning, spec.base.master.prediction) == ("velocity", "constant_velocity")
    assert "planner.velocity_lead_s" in spec.params
    for k in spec.params:
        assert config_lib.get(spec.base, k) == config_lib.get(config_lib.Config(), k), k
    assert all(config_lib.get(config_lib.Config(), k) in v for k, v in spec.grid.items())  # the grid holds the start


def _spec_file(tmp_path, text):
    p = tmp_path / "t.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "text, message",
    [
        ("[tune]\nexperiment = 'bullseye'\n", "is not one of"),
        ("[tune]\nparams = ['arm.kp_nm_per_rad']\n", "cannot be tuned"),
        ("[tune]\ntrain_seeds = [1]\nheldout_seeds = [1]\n", "must not overlap"),
        ("[tune]\ncases = [99]\n", "out of range"),
        ("[tune]\nsteps = -1\n", "integer in \\[0, 10000\\]"),
        ("[tune]\nlr = 0.1\n", "unknown key 'tune.lr'"),
        ("[relax]\nswitch_temperature_m = 0\n", "relax.switch_temperature_m = 0.0 is out of range"),
        ("[grid]\n'goal.alpha' = [2.0]\n", "out of range"),
        ("[tune]\nparams = ['goal.alpha']\n[grid]\n'master.hysteresis_m' = [0.0]\n", "unknown key 'grid.master"),
        ("[tune]\nexperiment = 'straw'\n", "is not one of ball, free, moving"),
        ("[tune]\nheldout_seeds = [-1]\n", "list of seeds in"),
        ("[tune]\nparams = [['goal.alpha']]\n", "list of config keys"),
        ("[tune]\nparams = ['goal.alpha', 'goal.alpha']\n", "twice"),
        ("[tune]\nconfig = 3\n", "must be a path"),
        ("[tune]\ncases = [true]\n", "rollout indices"),
        ("[tune]\nsteps = 2.7\n", "must be an integer"),
        ("tune = 5\n", "must be a table"),
        ("relax = 1\n", "must be a table"),
        ("[relax]\ndither_depth = 1\n", "must be true or false"),
    ],
)
def test_bad_tune_files_are_config_errors(tmp_path, text, message):
    with pytest.raises(config_lib.ConfigError, match=message):
        tune.load_spec(_spec_file(tmp_path, text))


@pytest.mark.parametrize("text, message", [(None, "not found"), ("[tune]\nsteps = 'many'\n", "must be an integer")])
def test_cli_bad_tune_file_exits_2(tmp_path, capsys, text, message):
    path = tmp_path / "t.toml"
    if text is not None:
        path.write_text(text)
    assert cli.main(["tune", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


@pytest.mark.parametrize("key", sorted(TUNED_VALUES))
def test_scale_round_trips_and_stays_in_range(key):
    """u -> theta -> u is the identity, the ends map onto the config's bounds exactly (a config
    accepts them), and ranges of more than two decades are logarithmic."""
    scale = tune.Scale.of([key])
    lo, hi = tune.bounds(key)
    np.testing.assert_array_equal(scale.values([0.0]), [lo])
    np.testing.assert_array_equal(scale.values([1.0]), [hi])
    config_lib.replace(config_lib.Config(), {key: float(scale.values([0.0])[0])})
    u = np.array([0.37], np.float32)
    np.testing.assert_allclose(scale.units(scale.values(u)), u, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(scale.traced_values(jnp.asarray(u))), scale.values(u), rtol=1e-5)
    assert bool(scale.log[0]) == (lo > 0 and hi / lo > 100)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """tests/data/tune_small.toml through `hvs tune` (one compile of the relaxed loop, one of the hard one)."""
    out = tmp_path_factory.mktemp("tune")
    assert cli.main(["tune", str(DATA / "tune_small.toml"), "--out", str(out)]) == 0
    return out, json.loads((out / "summary.json").read_text())


@pytest.mark.e2e
def test_gradient_check_passes(small_run):
    _, s = small_run
    check = s["gradient_check"]
    assert check["passed"], check
    (row,) = check["params"]
    assert row["rollouts_compared"] >= 2 and row["rollouts"] == 4


@pytest.mark.e2e
def test_tuning_beats_the_start_on_held_out_seeds(small_run):
    """From alpha = 0.3 the blended gradient raises alpha, and the hard success rate on unseen seeds rises."""
    out, s = small_run
    held = {r["setting"]: r for r in s["held_out"]}
    assert s["estimator"] == "blend"
    assert s["tuned"]["goal.alpha"] > s["defaults"]["goal.alpha"] == pytest.approx(0.3)
    assert held["tuned"]["success_rate"] > held["defaults"]["success_rate"]
    assert s["objective"]["tuned"] < s["objective"]["start"]
    lines = (out / "history.csv").read_text().splitlines()
    assert lines[0] == "step,objective,rollouts,grad_norm,grad_std,weight,goal.alpha" and len(lines) == 1 + 4 + 1
    # Each of the 5 estimates: the 4 relaxed rollouts (pathwise) and 8 pairs of hard ones (smoothed).
    assert s["rollouts"] == {"tuning": 5 * (4 + 16), "grid": 0}
    assert s["grid_best"] is None


def test_physics_execution_reaches_the_relaxed_loop():
    """tune.execution = "physics": the pathwise estimator's relaxed loop executes in MJX (so its
    gradient goes through the servos: tests/test_physics.py checks forward mode through that stage
    against central differences), while the hard objective keeps the configured execution.

    The loop-level gradient check through physics (`hvs tune` runs it on every tune file with the
    pathwise estimator, tune.execution = "physics" included) is not run here: a gradient of the
    whole loop through mjx.step is one more large compile (the reverse-mode one took 2.4 min of a
    cold test run on 2 cores). `small_run` runs the same check on the same loop with kinematic
    execution."""
    import dataclasses

    spec = dataclasses.replace(tune.load_spec(DATA / "tune_small.toml"), execution="physics")
    relaxed, sc = tune._scenarios(spec, spec.train_seeds, relaxed=True)
    hard, _ = tune._scenarios(spec, spec.train_seeds, relaxed=False)
    assert (relaxed.execution, relaxed.relax) == ("physics", spec.relax)
    assert (hard.execution, hard.relax) == (spec.base.planner.execution, None)
    assert jax.tree.leaves(sc)[0].shape[0] == len(spec.cases) * len(spec.train_seeds)
