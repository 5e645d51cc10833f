"""The velocity law for the final approach (hvs_jax.planner.rate, planner.planning = "velocity"; beyond the
paper, Conclusions 3): its pieces against numpy, its stability bound K dt < 1 on the arm's kinematics, the
control grid, and the loop with it on a ball under physics.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hvs_jax import loop, physics, timegrid
from hvs_jax.planner import ik, rate, trajectory
from hvs_jax.sensing import master, sense

DAMPING_M = 0.05  # the default planner.velocity_damping_m
DLS_RTOL = 1e-4  # float32 Cholesky against float64 numpy
SIGN_FLOOR_M = 5e-7  # an error smaller than this has no sign worth counting (float32 tip ~1e-7 m)
CONVERGED_M = 1e-6  # the law has closed the error (to float32 kinematics)
LAW_STEPS = 400  # 3.2 s at 125 Hz: > 100 time constants at K dt = 0.5


@pytest.fixture(scope="module")
def arm(wc):
    cfg = wc.config
    q0 = jnp.asarray(cfg.arm.home_q_rad, jnp.float32)
    y0, a0 = ik.tip_and_axis(wc, q0)
    return dict(
        q0=q0,
        y0=y0,
        a0=a0,
        v_max=jnp.asarray(cfg.arm.max_velocity_rad_s, jnp.float32),
        a_max=jnp.asarray(cfg.arm.max_acceleration_rad_s2, jnp.float32),
        dt=cfg.sim.control_dt_s,
    )


def test_dls_step_is_the_damped_pseudo_inverse(wc, arm):
    rng = np.random.default_rng(0)
    for _ in range(4):
        q = arm["q0"] + jnp.asarray(rng.normal(0, 0.3, 6), jnp.float32)
        e = rng.normal(0, 0.01, 6)
        _, _, jac = rate.tip_error(wc, q, arm["y0"], arm["a0"])
        J = np.asarray(jac, np.float64)
        expect = J.T @ np.linalg.solve(J @ J.T + DAMPING_M**2 * np.eye(6), e)
        got = np.asarray(rate.dls_step(jac, jnp.asarray(e, jnp.float32), DAMPING_M))
        np.testing.assert_allclose(got, expect, rtol=DLS_RTOL, atol=1e-7)


def test_tip_error_is_aim_minus_tip_and_the_axis_cross(wc, arm):
    q = arm["q0"] + 0.1
    y, a = ik.tip_and_axis(wc, q)
    a_star = jnp.array([0.0, 1.0, 0.0])
    e, y_e, _ = rate.tip_error(wc, q, arm["y0"], a_star)
    np.testing.assert_allclose(np.asarray(e[:3]), np.asarray(arm["y0"] - y), atol=1e-6)
    np.testing.assert_allclose(np.asarray(e[3:]), np.cross(np.asarray(a), [0.0, 1.0, 0.0]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(y_e), np.asarray(y), atol=1e-7)


def test_limits_hold_and_the_direction_is_kept(arm):
    rng = np.random.default_rng(1)
    v, a, dt = np.asarray(arm["v_max"]), np.asarray(arm["a_max"]), arm["dt"]
    for trial in range(50):
        dq = rng.normal(0, 10.0 ** rng.uniform(-5, 0), 6).astype(np.float32)
        qd_prev = rng.normal(0, 0.5, 6).astype(np.float32) * (trial % 2)
        K = 10.0 ** rng.uniform(0, 2.5)
        qd = np.asarray(rate.limit_velocity(jnp.asarray(qd_prev), jnp.asarray(dq), K, arm["v_max"], arm["a_max"], dt))
        assert np.isfinite(qd).all()
        assert (np.abs(qd - qd_prev) <= a * dt * (1 + 1e-5) + 1e-7).all()  # acceleration
        assert (np.abs(qd) <= np.maximum(v, np.abs(qd_prev)) * (1 + 1e-5)).all()  # velocity (or slowing)
        if trial % 2 == 0 and np.abs(qd).max() > 0:  # from rest: along dq, never beyond K dq
            cos = qd @ dq / (np.linalg.norm(qd) * np.linalg.norm(dq))
            assert cos > 1 - 1e-5
            assert np.linalg.norm(qd) <= K * np.linalg.norm(dq) * (1 + 1e-5)
    zero = rate.limit_velocity(jnp.zeros(6), jnp.zeros(6), 4.0, arm["v_max"], arm["a_max"], dt)
    assert np.asarray(zero).tolist() == [0.0] * 6


def _closed_loop(wc, arm, k_dt: float, offset_m: float):
    """The law on the arm's kinematics at 125 Hz towards a static aim offset_m along x from the home tip:
    the x error of the commanded tip after each update (LAW_STEPS,)."""
    aim = arm["y0"] + jnp.array([offset_m, 0.0, 0.0])
    K = k_dt / arm["dt"]

    def f(c, _):
        q, qd = rate.control_step(wc, *c, aim, arm["a0"], True, K, DAMPING_M, arm["v_max"], arm["a_max"], arm["dt"])
        return (q, qd), ik.tip_and_axis(wc, q)[0] - aim

    _, e = jax.lax.scan(f, (arm["q0"], jnp.zeros(6)), None, length=LAW_STEPS)
    return np.asarray(e[:, 0])


def _sign_changes(e) -> int:
    big = e[np.abs(e) > SIGN_FLOOR_M]
    return int(np.sum(np.diff(np.sign(big)) != 0))


@pytest.mark.parametrize("offset_m", [1e-3, 0.02])
def test_the_law_is_monotone_below_its_bound_and_oscillates_above(wc, arm, offset_m):
    """docs/beyond.md: the reference of a control period is computed at its start from the commanded
    joints, so the loop's delay is one period dt; linear and unsaturated, e_{c+1} = (1 - K dt) e_c:
    monotone for K dt < 1, an overshoot that alternates in sign for K dt > 1. The braking cap keeps
    each step short of 2 e, so beyond K dt = 2 it still oscillates rather than diverging. Far from
    the aim the cap and the acceleration limit shape the approach; the bound governs its end."""
    below, above, far_above = (_closed_loop(wc, arm, k, offset_m) for k in (0.5, 1.5, 2.5))
    assert _sign_changes(below) == 0
    assert np.abs(below[-50:]).max() < CONVERGED_M
    assert _sign_changes(above) >= 2
    assert np.abs(above[-50:]).max() < CONVERGED_M
    assert _sign_changes(far_above) >= 2


def test_control_instants_cover_the_rollout_once(wc):
    sim = wc.config.sim
    quantum, _, ctrl, span = timegrid.grid(sim)
    seen = []
    for tick in range(12):
        first, count, n_max = (int(x) if not isinstance(x, int) else x for x in rate.control_instants(sim, tick))
        assert 1 <= count <= n_max
        times = [(first + k) * ctrl for k in range(count)]
        assert all(tick * span <= t < (tick + 1) * span for t in times)
        seen += [first + k for k in range(count)]
    assert seen == list(range(len(seen)))  # every 125 Hz instant once, in order
    assert n_max == -(-round(sim.tick_s / sim.control_dt_s * 1e6) // 10**6)


def test_a_segment_through_execute_held_is_execute_tick(wc):
    """The held path (velocity mode) runs a segment's reference as the segment path does."""
    v, a = trajectory.limits_from_config(wc.config)
    q0 = jnp.asarray(wc.home_q, jnp.float32)
    seg = trajectory.plan_segment(q0, q0 + jnp.array([0.3, -0.2, 0.2, 0.1, 0.1, 0.1]), v, a)

    def both(tick, seg_t0):
        q_ref, _, c0 = rate.segment_reference(seg, seg_t0, wc.config.sim, tick)
        held = physics.execute_held(wc, q_ref, c0, q0, jnp.zeros(6), tick)
        return held, physics.execute_tick(wc, seg, seg_t0, q0, jnp.zeros(6), tick)

    f = jax.jit(both)
    for tick, t0 in [(0, 0.0), (1, 0.1), (3, 0.05)]:
        (qh, vh), (qs, vs) = f(tick, t0)
        np.testing.assert_allclose(np.asarray(qh), np.asarray(qs), atol=2e-6)
        np.testing.assert_allclose(np.asarray(vh), np.asarray(vs), atol=2e-4)


N_TICKS = 80
BALL_OFFSET_M = np.array([0.3, -0.1, -0.1], np.float32)  # as tests/test_loop.py: ~33 cm from the home tip


@pytest.fixture(scope="module")
def velocity_run(wc):
    """planning = velocity under physics on a noisy static ball, two seeds, traced; run twice."""
    sensing = sense.sensing_setup(wc, "ball")
    task = loop.Task(wc=wc, sensing=sensing, n_ticks=N_TICKS, execution="physics", planning="velocity")
    home_tip = np.asarray(ik.tip_and_axis(wc, jnp.asarray(wc.home_q, jnp.float32))[0])
    ball = jnp.asarray(home_tip + BALL_OFFSET_M)

    def sc(seed):
        return loop.Scenario(
            q0=jnp.asarray(wc.home_q, jnp.float32),
            target_pos_m=jnp.broadcast_to(ball, (N_TICKS, 3)),
            target_quat=jnp.array([1.0, 0.0, 0.0, 0.0], jnp.float32),
            key=jax.random.PRNGKey(seed),
            goal_tick=jnp.asarray(0, jnp.int32),
        )

    p = loop.default_params(wc.config)
    params = jax.tree.map(lambda x: jnp.stack([x, x]), p)
    scs = jax.tree.map(lambda *x: jnp.stack(x), sc(3), sc(4))
    f = jax.jit(jax.vmap(lambda p, s: loop.rollout(task, p, s, trace=True)))
    first = jax.tree.map(np.asarray, f(params, scs))
    again = jax.tree.map(np.asarray, f(params, scs))
    return dict(task=task, p=p, first=first, again=again, f=f, home_tip=home_tip)


@pytest.mark.e2e
def test_velocity_mode_takes_over_on_einh_and_touches(wc, velocity_run):
    m, tr = velocity_run["first"]
    for k in range(2):
        law = tr.velocity_law[k]
        assert law.any()
        start = int(np.argmax(law))
        assert tr.mode[k, start] == master.EINH  # engaged on EinH (velocity_switch_m = 0)
        assert not law[:start].any()
        assert tr.boundary[k, :start].any()  # the position cycle brought the arm there
        assert not tr.boundary[k][law].any()  # no segment starts while the law drives the arm
        assert bool(m.success[k])
        assert np.isfinite(tr.tip_m[k]).all() and np.isfinite(tr.qpos[k]).all()
        # The law keeps to the UR10's joint speeds (the servos add a little overshoot).
        speed = np.abs(np.diff(tr.qpos[k], axis=0)) / wc.config.sim.tick_s
        assert (speed[law[1:]] <= 1.05 * np.asarray(wc.config.arm.max_velocity_rad_s)).all()


@pytest.mark.e2e
def test_velocity_mode_is_deterministic(velocity_run):
    for a, b in zip(jax.tree.leaves(velocity_run["first"]), jax.tree.leaves(velocity_run["again"])):
        np.testing.assert_array_equal(a, b)


GRAD_RTOL = 0.02  # jax.grad of the law against central differences (float32; hvs tune's check uses 1-4 %)


def test_the_law_is_differentiable_in_its_gain_and_damping(wc, arm):
    """hvs tune's pathwise estimator differentiates through the law (sweeps/tune_velocity.toml): the
    commanded tip's distance to the aim after 0.4 s from 2 cm away, against central differences in
    K and lambda (the acceleration limit and the braking cap are active on this approach)."""
    aim = arm["y0"] + jnp.array([0.02, 0.0, 0.0])

    def distance(gain, damping):
        def f(c, _):
            q, qd = rate.control_step(
                wc, *c, aim, arm["a0"], True, gain, damping, arm["v_max"], arm["a_max"], arm["dt"]
            )
            return (q, qd), None

        (q, _), _ = jax.lax.scan(f, (arm["q0"], jnp.zeros(6)), None, length=50)
        return jnp.linalg.norm(ik.tip_and_axis(wc, q)[0] - aim)

    vg = jax.jit(jax.value_and_grad(distance, argnums=(0, 1)))  # one compile for both
    g = vg(4.0, 0.05)[1]
    d = lambda gain, damping: vg(gain, damping)[0]  # noqa: E731
    for got, (x, h) in zip(g, [((4.0, 0.05), (0.05, 0.0)), ((4.0, 0.05), (0.0, 0.002))]):
        fd = (d(x[0] + h[0], x[1] + h[1]) - d(x[0] - h[0], x[1] - h[1])) / (2 * max(h))
        assert np.isfinite(float(got)) and abs(float(fd)) > 1e-5
        np.testing.assert_allclose(float(got), float(fd), rtol=GRAD_RTOL)


def test_the_stillness_clock_counts_still_ticks_and_restarts_on_a_move():
    # dwell_step: +1 while engaged and the commanded tip stays within near_m (1 cm here) of the
    # anchor; a move past it (or disengaging) restarts the clock at 0 from the new tip.
    anchor, near = jnp.array([0.4, 0.1, 0.6]), 0.01
    n, a = rate.dwell_step(jnp.int32(3), anchor, anchor + jnp.array([0.005, 0.0, 0.0]), True, near)
    assert int(n) == 4
    np.testing.assert_array_equal(a, anchor)
    moved = anchor + jnp.array([0.02, 0.0, 0.0])
    n, a = rate.dwell_step(jnp.int32(3), anchor, moved, True, near)
    assert int(n) == 0
    np.testing.assert_array_equal(a, moved)
    n, _ = rate.dwell_step(jnp.int32(3), anchor, anchor, False, near)
    assert int(n) == 0


def test_the_tracking_clock_follows_a_moving_aim_where_the_stillness_clock_restarts():
    # planner.velocity_converged: "still" carries the anchor (a point the tip rests at); "tracking"
    # passes the law's aim as the anchor each tick (stages._velocity_law). A tip trailing an aim that
    # moves 1 cm a tick by 0.5 cm counts up in tracking and restarts every third tick when still.
    near, lag = 0.02, jnp.array([-0.005, 0.0, 0.0])
    aims = [jnp.array([0.4 + 0.01 * k, 0.1, 0.6]) for k in range(8)]
    n_track = n_still = jnp.int32(0)
    anchor = aims[0] + lag
    track, still = [], []
    for aim in aims:
        n_track, _ = rate.dwell_step(n_track, aim, aim + lag, True, near)
        n_still, anchor = rate.dwell_step(n_still, anchor, aim + lag, True, near)
        track.append(int(n_track))
        still.append(int(n_still))
    assert track == [1, 2, 3, 4, 5, 6, 7, 8]
    assert max(still) <= 3 and still.count(0) >= 2  # the tip leaves each anchor after 2 cm of motion
    n_far, _ = rate.dwell_step(jnp.int32(5), aims[0], aims[0] + 3 * lag * 2, True, near)  # 3 cm behind
    assert int(n_far) == 0


def test_the_law_has_settled_after_exactly_settle_ticks_still_ticks():
    st = rate.RateState.init(jnp.zeros(6), jnp.array([0.0, 1.0, 0.0]))
    at = lambda n, engaged=True: bool(st.replace(engaged=jnp.array(engaged), dwell_ticks=jnp.int32(n)).settled(5))  # noqa: E731
    assert (at(4), at(5), at(6), at(5, engaged=False)) == (False, True, True, False)


# ---- the law with a delayed estimate in the loop (docs/beyond.md, "Stability")

DELAY_S = (0.104, 0.304)  # the stereo's 0.1 s and the Kinects' 0.3 s latency, in whole 125 Hz periods
HOLD_STEPS = (12, 25)  # estimates at ~10 Hz (EinH) and 5 Hz (EtoH), held between frames
DELAYED_STEPS = 700  # 5.6 s at 125 Hz
SHIFT_ATOL_M = 1e-6  # the delayed and undelayed programs fuse differently: float32 tip rounding, ~1e-7 m
RAMP_M_S = 0.005  # m/s: slow enough that no limit acts (a frame moves the aim by v T <= 1 mm: K v T < a dt)
RAMP_RTOL = 0.03  # the mean lag against v (L + 1/K + (T - dt) / 2); the kinematics are nearly linear over 2 cm


def _delayed_loop(wc, arm, k_dt, delay, hold, target, world_frame=True, steps=DELAYED_STEPS):
    """The law at 125 Hz on the arm's kinematics, its aim an estimate of target(c) (3,) captured every
    `hold` periods and delivered `delay` periods later through the sense stage's delay line
    (`sense.push`), held between frames. world_frame: the estimate is the target's world position at
    capture (the model: the EinH pose from the joints at capture, Sec. 2.1; the Kinects are fixed);
    else the target relative to the tip at capture, added to the tip now (the delay then enters the
    loop). Returns the x error target(c) - y(q_c) of the commanded tip before each update (steps,)."""
    K = k_dt / arm["dt"]
    y0 = arm["y0"]
    first = jnp.where(world_frame, y0, jnp.zeros(3))  # what the line holds before the first frame arrives
    buf0 = jnp.broadcast_to(first, (delay + 1, 3))

    def f(c, i):
        q, qd, buf = c
        y = ik.tip_and_axis(wc, q)[0]
        x = target(i)
        capture = jnp.where(world_frame, x, x - y)
        entry = jnp.where(i % hold == 0, capture, buf[-1])  # a frame, or the last one held
        est, buf = sense.push(buf, entry)
        aim = jnp.where(world_frame, est, y + est)
        q, qd = rate.control_step(wc, q, qd, aim, arm["a0"], True, K, DAMPING_M, arm["v_max"], arm["a_max"], arm["dt"])
        return (q, qd, buf), (x - y)[0]

    _, e = jax.lax.scan(f, (arm["q0"], jnp.zeros(6), buf0), jnp.arange(steps))
    return np.asarray(e)


def _in_loop_bound(delay: int) -> float:
    """The largest k = K dt for which e_{c+1} = e_c - k e_{c-D} decays: its roots cross the unit circle
    at z = exp(i w), w = pi / (2 D + 1), where |z - 1| = k, so k* = 2 sin(pi / (2 (2 D + 1)))."""
    return 2.0 * np.sin(np.pi / (2 * (2 * delay + 1)))


@pytest.mark.parametrize("delay_s, hold", list(zip(DELAY_S, HOLD_STEPS)))
def test_a_delayed_estimate_keeps_the_bound_of_the_undelayed_law(wc, arm, delay_s, hold):
    """docs/beyond.md, "Stability": the estimate is a world-frame position, so its age (0.1 s EinH,
    0.3 s EtoH) and its frame rate lie outside the law's loop. On a target 2 cm away, the response
    once the first frame arrives is the undelayed law's, shifted by the delay (to float32 rounding of
    the two programs): monotone
    at K dt = 0.5, a decaying alternation at 1.5, bounded at 2.5, as
    test_the_law_is_monotone_below_its_bound_and_oscillates_above shows without the delay."""
    delay = round(delay_s / arm["dt"])
    step = lambda i: arm["y0"] + jnp.array([0.02, 0.0, 0.0])  # noqa: E731
    for k_dt in (0.5, 1.5, 2.5):
        now = _delayed_loop(wc, arm, k_dt, 0, 1, step, steps=DELAYED_STEPS - delay)
        late = _delayed_loop(wc, arm, k_dt, delay, hold, step)
        assert np.all(np.abs(np.diff(late[: delay + 1])) == 0.0)  # at rest until the frame arrives
        np.testing.assert_allclose(late[delay:], now, rtol=0, atol=SHIFT_ATOL_M)
    below, above = (_delayed_loop(wc, arm, k, delay, hold, step)[delay:] for k in (0.5, 1.5))
    assert _sign_changes(below) == 0 and np.abs(below[-50:]).max() < CONVERGED_M
    assert _sign_changes(above) >= 2 and np.abs(above[-50:]).max() < CONVERGED_M


@pytest.mark.parametrize("delay_s, hold", list(zip(DELAY_S, HOLD_STEPS)))
def test_a_delayed_estimate_of_a_moving_target_costs_a_lag_not_stability(wc, arm, delay_s, hold):
    """A target moving at v: the linear law y_{c+1} = y_c + K dt (s_c - y_c) on s_c = x(t_c - L - tau_c),
    tau_c the hold's sawtooth (mean (T - dt) / 2), settles at a mean lag v (L + 1/K + (T - dt) / 2),
    its error periodic with the frames and never growing (planner.velocity_lead_s leads by such a lag)."""
    delay, dt, k_dt = round(delay_s / arm["dt"]), arm["dt"], 0.1
    ramp = lambda i: arm["y0"] + jnp.array([RAMP_M_S * i * dt, 0.0, 0.0])  # noqa: E731
    e = _delayed_loop(wc, arm, k_dt, delay, hold, ramp)
    lag = RAMP_M_S * (delay * dt + dt / k_dt + (hold - 1) * dt / 2)
    tail = e[-4 * hold :]  # four whole frame periods, long after the transient (~1 / K = 0.08 s)
    np.testing.assert_allclose(tail.mean(), lag, rtol=RAMP_RTOL)
    assert np.ptp(e[-4 * hold :]) <= np.ptp(e[-8 * hold : -4 * hold]) * (1 + 1e-3)  # periodic, not growing


def test_a_delay_inside_the_loop_would_cut_the_bound():
    """The counterfactual the world-frame estimate avoids: were the estimate relative to the tip at
    capture and added to the tip now, the loop would be e_{c+1} = e_c - k e_{c-D}, stable only for
    k < 2 sin(pi / (2 (2 D + 1))): K < 14.5 1/s for the stereo's 0.104 s (D = 13), 5.1 1/s for the
    Kinects' 0.304 s (D = 38), far below the 125 1/s of the world-frame law (and below
    configs/moving_fast.toml's K = 16). The scalar loop decays at 0.9 k* and grows at 1.1 k*."""
    for delay in (13, 38):
        k_star = _in_loop_bound(delay)
        for factor, grows in ((0.9, False), (1.1, True)):
            e = np.zeros(delay + 1 + 4000)
            e[: delay + 1] = 1.0
            for c in range(delay, len(e) - 1):
                e[c + 1] = e[c] - factor * k_star * e[c - delay]
            assert (np.abs(e[-200:]).max() > 1.0) == grows
    assert abs(_in_loop_bound(13) / 0.008 - 14.5) < 0.05 and abs(_in_loop_bound(38) / 0.008 - 5.1) < 0.05


def test_the_delay_inside_the_loop_oscillates_on_the_arm_where_the_world_frame_law_converges(wc, arm):
    """On the arm's kinematics at K = 12.5 1/s (K dt = 0.1) and the Kinects' 0.304 s: the world-frame
    estimate converges without a sign change; the relative one, beyond its bound of 5.1 1/s, keeps
    oscillating (held to a limit cycle by the joint limits), and decays at K dt = 0.03, below it."""
    delay = round(DELAY_S[1] / arm["dt"])
    step = lambda i: arm["y0"] + jnp.array([0.02, 0.0, 0.0])  # noqa: E731
    world = _delayed_loop(wc, arm, 0.1, delay, 1, step)[delay:]
    relative = _delayed_loop(wc, arm, 0.1, delay, 1, step, world_frame=False)[delay:]
    assert _sign_changes(world) == 0 and np.abs(world[-50:]).max() < CONVERGED_M
    assert _sign_changes(relative) >= 4 and np.abs(relative[-200:]).max() > 1e-3
    slow = _delayed_loop(wc, arm, 0.03, delay, 1, step, world_frame=False)[delay:]  # K dt below its 0.041
    assert np.abs(slow[-100:]).max() < 0.1 * np.abs(slow).max()  # decays


# ---- the law with the sensors' delays in the full loop (docs/beyond.md, "Stability")

LOOP_SPEED_M_S = 0.02  # m/s along x: slow enough that no joint limit acts on the law
STEADY = slice(40, N_TICKS)  # the last 4 s: the law has taken over (from the first estimate) and settled
LOOP_GAINS_1_S = (4.0, 16.0, 62.5)  # K dt = 0.032 (the default), 0.128 and 0.5: all below 1
STATIC_BAND_M = 0.005  # a static target: the tip stays within this of the Master's estimate (its jitter 1-4 mm)
GAIN_LAG_RTOL = 0.15  # the lag's 1/K term between two gains
STEADY_ATOL_M = 5e-4  # the moving target's mean lag, one 2 s half of STEADY against the other
SERVO_LAG_MAX_S = 0.1  # the physical tip behind the commanded one (MJX servos): positive, below this
SERVO_LAG_SPREAD_S = 0.02  # and the same at every gain: a tracking delay outside the law's loop
AGE_ATOL_S = 0.1  # the estimate's age: the Kinects' bias of the ball drifts by ~1 mm along its path (fixed views)


def _tick_held_law_lag_s(k_1_s, delay, every, tick_s, dt_s, n_ticks=200):
    """The law's mean lag behind its estimate, read at tick starts, as the full loop runs it, in s of
    target motion: the linear law y_{c+1} = y_c + K dt (s - y_c) at every control instant c dt of the
    tick (12 or 13 of 8 ms in 0.1 s), s the Master's estimate at the tick's start, held over the tick:
    the frame fired at the last firing (every `every` ticks) at or before tick - delay, of a target
    moving at 1 m/s. numpy, from the schedule alone."""
    y, c, lags = 0.0, 0, []
    for k in range(n_ticks):
        s = ((k - delay) // every) * every * tick_s
        lags.append(s - y)
        while c * dt_s < (k + 1) * tick_s - 1e-9:
            y += k_1_s * dt_s * (s - y)
            c += 1
    return float(np.mean(lags[n_ticks // 2 :]))


def _loop_runs(wc, velocity_run, mode):
    """The velocity_run program (no new compile) on a static and a moving ball, perfect sensors, the
    law engaged from the first estimate (planner.velocity_switch_m 2 m), at each of LOOP_GAINS_1_S:
    {K: (Metrics, Trace)}, rollout 0 static, 1 moving at LOOP_SPEED_M_S along x."""
    from test_loop import perfect_params

    f, tick = velocity_run["f"], wc.config.sim.tick_s
    start = velocity_run["home_tip"] + BALL_OFFSET_M
    t = np.arange(N_TICKS)[:, None] * tick
    paths = [np.broadcast_to(start, (N_TICKS, 3)), start + t * np.array([LOOP_SPEED_M_S, 0.0, 0.0])]
    scs = loop.Scenario(
        q0=jnp.broadcast_to(jnp.asarray(wc.home_q, jnp.float32), (2, 6)),
        target_pos_m=jnp.asarray(np.stack(paths), jnp.float32),
        target_quat=jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0], jnp.float32), (2, 4)),
        key=jnp.stack([jax.random.PRNGKey(3), jax.random.PRNGKey(3)]),
        goal_tick=jnp.zeros(2, jnp.int32),
    )
    base = loop.with_mode(perfect_params(velocity_run["p"]), mode)
    out = {}
    for k in LOOP_GAINS_1_S:
        p = loop.replace_values(base, {"planner.velocity_gain_1_s": k, "planner.velocity_switch_m": 2.0})
        out[k] = jax.tree.map(np.asarray, f(jax.tree.map(lambda x: jnp.stack([x, x]), p), scs))
    assert f._cache_size() == 1, "the runs must reuse velocity_run's program, not compile another"
    return out


@pytest.mark.e2e
@pytest.mark.parametrize("mode", ["hybrid", "kinect_only"])
def test_the_full_loop_keeps_the_delay_out_of_the_laws_loop(wc, velocity_run, mode):
    """docs/beyond.md, "Stability", through the whole loop under physics: the sensors' latencies (EinH
    0.1 s at 10 Hz, the Kinects 0.3 s at 5 Hz), the sense stage's delay lines, the Master (hybrid:
    EtoH, then EinH; kinect_only: EtoH throughout) and the law, on the ball's world-frame estimate.

    - A static ball: at K dt = 0.032, 0.128 and 0.5 the tip closes on the Master's estimate and stays
      within a few mm of it. K = 16 and 62.5 1/s are beyond the bound a delay inside the loop would
      set (14.5 1/s at 0.104 s, 5.1 1/s at 0.304 s), where the arm falls into a ~6 cm limit cycle
      (test_the_delay_inside_the_loop_oscillates_on_the_arm_where_the_world_frame_law_converges).
    - A ball moving at 2 cm/s: a steady lag. The tip's lag behind the estimate it follows is the
      law's on the tick-held estimate (numpy) plus a tracking delay of the servos the same at every
      gain; the estimate's own lag is the target's motion over its age (the delay and the frame's
      hold). So the delay costs a lag of v times the age, and does not change the law's dynamics."""
    runs = _loop_runs(wc, velocity_run, mode)
    sim, sched = wc.config.sim, velocity_run["task"].schedule
    v, tick, dt = LOOP_SPEED_M_S, sim.tick_s, sim.control_dt_s
    for delay_s in DELAY_S:
        assert LOOP_GAINS_1_S[1] * dt > _in_loop_bound(round(delay_s / dt))
    delay, every = (
        (sched.stereo_delay, sched.stereo_every) if mode == "hybrid" else (sched.kinect_delay, sched.kinect_every)
    )
    law_lag, servo = {}, {}
    for k, (_, tr) in runs.items():
        assert tr.velocity_law[:, STEADY].all()
        assert (tr.mode[:, STEADY] == (master.EINH if mode == "hybrid" else master.ETOH)).all()
        static = np.linalg.norm(tr.s_m[0, STEADY] - tr.tip_m[0, STEADY], axis=1)
        assert static.max() < STATIC_BAND_M, (k, static.max())
        behind = tr.s_m[1, :, 0] - tr.tip_m[1, :, 0]  # the moving ball: the tip behind the estimate
        halves = behind[40:60].mean(), behind[60:80].mean()
        assert abs(halves[0] - halves[1]) < STEADY_ATOL_M, (k, halves)
        law_lag[k] = behind[STEADY].mean()
        servo[k] = law_lag[k] / v - _tick_held_law_lag_s(k, delay, every, tick, dt)
        assert 0.0 < servo[k] < SERVO_LAG_MAX_S, (k, servo[k])
        age = ((tr.target_m[1] - tr.s_m[1]) - (tr.target_m[0] - tr.s_m[0]))[STEADY, 0].mean() / v
        assert abs(age - (delay + (every - 1) / 2) * tick) < AGE_ATOL_S, (k, age)
    assert max(servo.values()) - min(servo.values()) < SERVO_LAG_SPREAD_S, servo
    np.testing.assert_allclose(law_lag[4.0] - law_lag[16.0], v * (1 / 4.0 - 1 / 16.0), rtol=GAIN_LAG_RTOL)


# ---- the lead (planner.velocity_lead_s) through the loop

LED_TICKS = 60
LED_SPEED_M_S = 0.05  # m/s along x
LED_LEAD_S = 0.2  # configs/moving_fast.toml's lead
LED_STEADY = slice(30, LED_TICKS)  # the law has taken over and the filter has settled
LED_RTOL = 0.15  # the tip's shift against v lead (the filter's velocity from noise-free Kinect frames)
LED_ACROSS = 0.1  # the shift across the motion, as a fraction of v lead


@pytest.fixture(scope="module")
def led_run(wc):
    """planning = velocity with master.prediction on, kinematic (the only program of this pair of
    static keys in the suite): a ball moving at LED_SPEED_M_S along x, perfect sensors, Kinect only,
    the law engaged from the first estimate; rollout 0 with no lead, 1 with LED_LEAD_S."""
    from test_loop import perfect_params

    task = loop.Task(
        wc=wc,
        sensing=sense.sensing_setup(wc, "ball"),
        n_ticks=LED_TICKS,
        execution="kinematic",
        planning="velocity",
        prediction="constant_velocity",
    )
    home_tip = np.asarray(ik.tip_and_axis(wc, jnp.asarray(wc.home_q, jnp.float32))[0])
    t = np.arange(LED_TICKS)[:, None] * wc.config.sim.tick_s
    sc = loop.Scenario(
        q0=jnp.asarray(wc.home_q, jnp.float32),
        target_pos_m=jnp.asarray(home_tip + BALL_OFFSET_M + t * np.array([LED_SPEED_M_S, 0.0, 0.0]), jnp.float32),
        target_quat=jnp.array([1.0, 0.0, 0.0, 0.0], jnp.float32),
        key=jax.random.PRNGKey(0),
        goal_tick=jnp.asarray(0, jnp.int32),
    )
    base = perfect_params(loop.default_params(wc.config))
    ps = [
        loop.replace_values(base, {"planner.velocity_switch_m": 2.0, "planner.velocity_lead_s": lead})
        for lead in (0.0, LED_LEAD_S)
    ]
    params = jax.tree.map(lambda *x: jnp.stack(x), *ps)
    scs = jax.tree.map(lambda x: jnp.stack([x, x]), sc)
    f = jax.jit(jax.vmap(lambda p, s: loop.rollout(task, p, s, trace=True)))
    return jax.tree.map(np.asarray, f(params, scs))


@pytest.mark.e2e
def test_the_loop_steers_the_law_to_the_filters_target_led_by_velocity_lead_s(led_run):
    """docs/beyond.md, "Keeping up at 20 cm/s": with prediction on, the law steers to the filter's
    target p + v lead. Through the loop (sense, the Master, the filter, the law, kinematic execution)
    the commanded tip with lead L runs v L ahead of the one without, along the motion: the lead's
    sign, its scaling by the filter's velocity and its way from the predict stage to the law."""
    _, tr = led_run
    assert tr.velocity_law[:, LED_STEADY].all()
    shift = (tr.tip_m[1, LED_STEADY] - tr.tip_m[0, LED_STEADY]).mean(axis=0)
    v_lead = LED_SPEED_M_S * LED_LEAD_S
    np.testing.assert_allclose(shift[0], v_lead, rtol=LED_RTOL)
    assert np.all(np.abs(shift[1:]) < LED_ACROSS * v_lead), shift


@pytest.mark.e2e
def test_the_lead_has_no_effect_on_the_loop_without_prediction(wc, velocity_run):
    """fidelity.md F-ns-velocity-lead: "No effect without prediction". velocity_run's program (the
    law under physics, prediction off) on a ball moving at LOOP_SPEED_M_S: a lead of 0.3 s changes
    nothing, bit for bit."""
    from test_loop import perfect_params

    tick = wc.config.sim.tick_s
    t = np.arange(N_TICKS)[:, None] * tick
    path = velocity_run["home_tip"] + BALL_OFFSET_M + t * np.array([LOOP_SPEED_M_S, 0.0, 0.0])
    sc = loop.Scenario(
        q0=jnp.asarray(wc.home_q, jnp.float32),
        target_pos_m=jnp.asarray(path, jnp.float32),
        target_quat=jnp.array([1.0, 0.0, 0.0, 0.0], jnp.float32),
        key=jax.random.PRNGKey(3),
        goal_tick=jnp.asarray(0, jnp.int32),
    )
    base = loop.with_mode(perfect_params(velocity_run["p"]), "hybrid")
    f, scs = velocity_run["f"], jax.tree.map(lambda x: jnp.stack([x, x]), sc)
    runs = []
    for lead in (0.0, 0.3):  # each in both lanes: lanes of one batch differ in float32 rounding
        p = loop.replace_values(base, {"planner.velocity_switch_m": 2.0, "planner.velocity_lead_s": lead})
        runs.append(jax.tree.map(np.asarray, f(jax.tree.map(lambda x: jnp.stack([x, x]), p), scs)))
    assert f._cache_size() == 1, "the runs must reuse velocity_run's program, not compile another"
    assert runs[0][1].velocity_law.any()
    for a, b in zip(jax.tree.leaves(runs[0]), jax.tree.leaves(runs[1])):
        np.testing.assert_array_equal(a, b)
