"""The planning cycle (paper Sec. 2.4, Fig. 3; Conclusions 3) and the segment duration model.

"The planner typically takes about 30ms per segment to generate a new trajectory which
typically takes 300ms to execute." (Sec. 2.4); "A segment finishes when both the planning
and execution are complete." (Sec. 2.4); "The current position based controller limits the
servoing cycle to ~1 Hz in practice, when the arm must stop moving before executing a new
plan." (Conclusions 3).

The plan stage (`segments.plan_step`) is run alone here, over a moving estimate, and the
exact start time of every segment (boundary tick + the clock offset it starts with) is
checked against the rule re-derived by hand from the recorded plans and durations. The
duration model (`trajectory.plan_segment`) is checked against trapezoids worked by hand
under the default (sourced) limits.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hvs_jax import config as config_lib
from hvs_jax import kinematics, loop
from hvs_jax.planner import segments
from hvs_jax.planner import trajectory as tr

N_TICKS = 60  # 6 s
SPEED_M_S = 0.1  # the estimate moves at ~10 cm/s (Sec. 3.1's speed), so every segment moves
# A start due within START_EPS_S of a tick's end moves to the next tick's start (segments.py);
# plus float32 clocks summed over ~60 ticks.
START_ATOL_S = segments.START_EPS_S + 1e-5
DURATION_RTOL = 1e-5  # float32 closed form against float64 by hand


def _stage(wc, planning: str):
    """jit(vmap over (planning_s, cycle_s)) of N_TICKS plan stages on a moving estimate.

    Returns per tick: boundary, seg_t0_s, plan_now, the running segment's duration.
    """
    p = loop.default_params(wc.config)
    v = p.values
    q0 = jnp.asarray(wc.home_q)
    y0, R0 = kinematics.tip_pose(wc, q0)
    tick_s = wc.config.sim.tick_s
    t = jnp.arange(N_TICKS, dtype=jnp.float32) * tick_s
    # From 25 cm off the tip, moving along +x: the goal keeps moving, no segment is empty.
    s_path = y0 + jnp.array([-0.15, 0.1, -0.1]) + t[:, None] * jnp.array([SPEED_M_S, 0.0, 0.0])
    s_ok = jnp.arange(N_TICKS) >= 2  # the first estimate on tick 2

    def run(planning_s, cycle_s):
        st0 = segments.PlanState.init(q0, y0, R0[:, 2], v.arm.max_velocity_rad_s, v.arm.max_acceleration_rad_s2)

        def step(st, x):
            s_m, ok = x
            st, pl = segments.plan_step(
                wc,
                planning,
                wc.config.planner.path,
                "operator",
                0.0,
                None,
                st,
                s_m,
                ok,
                p.goal,
                p.weights,
                v.goal.yaw_hold_m,
                planning_s,
                cycle_s,
                v.arm.max_velocity_rad_s,
                v.arm.max_acceleration_rad_s2,
                tick_s,
            )
            return st, (pl.boundary, pl.seg_t0_s, pl.plan_now, st.segment.duration_s, st.seg_t_s)

        return jax.lax.scan(step, st0, (s_path, s_ok))[1]

    return jax.jit(jax.vmap(run))


def _starts(out, r, tick_s):
    """(start times s, plan-begin tick of each, duration of each) of rollout r, from the record."""
    boundary, seg_t0, plan_now, dur, _ = (np.asarray(x)[r] for x in out)
    b = np.flatnonzero(boundary)
    plans = np.flatnonzero(plan_now)
    # The segment starting at boundary b was planned at the latest plan tick <= b.
    plan_of = plans[np.searchsorted(plans, b, side="right") - 1]
    return b * tick_s - seg_t0[b], plan_of, dur[b]


def _rule(starts, plan_ticks, durations, tick_s, planning_s, cycle_s):
    """Each start by hand: the latest of (the arm at rest, seen at the first tick start after the
    previous segment ended), (its plan begun at a tick start + planning_s), and in stop-and-go
    (cycle_s not None) (the previous start + cycle_s)."""
    expect = [plan_ticks[0] * tick_s + planning_s]  # the first: nothing ran before it
    for k in range(1, len(starts)):
        rest = math.ceil((starts[k - 1] + durations[k - 1]) / tick_s - 1e-6) * tick_s
        e = max(rest, plan_ticks[k] * tick_s + planning_s)
        if cycle_s is not None:
            e = max(e, starts[k - 1] + cycle_s)
        expect.append(e)
    return np.asarray(expect)


CASES = [(0.03, 1.0), (0.15, 0.55)]  # the defaults (Sec. 2.4, Conclusions 3); planning over a tick


@pytest.fixture(scope="module")
def runs(wc):
    ps = jnp.asarray([c[0] for c in CASES], jnp.float32)
    cs = jnp.asarray([c[1] for c in CASES], jnp.float32)
    return {planning: _stage(wc, planning)(ps, cs) for planning in segments.PLANNING}


def test_defaults_are_the_papers_numbers():
    pl = config_lib.Config().planner
    assert pl.planning_s == 0.03  # Sec. 2.4: ~30 ms per plan
    assert pl.cycle_s == 1.0  # Conclusions 3: ~1 Hz
    assert pl.planning == "stop_and_go"


@pytest.mark.parametrize("planning", segments.PLANNING)
@pytest.mark.parametrize("case", range(len(CASES)))
def test_segment_starts_follow_the_cycle_rule(wc, runs, planning, case):
    tick_s = wc.config.sim.tick_s
    planning_s, cycle_s = CASES[case]
    out = runs[planning]
    for x in out:
        assert np.all(np.isfinite(np.asarray(x)[case]))
    starts, plan_ticks, durs = _starts(out, case, tick_s)
    assert len(starts) >= 4
    assert durs.min() > 0.05  # every segment moves (the estimate moves)
    expect = _rule(starts, plan_ticks, durs, tick_s, planning_s, cycle_s if planning == "stop_and_go" else None)
    np.testing.assert_allclose(starts, expect, atol=START_ATOL_S)
    # Every plan is made while the segment before it runs (Fig. 3): on the first estimate,
    # then on the tick after each boundary.
    b = np.flatnonzero(np.asarray(out[0])[case])
    assert plan_ticks[0] == 2 and (plan_ticks[1:] == b[:-1] + 1).all()
    gaps = np.diff(starts)
    if planning == "stop_and_go":
        # The ~1 Hz cycle: starts at least cycle_s apart, and exactly that while segments are shorter.
        assert gaps.min() >= cycle_s - START_ATOL_S
        short = durs[:-1] + tick_s < cycle_s
        np.testing.assert_allclose(gaps[short], cycle_s, atol=START_ATOL_S)
    else:
        # Parallel: the next segment follows as soon as the arm stops, well inside a cycle.
        assert gaps.min() < cycle_s
        assert (gaps <= durs[:-1] + tick_s + planning_s + START_ATOL_S).all()


def test_a_new_segment_waits_for_its_plan(wc, runs):
    """The first segment starts planning_s after its plan began, mid-tick: its clock starts at -delay."""
    tick_s = wc.config.sim.tick_s
    for planning in segments.PLANNING:
        for case, (planning_s, _) in enumerate(CASES):
            boundary, seg_t0, _, _, seg_t = (np.asarray(x)[case] for x in runs[planning])
            b0 = np.flatnonzero(boundary)[0]
            assert b0 * tick_s - seg_t0[b0] == pytest.approx(2 * tick_s + planning_s, abs=START_ATOL_S)
            assert -tick_s < seg_t0[b0] <= 0.0
            # The clock then counts the time since the start at every tick's start.
            assert seg_t[b0] == pytest.approx(seg_t0[b0] + tick_s, abs=1e-6)


# --- the segment duration model, by hand -------------------------------------------------


def _triangle_s(d_rad, a_rad_s2):
    """Rest to rest over d, never reaching the speed limit: accelerate half way, decelerate half way."""
    return 2.0 * math.sqrt(d_rad / a_rad_s2)


def test_duration_model_against_hand_trapezoids():
    v_max, a_max = tr.limits_from_config()
    v, a = np.asarray(v_max, float), np.asarray(a_max, float)
    q0 = jnp.zeros(6)
    # A small step of the kind a converging plan makes: 0.05 rad of shoulder lift alone.
    # Triangular (0.05 < v^2 / a), T = 2 sqrt(d / a).
    d = 0.05
    assert d < v[1] ** 2 / a[1]
    seg = tr.plan_segment(q0, q0.at[1].set(d), v_max, a_max)
    np.testing.assert_allclose(seg.duration_s, _triangle_s(d, a[1]), rtol=DURATION_RTOL)
    # A large shoulder pan of 5 rad reaches v: T = d / v + v / a (cruise plus one ramp time).
    d = 5.0
    assert d > v[0] ** 2 / a[0]
    seg = tr.plan_segment(q0, q0.at[0].set(d), v_max, a_max)
    np.testing.assert_allclose(seg.duration_s, d / v[0] + v[0] / a[0], rtol=DURATION_RTOL)
    # Six joints at once, all triangular: the shared profile takes the slowest joint's time,
    # max_j 2 sqrt(|dq_j| / a_j), and the samples integrate back to dq.
    dq = np.array([0.04, -0.06, 0.09, 0.02, 0.03, 0.0])
    seg = tr.plan_segment(q0, jnp.asarray(dq, jnp.float32), v_max, a_max)
    T = max(_triangle_s(abs(x), aj) for x, aj in zip(dq, a))
    np.testing.assert_allclose(seg.duration_s, T, rtol=DURATION_RTOL)
    t = np.linspace(0.0, T, 20001)
    _, qd, qdd = tr.sample(seg, jnp.asarray(t, jnp.float32))
    qd = np.asarray(qd, float)
    np.testing.assert_allclose(np.trapezoid(qd, t, axis=0), dq, atol=1e-5)
    # The binding joint peaks at a T / 2 (triangle), the others below their limits.
    j = int(np.argmax(np.abs(dq) / a))
    np.testing.assert_allclose(np.abs(qd[:, j]).max(), a[j] * T / 2, rtol=1e-3)
    assert (np.abs(np.asarray(qdd)) <= a * (1 + 1e-4)).all()


# --- which segment is Eq. 1's last --------------------------------------------------------

FINAL_OFFSET_M = 0.01  # the second estimate 1 cm from the first segment's y*: inside near_m (2 cm)


def test_a_final_plan_waiting_behind_a_non_final_segment_does_not_make_its_rest_converged(wc):
    """The running segment is final when it started as the final one (segments.PlanState).

    Hand-worked sequence in `parallel`: tick 0 plans and starts segment 1 towards an estimate
    25 cm away (alpha = 0.8: not final); tick 1, while it runs, plans segment 2 towards an
    estimate 1 cm from segment 1's y* (within near_m: final), which waits. Segment 1's rest is
    then no convergence: not settled at any tick start until segment 2 has started and rests.
    """
    p = loop.default_params(wc.config)
    v = p.values
    q0 = jnp.asarray(wc.home_q)
    y0, R0 = kinematics.tip_pose(wc, q0)
    tick_s = wc.config.sim.tick_s

    @jax.jit
    def step(st, s_m):
        return segments.plan_step(
            wc,
            "parallel",
            wc.config.planner.path,
            "operator",
            0.0,
            None,
            st,
            s_m,
            jnp.array(True),
            p.goal,
            p.weights,
            v.goal.yaw_hold_m,
            wc.config.planner.planning_s,
            wc.config.planner.cycle_s,
            v.arm.max_velocity_rad_s,
            v.arm.max_acceleration_rad_s2,
            tick_s,
        )

    st = segments.PlanState.init(q0, y0, R0[:, 2], v.arm.max_velocity_rad_s, v.arm.max_acceleration_rad_s2)
    st, pl = step(st, y0 + jnp.array([-0.15, 0.1, -0.1]))
    assert bool(pl.boundary) and not bool(pl.final) and int(st.n_segments) == 1
    assert not bool(st.final_running)
    s_final = st.y_goal_m + jnp.array([FINAL_OFFSET_M, 0.0, 0.0])
    st, pl = step(st, s_final)
    assert bool(pl.plan_now) and bool(pl.final) and not bool(pl.boundary)
    assert bool(st.final_next) and not bool(st.final_running)  # final waits; the running one is not
    rest_of_first = None
    for k in range(2, 60):
        if int(st.n_segments) == 1 and bool(st.at_rest()):
            rest_of_first = k
        if int(st.n_segments) == 1:
            assert not bool(st.settled()), f"tick {k}: segment 1 (not final) read as converged"
        st, pl = step(st, s_final)
        if int(st.n_segments) == 2:
            break
    assert rest_of_first is not None  # segment 1 came to rest (and segment 2 started there)
    assert bool(st.final_running)  # segment 2 started as the final one
    for _ in range(60):
        if bool(st.at_rest()):
            break
        st, pl = step(st, s_final)
    assert bool(st.settled())  # converged: at rest after Eq. 1's last segment
