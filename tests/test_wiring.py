"""The loop's wiring, tested at the level where it lives (issue 41): what connects the rules,
not the rules themselves. Each test fails on a one-line bug that every rule-level test passes:
a delay line one row too long, IK weights swapped on their way into the loop, rollouts sharing
a key, a sweep's resume skipping or repeating a chunk. No loop is compiled here (the sweep's
batch is tests/_fake_batch.py's).
"""

import dataclasses
import itertools
import sys
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hvs_jax import config as C
from hvs_jax import loop, stages, sweep, workcell
from hvs_jax.experiments import servo
from hvs_jax.sensing import sense
from hvs_jax.sensing.detection import Detection

sys.path.insert(0, str(Path(__file__).parent))
from _fake_batch import fake_run_batch  # noqa: E402  (tests/: the loop's batch without a compile)
from _store import stored_in  # noqa: E402

# ------------------------------------------------------------------ sensor latency (Sec. 3)

STEP_M = 0.01  # the target moves this far along x each tick: its position names the tick


def _seen(d, s, n=None) -> Detection:
    """A detection of exactly the target body's true position in scene `d` (one camera, or n)."""
    pos = d.xpos[s.target.body]
    shape = () if n is None else (n,)
    full = lambda v, dt: jnp.full(shape, v, dt)  # noqa: E731
    return Detection(
        position_m=jnp.broadcast_to(pos, shape + (3,)),
        detected=full(True, bool),
        pixels=full(100.0, jnp.float32),
        range_m=full(1.0, jnp.float32),
        rays=full(10, jnp.int32),
        in_view=full(True, bool),
        view_range_m=jnp.arange(1.0, 1.0 + (n or 1), dtype=jnp.float32).reshape(shape),
        sigma_m=full(0.01, jnp.float32),
    )


@pytest.fixture
def exact_cameras(monkeypatch):
    """Every camera sees the target's true position: what reaches the Master is then a frame's
    position, delayed and held by the sense stage's wiring alone."""
    monkeypatch.setattr(sense, "sense_kinects", lambda s, p, reg, d, key: _seen(d, s, len(s.kinect_cams)))
    monkeypatch.setattr(sense, "sense_stereo", lambda s, p, he, d, key, dither=False: _seen(d, s))


def _fired(t: int, every: int, delay: int) -> int:
    """The tick of the frame the Master reads at tick t: the last firing at or before t - delay
    (-1: none has arrived yet)."""
    u = t - delay
    return -1 if u < 0 else (u // every) * every


def _stage_run(cfg, n_ticks: int):
    """The loop's own wiring of the sense stage over n_ticks, the target at STEP_M * (tick + 1)
    along x: the Task's schedule, init_state's delay lines, _world's scene, stages.sense.
    Returns (schedule, the target's true position per tick, the Sensed per tick)."""
    wc = workcell.load(cfg)
    task = loop.Task(wc=wc, sensing=sense.sensing_setup(wc, "ball"), n_ticks=n_ticks)
    p = loop.default_params(cfg)
    ticks = jnp.arange(n_ticks)
    path = jnp.stack([STEP_M * (ticks + 1.0), jnp.full(n_ticks, -0.15), jnp.full(n_ticks, 0.7)], axis=1)
    sc = loop.Scenario(
        q0=jnp.asarray(wc.home_q, jnp.float32),
        target_pos_m=path,
        target_quat=jnp.array([1.0, 0.0, 0.0, 0.0]),
        key=jax.random.PRNGKey(0),
        goal_tick=jnp.int32(0),
    )
    cal = stages.calibration(p, jax.random.PRNGKey(1), jax.random.PRNGKey(2))
    xs = loop.tick_inputs(task, sc, jax.random.PRNGKey(3))

    def step(st, x):
        world = loop._world(task, sc.q0, x)
        st, seen = stages.sense(task, p, st, stages.SenseInputs(world, cal, x.tick, x.key))
        return st, (world.pose.xpos[task.sensing.target.body], seen)

    st0 = loop.init_state(task, p, sc).sense
    _, (truth, seen) = jax.jit(lambda st: jax.lax.scan(step, st, xs))(st0)
    return task.schedule, np.asarray(truth), seen


def _frame_ticks(truth, estimates, ok):
    """The tick whose true position each estimate is (-1 where no estimate is valid)."""
    assert np.all(np.diff(truth[:, 0]) > 0.5 * STEP_M), "the target must move: its position names the tick"
    d = np.linalg.norm(np.asarray(estimates)[:, None, :] - truth[None, :, :], axis=2)
    tick = np.argmin(d, axis=1)
    ok = np.asarray(ok)
    assert np.all(d[np.arange(len(tick)), tick][ok] < 1e-5), "an estimate that is no frame's position"
    return np.where(ok, tick, -1)


LATENCY_CONFIGS = {
    "default": {},
    # distinct rates and latencies for the two sensors, none the default
    "other": {"kinect.latency_s": 0.2, "kinect.rate_hz": 10.0 / 3.0, "stereo.latency_s": 0.4, "stereo.rate_hz": 5.0},
}


@pytest.mark.parametrize("name", LATENCY_CONFIGS)
def test_a_frame_fired_at_tick_t_reaches_the_master_at_t_plus_the_delay(exact_cameras, name):
    """Each sensor: the estimate the Master reads at tick t is the frame fired at the last firing
    tick f <= t - delay (frames every `every` ticks, held between), valid from tick `delay` on."""
    cfg = C.replace(C.Config(), LATENCY_CONFIGS[name])
    schedule, truth, seen = _stage_run(cfg, 16)
    tick = cfg.sim.tick_s
    assert schedule.kinect_delay == round(cfg.kinect.latency_s / tick)
    assert schedule.stereo_delay == round(cfg.stereo.latency_s / tick)
    assert schedule.kinect_every == round(1 / (cfg.kinect.rate_hz * tick))
    assert schedule.stereo_every == round(1 / (cfg.stereo.rate_hz * tick))
    for sensor, est, ok, every, delay in (
        ("kinect", seen.etoh_m, seen.etoh_ok, schedule.kinect_every, schedule.kinect_delay),
        ("stereo", seen.einh_m, seen.einh_ok, schedule.stereo_every, schedule.stereo_delay),
    ):
        expected = [_fired(t, every, delay) for t in range(len(truth))]
        assert _frame_ticks(truth, est, ok).tolist() == expected, (sensor, every, delay)
    fired = [t % schedule.kinect_every == 0 for t in range(len(truth))]
    assert np.asarray(seen.kinect_fresh).tolist() == fired


def test_the_configs_schedules_differ_in_every_field():
    """The second config exercises rates and delays that are neither the default nor each other's."""
    a, b = (sense.Schedule.from_config(C.replace(C.Config(), o)) for o in LATENCY_CONFIGS.values())
    fields = lambda s: (s.kinect_every, s.stereo_every, s.kinect_delay, s.stereo_delay)  # noqa: E731
    assert fields(b) == (3, 2, 2, 4) and all(x != y for x, y in zip(fields(a), fields(b)))


@pytest.mark.parametrize("schedule", [sense.Schedule(1, 1, 0, 0), sense.Schedule(4, 3, 1, 5)])
def test_the_sense_function_delays_each_sensor_by_its_own_schedule(wc, exact_cameras, schedule):
    """sense.sense itself, on schedules no config gives: no latency at all, and latencies
    shorter and longer than the rates."""
    s = sense.sensing_setup(wc, "ball")
    cfg = wc.config
    p = loop.default_params(cfg)
    cal = stages.calibration(p, jax.random.PRNGKey(1), jax.random.PRNGKey(2))
    q = jnp.asarray(wc.home_q)
    n = 14

    def step(st, t):
        mocap = jnp.asarray(wc.mocap_pos0).at[s.target.mocap].set(jnp.array([STEP_M * (t + 1.0), -0.15, 0.7]))
        d = sense.scene_kinematics(wc, q, mocap)
        st, seen = sense.sense(
            s, schedule, p.kinect, p.stereo, cal.registration, cal.hand_eye, st, d, t, jax.random.PRNGKey(0)
        )
        return st, (d.xpos[s.target.body], seen)

    _, (truth, seen) = jax.jit(lambda st: jax.lax.scan(step, st, jnp.arange(n)))(sense.SenseState.init(schedule))
    truth = np.asarray(truth)
    k = [_fired(t, schedule.kinect_every, schedule.kinect_delay) for t in range(n)]
    e = [_fired(t, schedule.stereo_every, schedule.stereo_delay) for t in range(n)]
    assert _frame_ticks(truth, seen.etoh_m, seen.etoh_ok).tolist() == k
    assert _frame_ticks(truth, seen.einh_m, seen.einh_ok).tolist() == e
    fired = [t % schedule.stereo_every == 0 for t in range(n)]
    assert (np.asarray(seen.stereo_rays) > 0).tolist() == fired


# ------------------------------------------------------------------ the IK weights (Eq. 2)

SCALES = {"planner.w1_m": 0.003, "planner.w2_rad": 0.07, "planner.c_rad": 2.5}  # none the default, all distinct


def _expected_weights():
    w1, w2, c = (1.0 / SCALES[k] ** 2 for k in ("planner.w1_m", "planner.w2_rad", "planner.c_rad"))
    return {"w1": np.full(3, w1), "w2": np.full(3, w2), "c": np.full(6, c)}


def _assert_weights(w, what):
    for name, want in _expected_weights().items():
        np.testing.assert_allclose(np.asarray(getattr(w, name)), want, rtol=1e-6, err_msg=f"{what}: {name}")


def test_the_scales_are_not_the_defaults():
    d = C.Config()
    assert all(SCALES[k] != C.get(d, k) for k in SCALES) and len(set(SCALES.values())) == 3


def _params_by_every_public_way(tmp_path):
    """{how: LoopParams} with SCALES set, each through one public way of setting a traced key."""
    from hvs_jax import tune

    base = C.Config()
    toml = "[planner]\n" + "".join(f"{k.split('.')[1]} = {v}\n" for k, v in SCALES.items())
    (tmp_path / "weights.toml").write_text(toml)
    sets = [f"{k}={v}" for k, v in SCALES.items()]
    traced = {k: jnp.asarray(v, jnp.float32) for k, v in SCALES.items()}
    return {
        "config file": loop.default_params(C.load(tmp_path / "weights.toml")),
        "--set": loop.default_params(C.with_sets(base, sets)),
        "config.replace": loop.default_params(C.replace(base, SCALES)),
        "default_params overrides": loop.default_params(base, traced),
        "replace_values": loop.replace_values(loop.default_params(base), SCALES),
        "replace_values, traced": loop.replace_values(loop.default_params(base), traced),
        "with_mode after": loop.with_mode(loop.default_params(C.replace(base, SCALES)), "kinect_only"),
        "tune.with_values": tune.with_values(base, "hybrid", list(SCALES), list(SCALES.values())),
    }


def test_the_loops_ik_weights_follow_every_public_way_of_setting_their_scales(tmp_path):
    """W1 = 1/w1_m^2, W2 = 1/w2_rad^2, C = 1/c_rad^2 (Eq. 2) in what the loop reads (p.weights),
    whichever way the three scales are set; and ik.default_weights, from a Config or from scales."""
    for how, p in _params_by_every_public_way(tmp_path).items():
        _assert_weights(p.weights, how)
    _assert_weights(loop.ik.default_weights(C.replace(C.Config(), SCALES)), "ik.default_weights(cfg)")
    scales = {k.split(".")[1]: v for k, v in SCALES.items()}
    _assert_weights(loop.ik.default_weights(**scales), "ik.default_weights(**scales)")
    _assert_weights(loop.ik.weights_from_scales(*scales.values()), "ik.weights_from_scales")


def test_a_sweeps_batch_carries_each_settings_weights():
    """A sweep's rows get the weights of their own setting (sweep._batch, vmapped leaves)."""
    other = {"planner.w1_m": 0.02, "planner.w2_rad": 0.5, "planner.c_rad": 40.0}
    spec = sweep.SweepSpec(("bullseye",), ("hybrid",), (0,), (SCALES, other), 4, C.Config())
    sc = loop.Scenario(
        q0=jnp.zeros((2, 6)),
        target_pos_m=jnp.zeros((2, 3, 3)),
        target_quat=jnp.zeros((2, 4)),
        key=jax.random.split(jax.random.PRNGKey(0), 2),
        goal_tick=jnp.zeros(2, jnp.int32),
    )
    builds = {0: SimpleNamespace(scenarios=sc)}
    rows = [(0, 1, "hybrid", 0, 0), (1, 0, "hybrid", 0, 1), (2, 1, "hybrid", 0, 1)]  # (seq, setting, mode, seed, case)
    ps, _ = sweep._batch(spec, spec.base, builds, rows)
    for j, (_, si, *_) in enumerate(rows):
        w = jax.tree.map(lambda x, j=j: x[j], ps).weights  # the loop reads them per rollout, under vmap
        st = spec.settings[si]
        np.testing.assert_allclose(np.asarray(w.w1), np.full(3, 1 / st["planner.w1_m"] ** 2), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(w.w2), np.full(3, 1 / st["planner.w2_rad"] ** 2), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(w.c), np.full(6, 1 / st["planner.c_rad"] ** 2), rtol=1e-6)


def test_the_plan_stage_hands_the_loops_weights_to_the_planner(wc, monkeypatch):
    """stages.plan passes p.weights on to segments.plan_step: the call site, not a copy of it."""
    from hvs_jax.planner import segments

    seen = {}

    def plan_step(*args, **kwargs):
        seen["weights"] = next(a for a in args if isinstance(a, loop.ik.IKWeights))
        return "state", "planned"

    monkeypatch.setattr(segments, "plan_step", plan_step)
    task = loop.Task(wc=wc, sensing=sense.sensing_setup(wc, "ball"), n_ticks=4)
    p = loop.replace_values(loop.default_params(wc.config), SCALES)
    est = stages.Estimate(s_plan_m=jnp.zeros(3), s_now_m=jnp.zeros(3), s_ok=jnp.bool_(True))
    assert stages.plan(task, p, None, est) == ("state", "planned")
    _assert_weights(seen["weights"], "stages.plan")


# ------------------------------------------------------------------ the velocity law's lead (planner.velocity_lead_s)

LEAD_S = (0.0, 0.3)  # the default, and a lead inside the key's range
FILTER_P_M = np.array([0.4, -0.2, 0.7])  # the filter's target at the last tick's start
FILTER_V_M_S = np.array([0.2, -0.1, 0.05])  # and its velocity: each axis its own, one of them negative
LEAD_ATOL_M = 1e-6  # float32 p + v h against float64


def _predict_stage(wc, prediction: str, fusion: str, lead_s: float):
    """stages.predict for one tick, eagerly, with the filter at FILTER_P_M, FILTER_V_M_S and no fresh
    estimate (the Master's estimate is the one last taken in from EinH): (Estimate, the Master's s)."""
    from hvs_jax.sensing import master, predict

    task = loop.Task(
        wc=wc,
        sensing=sense.sensing_setup(wc, "ball", fusion=fusion),
        n_ticks=4,
        planning="velocity",
        prediction=prediction,
    )
    p = loop.replace_values(loop.default_params(wc.config), {"planner.velocity_lead_s": lead_s})
    st = loop.init_state(
        task,
        p,
        loop.Scenario(
            jnp.asarray(wc.home_q), jnp.zeros((4, 3)), jnp.array([1.0, 0, 0, 0]), jax.random.PRNGKey(0), jnp.int32(0)
        ),
    )
    z = jnp.array([0.41, -0.21, 0.69])  # the estimate last taken in: not new, so no update this tick
    pst = dataclasses.replace(
        st.predict,
        p_m=jnp.asarray(FILTER_P_M, jnp.float32),
        v_m_s=jnp.asarray(FILTER_V_M_S, jnp.float32),
        last_z_m=jnp.stack([z, z]),
        source=jnp.int32(master.EINH),
        started=jnp.array(True),
    )
    ms = master.MasterState(mode=jnp.int32(master.EINH), p_einh=jnp.float32(1.0), s_m=z, s_ok=jnp.array(True))
    seen = SimpleNamespace(
        etoh_m=z,
        etoh_ok=jnp.array(False),
        einh_m=z,
        einh_ok=jnp.array(True),
        etoh_sigma_m=jnp.float32(0.01),
        einh_sigma_m=jnp.float32(0.01),
    )
    assert not bool(predict.is_new(pst, z, master.EINH))
    _, est = stages.predict(task, p, pst, stages.PredictInputs(st.plan, ms, seen))
    return est, np.asarray(z)


@pytest.mark.parametrize("lead_s", LEAD_S)
def test_the_velocity_law_gets_the_filters_target_led_by_velocity_lead_s(wc, lead_s):
    """docs/beyond.md, "Keeping up at 20 cm/s": with master.prediction on, the velocity law's estimate
    (Estimate.s_now_m) is the filter's target p + v (tick + lead), predicted over this tick and then
    planner.velocity_lead_s past its start: each axis by its own velocity, forward, not the lead
    alone. Eq. 1's estimate (s_plan_m) does not follow the lead."""
    tick = wc.config.sim.tick_s
    est, _ = _predict_stage(wc, "constant_velocity", "master", lead_s)
    expected = FILTER_P_M + (tick + lead_s) * FILTER_V_M_S
    np.testing.assert_allclose(np.asarray(est.s_now_m), expected, rtol=0, atol=LEAD_ATOL_M)
    unled, _ = _predict_stage(wc, "constant_velocity", "master", 0.0)
    np.testing.assert_array_equal(np.asarray(est.s_plan_m), np.asarray(unled.s_plan_m))


@pytest.mark.parametrize("fusion", ["master", "kalman_all"])
def test_the_lead_has_no_effect_without_prediction(wc, fusion):
    """fidelity.md F-ns-velocity-lead: "No effect without prediction". Off, the law gets the Master's
    estimate (fusion master) or the filter's target now (kalman_all: the filter runs, unpredicted),
    whatever planner.velocity_lead_s."""
    tick = wc.config.sim.tick_s
    for lead_s in LEAD_S:
        est, z = _predict_stage(wc, "off", fusion, lead_s)
        expected = z if fusion == "master" else FILTER_P_M + tick * FILTER_V_M_S
        np.testing.assert_allclose(np.asarray(est.s_now_m), expected, rtol=0, atol=LEAD_ATOL_M)
        np.testing.assert_array_equal(np.asarray(est.s_plan_m), np.asarray(est.s_now_m))


# ------------------------------------------------------------------ the rollouts' random keys


def _key_rows(keys) -> list[tuple]:
    data = keys if keys.dtype == jnp.uint32 else jax.random.key_data(keys)
    return [tuple(r) for r in np.asarray(data).reshape(len(data), -1).tolist()]


@pytest.fixture
def quick_starts(monkeypatch):
    """servo.build without its start-pose IK (every start the home pose): the keys do not depend on it."""
    monkeypatch.setattr(servo, "_ik_starts", lambda wc, tips, axes, q_seed: np.tile(wc.home_q, (len(tips), 1)))
    return servo.build.__wrapped__  # uncached: these builds must not be handed to other tests


KEY_CASES = [(name, {}) for name in servo.EXPERIMENTS] + [("ball", {"experiment.ball_order": "random"})]


@pytest.mark.parametrize(
    "name, overrides", KEY_CASES, ids=[f"{n}-{'-'.join(o.values()) or 'default'}" for n, o in KEY_CASES]
)
@pytest.mark.parametrize("repeats", [1, 3])
def test_every_rollout_of_an_experiment_has_its_own_key_and_seeds_share_none(quick_starts, name, overrides, repeats):
    """servo.build(name, cfg, repeats, seed): n scenarios, n distinct keys; another seed's n keys
    are n others. (One key for all would give every rollout the same registration, hand-eye and
    noise draws.)"""
    cfg = C.replace(C.Config(), overrides)
    keys = {}
    for seed in (0, 1):
        exp = quick_starts(name, cfg, repeats=repeats, seed=seed)
        n = len(exp.labels)
        assert all(x.shape[0] == n for x in jax.tree.leaves(exp.scenarios)), "one scenario per label"
        keys[seed] = _key_rows(exp.scenarios.key)
        assert len(set(keys[seed])) == n, f"seed {seed}: {n - len(set(keys[seed]))} repeated keys"
    assert not set(keys[0]) & set(keys[1]), "two seeds share keys"
    if not overrides:  # ball_order = random draws each repeat's start: its labels differ
        assert n == repeats * len(set(exp.labels)), "each protocol case run `repeats` times"


def test_a_sweeps_rows_get_their_seeds_and_cases_keys():
    """sweep._batch: a row's key is its (seed, case)'s, whatever its setting (common random numbers
    across settings), and distinct (seed, case) pairs get distinct keys."""
    spec = sweep.SweepSpec(
        ("bullseye",), ("hybrid",), (0, 5), ({"goal.alpha": 0.6}, {"goal.alpha": 0.9}), 8, C.Config()
    )

    def scenarios(seed):
        keys = jax.random.split(jax.random.PRNGKey(seed), 2)
        z = lambda *s: jnp.zeros((2, *s))  # noqa: E731
        return loop.Scenario(z(6), z(3, 3), z(4), keys, jnp.zeros(2, jnp.int32))

    builds = {s: SimpleNamespace(scenarios=scenarios(s)) for s in spec.seeds}
    pairs = itertools.product(range(2), spec.seeds, range(2))  # (setting, seed, case)
    rows = [(i, si, "hybrid", seed, c) for i, (si, seed, c) in enumerate(pairs)]
    _, sc = sweep._batch(spec, spec.base, builds, rows)
    got = _key_rows(sc.key)
    want = {(seed, c): _key_rows(builds[seed].scenarios.key)[c] for seed in spec.seeds for c in range(2)}
    assert got == [want[(seed, c)] for _, _, _, seed, c in rows]
    assert len(set(want.values())) == 4


class _BeforeTheScan(Exception):
    """Raised where loop.rollout starts its scan: what it drew from the scenario's key is recorded."""


def test_a_rollout_draws_registration_hand_eye_and_each_ticks_noise_from_streams_of_their_own(wc, monkeypatch):
    """loop.rollout splits the scenario's key: the registration's, the hand-eye's and the ticks'
    keys are three, each tick's key its own, and two scenarios' keys share none of them. (Run up
    to the scan, eagerly: stages.calibration and loop.tick_inputs recorded, nothing compiled.)"""
    drawn = {}
    real_cal, real_ticks = stages.calibration, loop.tick_inputs

    def calibration(p, k_reg, k_he):
        drawn["registration"], drawn["hand_eye"] = _key_rows(k_reg[None])[0], _key_rows(k_he[None])[0]
        # the keys the calibration's own draws split off (split(k, n)[i] does not depend on n)
        drawn["children"] = _key_rows(jax.random.split(k_reg, 8)) + _key_rows(jax.random.split(k_he, 8))
        return real_cal(p, k_reg, k_he)

    def tick_inputs(task, sc, key):
        xs = real_ticks(task, sc, key)
        drawn["ticks"] = _key_rows(xs.key)
        return xs

    def stop(*a, **k):
        raise _BeforeTheScan

    monkeypatch.setattr(stages, "calibration", calibration)
    monkeypatch.setattr(loop, "tick_inputs", tick_inputs)
    monkeypatch.setattr(loop.batching, "batched_like", stop)
    task = loop.Task(wc=wc, sensing=sense.sensing_setup(wc, "ball"), n_ticks=6)
    p = loop.default_params(wc.config)
    streams = []
    for key in jax.random.split(jax.random.PRNGKey(4), 2):
        sc = loop.Scenario(jnp.asarray(wc.home_q), jnp.zeros((6, 3)), jnp.array([1.0, 0, 0, 0]), key, jnp.int32(0))
        with pytest.raises(_BeforeTheScan):
            loop.rollout(task, p, sc)
        streams.append([drawn["registration"], drawn["hand_eye"], *drawn["ticks"]])
        assert len(drawn["ticks"]) == task.n_ticks
        assert len(set(streams[-1])) == 2 + task.n_ticks, "two draws share a key"
        assert not set(drawn["ticks"]) & set(drawn["children"]), "a tick's noise is a calibration draw's key"
    assert not set(streams[0]) & set(streams[1]), "two scenarios share a key"


def test_the_registration_and_the_hand_eye_each_follow_their_own_key(wc):
    """stages.calibration: the registration changes with its key alone, the hand-eye with its own."""
    p = loop.default_params(wc.config)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(6), 3)
    a, b, c = stages.calibration(p, k1, k2), stages.calibration(p, k1, k3), stages.calibration(p, k3, k2)
    same = lambda x, y: all(np.array_equal(u, v) for u, v in zip(jax.tree.leaves(x), jax.tree.leaves(y)))  # noqa: E731
    assert same(a.registration, b.registration) and not same(a.hand_eye, b.hand_eye)
    assert same(a.hand_eye, c.hand_eye) and not same(a.registration, c.registration)


# ------------------------------------------------------------------ the gripper's release (Sec. 3.5)


def _measure_release(task, p, sc, *, final_running, at_rest=True, offset_m=0.0):
    """stages.measure (the loop's call site) on one tick after the hand's arrival, the plan at its
    start resting (or not) at the end of a segment, Eq. 1's last (final_running) or not, the
    Master's estimate `offset_m` from asking no more motion. Returns (released, release_s)."""
    from hvs_jax.planner import segments

    st = loop.init_state(task, p, sc)
    plan = st.plan.replace(final_running=jnp.bool_(final_running))
    assert bool(plan.at_rest())  # init: a zero-length segment that has ended
    if not at_rest:
        plan = plan.replace(seg_t_s=jnp.asarray(-0.1))  # the next segment starts 0.1 s from now
    aim = plan.y_goal_m + task.standoff_m * plan.a_goal  # the estimate the resting segment aimed at
    master = dataclasses.replace(st.master, s_m=aim + jnp.array([offset_m, 0.0, 0.0]), s_ok=jnp.bool_(True))
    i = int(sc.goal_tick) + 1
    x = jax.tree.map(lambda a: a[i], loop.tick_inputs(task, sc, jax.random.PRNGKey(0)))
    world = loop._world(task, sc.q0, x)
    d = world.pose
    sensed = sense.Sensed(
        etoh_m=aim, etoh_ok=jnp.bool_(True), einh_m=aim, einh_ok=jnp.bool_(True),
        etoh_sigma_m=jnp.asarray(0.01), einh_sigma_m=jnp.asarray(0.01),
        etoh_margin_m=jnp.ones(2), einh_margin_m=jnp.asarray(1.0),
        kinects=_seen(d, task.sensing, 4), kinect_fresh=jnp.bool_(False), stereo_rays=jnp.int32(0),
    )  # fmt: skip
    f = jnp.bool_(False)
    planned = segments.Planned(jnp.asarray(0.0), f, f, jnp.bool_(True), f, f)
    inputs = stages.MeasureInputs(world, x, plan, st.rate, master, jnp.bool_(True), sensed, planned)
    new, _ = stages.measure(task, p, st.metrics, inputs)
    return bool(new.released), float(new.release_s)


def test_the_gripper_releases_only_at_rest_after_eq1s_last_segment(quick_starts):
    """The hand's Task at stages.measure: the release needs the arm at rest after the final
    (alpha = 1) segment and the estimate still there; at rest after any other segment, moving,
    or with the estimate moved on, no release."""
    exp = quick_starts("hand", C.Config(), repeats=1, seed=0)
    task, p = exp.task, loop.default_params(exp.task.wc.config)
    assert task.criterion == "deliver"
    sc = jax.tree.map(lambda a: a[1], exp.scenarios)
    near = float(p.values.goal.near_m)
    release, release_s = _measure_release(task, p, sc, final_running=True)
    assert release and release_s == pytest.approx((int(sc.goal_tick) + 1) * task.wc.config.sim.tick_s)
    assert _measure_release(task, p, sc, final_running=True, offset_m=0.5 * near)[0]
    assert not _measure_release(task, p, sc, final_running=False)[0], "a release at a rest that is not the final one"
    assert not _measure_release(task, p, sc, final_running=True, at_rest=False)[0], "a release while moving"
    assert not _measure_release(task, p, sc, final_running=True, offset_m=2.0 * near)[0], "the hand has moved on"


# ------------------------------------------------------------------ the sweep store's resume

# Two static groups (kinect.latency_s) x 2 settings x 2 seeds x 12 bulls-eye cases: 96 rollouts in
# 6 chunks of 16, three per group (a partial chunk would be one more shape: none here).
RESUME_SWEEP = """
[sweep]
experiments = ["bullseye"]
modes = ["hybrid"]
seeds = [0, 1]
chunk = 16
config = "base.toml"
[grid]
"goal.alpha" = [0.6, 0.9]
"kinect.latency_s" = [0.2, 0.3]
"""
RESUME_BASE = '[experiment]\nhorizon_s = 6.0\n[planner]\nexecution = "kinematic"\nplanning = "parallel"\n'  # conftest's


class Interrupted(Exception):
    """The sweep stopped mid-run (as Ctrl-C or a crash would), before a chunk was written."""


@pytest.fixture(scope="module")
def resume_spec(tmp_path_factory):
    d = tmp_path_factory.mktemp("resume")
    (d / "base.toml").write_text(RESUME_BASE)
    (d / "s.toml").write_text(RESUME_SWEEP)
    return sweep.load_spec(d / "s.toml")


@pytest.fixture
def store_log(monkeypatch):
    """The fake batch (tests/_fake_batch.py: metrics from the rows, no compile) and a log of every
    chunk committed to a store, by id; `log.stop_at = k` interrupts the k-th computed chunk."""
    log = SimpleNamespace(committed=[], computed=0, stop_at=None)
    real_write = sweep.write_chunk

    def run_batch(task, ps, scs, pad_to=None):
        if log.computed == log.stop_at:
            log.stop_at = None
            raise Interrupted
        log.computed += 1
        return fake_run_batch(task, ps, scs, pad_to)

    def write_chunk(con, cid, records):
        real_write(con, cid, records)
        log.committed.append(cid)

    monkeypatch.setattr(loop, "run_batch", run_batch)
    monkeypatch.setattr(sweep, "write_chunk", write_chunk)
    return log


@pytest.fixture(scope="module")
def resume_reference(resume_spec, tmp_path_factory):
    """The sweep run whole, once: (its job ids, its results.csv)."""
    out = tmp_path_factory.mktemp("resume_reference") / "out"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(loop, "run_batch", fake_run_batch)
        sweep.run(resume_spec, out)
        ids = [j[0] for j in sweep.jobs(resume_spec)]
    return ids, (out / "results.csv").read_bytes()


def _check_once(out, log, reference):
    ids, csv_bytes = reference
    assert len(ids) == 6 and len(set(ids)) == 6
    assert sorted(log.committed) == sorted(ids), "a chunk skipped or written twice"
    chunks, rows = stored_in(out)
    assert sorted(chunks) == sorted(ids) and len(rows) == 96 == len(set(rows))
    assert (out / "results.csv").read_bytes() == csv_bytes


@pytest.mark.parametrize("k", range(6))
def test_a_sweep_interrupted_at_any_chunk_stores_each_chunk_once_after_resume(
    resume_spec, resume_reference, store_log, tmp_path, k
):
    """Interrupted while computing chunk k (k chunks committed), then rerun: the store ends with
    each of the 6 chunks committed exactly once, and the same results as a run never interrupted."""
    out = tmp_path / "out"
    store_log.stop_at = k
    with pytest.raises(Interrupted):
        sweep.run(resume_spec, out)
    assert len(stored_in(out)[0]) == k == len(store_log.committed)
    summary = sweep.run(resume_spec, out)
    assert summary["complete"] and summary["rollouts"] == {"done": 96, "total": 96}
    _check_once(out, store_log, resume_reference)


def test_a_sweep_run_in_pieces_and_interrupted_twice_stores_each_chunk_once(
    resume_spec, resume_reference, store_log, tmp_path
):
    """max_chunks pieces (1, then 2), an interruption, a resume interrupted again, a last resume."""
    out = tmp_path / "out"
    assert sweep.run(resume_spec, out, max_chunks=1)["rollouts"] == {"done": 16, "total": 96}
    assert sweep.run(resume_spec, out, max_chunks=2)["rollouts"] == {"done": 48, "total": 96}
    store_log.stop_at = store_log.computed + 1  # the second chunk of this run
    with pytest.raises(Interrupted):
        sweep.run(resume_spec, out)
    assert len(store_log.committed) == 4
    store_log.stop_at = store_log.computed  # this run's first chunk
    with pytest.raises(Interrupted):
        sweep.run(resume_spec, out)
    assert sweep.run(resume_spec, out)["complete"]
    _check_once(out, store_log, resume_reference)
    assert sweep.run(resume_spec, out)["complete"] and len(store_log.committed) == 6  # a rerun computes nothing
