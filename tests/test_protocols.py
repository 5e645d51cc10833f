"""The protocols of Sec. 3.2-3.5 as written, against hand computations.

- bulls-eye (Sec. 3.3): "a point was plotted on the target to mark the endpoint location":
  the accuracy is the in-plane distance from the disc centre where the action converged
  (the arm at rest after Eq. 1's last segment), not where it first came within 5 mm; each
  placement's aim pose is reachable; the print is one-sided;
- hand (Sec. 3.5): the gripper "releases the item above the palm" once, when servoing has
  converged on the hand at rest (the rest after a segment planned with alpha = 1, the
  estimate still there); the item lands on the palm or beside it, and nothing succeeds
  after it; each delivery starts at the fixed pick pose;
- ball (Sec. 3.2): the waypoints as a tour or "moved randomly", each action from a start
  drawn among the other 21 (experiment.ball_order).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from hvs_jax import config as C
from hvs_jax import goal, workcell
from hvs_jax import metrics as M
from hvs_jax.experiments import bullseye, hand, servo
from hvs_jax.planner import ik
from hvs_jax.sensing import targets

TOL_M = M.SUCCESS_TOL_M
EXACT_M = 1e-6  # float32 distances of a few centimetres
DISC_R_M = 0.075  # a 15 cm disc (workcell.xml geom 'bullseye')
GEO = M.Geometry(
    ball_radius_m=0.035, disc_radius_m=DISC_R_M, face_half_x_m=0.1, face_z_m=(-0.06, 0.14), mouth_half_m=(0.05, 0.02)
)
EYE = np.eye(3, dtype=np.float32)  # target frame = world: the disc's front is y = 0, facing -y
NO_SOFT = (jnp.asarray(M.NO_DISTANCE_M), jnp.asarray(0.0), jnp.asarray(0.0))
ITEM_ABOVE_TIP_M = 0.025  # workcell.xml: the 5 cm cube's centre 2.5 cm behind the gripper tip


def _tick(
    m,
    kind,
    tip,
    aim,
    *,
    endpoint=False,
    release=None,
    counts=True,
    t_s=0.0,
    settled=False,
    n_segments=0,
    action_end="contact",
):
    """One measure stage on a hand-made tick (target at aim, world-aligned; for 'deliver' the
    item's centre 2.5 cm above the tip, the tool pointing down)."""
    tip, aim = jnp.asarray(tip, jnp.float32), jnp.asarray(aim, jnp.float32)
    item = tip + jnp.asarray([0.0, 0.0, ITEM_ABOVE_TIP_M]) if kind == "deliver" else None
    ok, bad, dist, acc = M.criterion(kind, GEO, TOL_M, tip, aim, aim, jnp.asarray(EYE), item_m=item)
    near = False
    if release is not None:
        ok, bad = M.deliver_outcome(ok, release)
        near = M.within_radius(tip, aim)
    return M.measure(
        m,
        ok=ok,
        bad=bad,
        dist_m=dist,
        acc_m=acc,
        counts=jnp.asarray(counts),
        t_s=jnp.asarray(t_s, jnp.float32),
        n_segments=jnp.asarray(n_segments, jnp.int32),
        mode=jnp.asarray(0, jnp.int32),
        have=jnp.array(True),
        ik_failed=jnp.array(False),
        soft=NO_SOFT,
        events=jnp.asarray(0, jnp.uint32),
        settled=jnp.asarray(settled),
        endpoint=endpoint,
        release=release,
        near_centre=near,
        action_end=action_end,
    )


# ----------------------------------------------------------------- bulls-eye endpoint (Sec. 3.3)

CENTRE = np.array([0.1, 0.45, 0.7], np.float32)


def _on_disc(dx, dz, depth=0.0):
    """A tip at in-plane offset (dx, dz) from the centre, depth m in front of the disc (-y)."""
    return CENTRE + np.array([dx, -depth, dz], np.float32)


def test_the_mark_is_where_the_action_converged_not_the_first_rest_after_reaching():
    """Reached mid-segment at (1 cm, 0), comes to rest at (3, -2) cm at the end of a segment that
    was not Eq. 1's last (not settled), then the final approach ends at (0.5, 0) cm, settled:
    the mark is the convergence point, 5 mm; a later correction does not move it."""
    path = [  # (tip, settled at the tick's start)
        (_on_disc(0.05, 0.05, depth=0.10), False),  # start: far in front (not reached)
        (_on_disc(0.04, 0.03, depth=0.03), False),  # approaching
        (_on_disc(0.01, 0.0, depth=0.004), False),  # first tick within 5 mm: reached
        (_on_disc(0.03, -0.02, depth=-0.003), False),  # at rest after a non-final segment
        (_on_disc(0.005, 0.0, depth=-0.003), True),  # converged: the endpoint
        (_on_disc(0.02, 0.0, depth=-0.003), True),  # after it
    ]
    m = M.init_metrics(10.0)
    for tip, settled in path:
        m = _tick(m, "aim", tip, CENTRE, settled=settled, endpoint=True, action_end="converged")
    assert bool(m.success) and bool(m.endpoint_marked) and bool(m.ended)
    assert float(m.accuracy_m) == pytest.approx(0.005, abs=EXACT_M)
    # Without the endpoint rule (the other criteria): the offset at the first success tick.
    m0 = M.init_metrics(10.0)
    for tip, settled in path:
        m0 = _tick(m0, "aim", tip, CENTRE, settled=settled, endpoint=False, action_end="converged")
    assert float(m0.accuracy_m) == pytest.approx(0.01, abs=EXACT_M)


def test_the_endpoint_is_the_reach_itself_when_settled_then_and_the_last_tick_if_it_never_converges():
    m = _tick(M.init_metrics(5.0), "aim", _on_disc(0.0, 0.02), CENTRE, settled=True, endpoint=True)
    m = _tick(m, "aim", _on_disc(0.04, 0.0), CENTRE, settled=True, endpoint=True)
    assert float(m.accuracy_m) == pytest.approx(0.02, abs=EXACT_M)
    m = _tick(M.init_metrics(5.0), "aim", _on_disc(0.0, 0.02), CENTRE, endpoint=True, action_end="converged")
    m = _tick(m, "aim", _on_disc(0.0, -0.01), CENTRE, endpoint=True, action_end="converged")
    assert not bool(m.endpoint_marked) and float(m.accuracy_m) == pytest.approx(0.01, abs=EXACT_M)


def test_under_contact_the_mark_is_the_first_success_where_the_action_ends():
    m = _tick(M.init_metrics(5.0), "aim", _on_disc(0.01, 0.0, depth=0.004), CENTRE, endpoint=True)
    m = _tick(m, "aim", _on_disc(0.03, 0.0), CENTRE, settled=True, endpoint=True)
    assert bool(m.ended) and float(m.accuracy_m) == pytest.approx(0.01, abs=EXACT_M)


def test_the_endpoint_is_nan_free_under_jit_and_grad():
    """A tip exactly on the centre (zero in-plane offset) gives accuracy 0 and a finite gradient."""

    def acc(tip):
        m = _tick(M.init_metrics(5.0), "aim", tip, CENTRE, settled=True, endpoint=True)
        return m.accuracy_m

    tip = jnp.asarray(CENTRE)
    assert float(jax.jit(acc)(tip)) == 0.0
    assert np.all(np.isfinite(np.asarray(jax.grad(acc)(tip))))


IK_TOL_M = 1e-3  # the start poses' IK tolerance (common._solve_starts accepts 1-2 mm)
AXIS_TOL_RAD = 0.01


def _ik(tool, points, axis):
    cfg = C.Config()
    wc = workcell.load(dataclasses.replace(cfg, workcell=dataclasses.replace(cfg.workcell, tool=tool)))
    pts = jnp.asarray(points, jnp.float32)
    n = pts.shape[0]
    axes = jnp.broadcast_to(jnp.asarray(axis, jnp.float32), (n, 3))
    r = ik.solve(wc, jnp.broadcast_to(jnp.asarray(wc.home_q), (n, 6)), pts, axes, iterations=80)
    return wc, np.asarray(r.pos_err_m), np.asarray(r.ang_err_rad)


def test_each_bullseye_aim_pose_is_reachable_with_its_approach_axis():
    """Sec. 3.3's three target locations: the tip on each disc centre, the tool along the disc's
    normal (+y), within IK_TOL_M; the old middle placement (0, 0.45, 0.6), in the column the
    UR wrist cannot reach pointing at +y, is not (its best error ~9 mm)."""
    wc, _, _ = _ik("touch", np.zeros((1, 3)), servo.TOWARD_OPERATOR)
    centre = wc.mj_model.site("bullseye_centre").pos
    _, err, ang = _ik("touch", bullseye.TARGETS_M + centre, servo.TOWARD_OPERATOR)
    assert np.all(err < IK_TOL_M) and np.all(ang < AXIS_TOL_RAD), (err, ang)
    _, err_old, _ = _ik("touch", np.array([[0.0, 0.45, 0.6]]) + centre, servo.TOWARD_OPERATOR)
    assert err_old[0] > 5 * IK_TOL_M


def test_the_bullseye_print_is_one_sided():
    """MuJoCo C's mj_ray (an independent reference) from each Kinect to the disc centre of each
    placement: a Kinect in front of the disc (y < disc) hits a segmented geom, one behind it
    (y > disc) hits the board's back, which the EtoH segmentation does not keep."""
    wc = workcell.load(C.Config())
    m = wc.mj_model
    d = mujoco.MjData(m)
    body = m.body("target_bullseye")
    kept = {m.geom(g).id for g in targets.SEGMENTED["bullseye"][1]}
    back = m.geom("bullseye_back").id
    group = np.array([0, 0, 0, 0, 1, 0], np.uint8)  # the targets' geom group only
    for t in bullseye.TARGETS_M:
        d.mocap_pos[body.mocapid[0]] = t
        mujoco.mj_forward(m, d)
        centre = d.site_xpos[m.site("bullseye_centre").id]
        for k in range(4):
            cam = d.cam_xpos[m.camera(f"kinect_{k}").id].copy()
            hit = np.zeros(1, np.int32)
            for dx, dz in ((0.0, 0.0), (0.05, 0.0), (-0.05, 0.03), (0.0, -0.06)):
                aim = centre + np.array([dx, 0.0, dz])
                vec = (aim - cam) / np.linalg.norm(aim - cam)
                mujoco.mj_ray(m, d, cam, vec, group, 1, -1, hit)
                if cam[1] < t[1]:
                    assert hit[0] in kept, (t, k, dx, dz)
                else:
                    assert hit[0] == back, (t, k, dx, dz)


# ----------------------------------------------------------------- hand delivery (Sec. 3.5)

PALM = np.array([0.35, -0.2, 0.6], np.float32)  # the palm circle's top (aim site 'palm_centre')
RELEASE_M = 0.13  # hand.RELEASE_M: the gripper tip 13 cm above the palm at release
OFF_PALM_M = 0.05  # 5 cm beside the palm centre along x: beyond the palm's 4.5 cm semi-axis, the cube misses
NEAR_M = 0.02  # goal.near_m: Eq. 1's alpha = 1 within 2 cm


def _deliver(ticks, goal_tick=0, action_end="contact"):
    """Run (tip, plan_now, final_now, boundary, at_rest, estimate's aim point) ticks through
    release_step and measure; the hand arrives at goal_tick.

    The planner's flags follow PlanState: the waiting plan's final flag and its end (the tip
    then) are set when it is planned and become the running segment's at its boundary; settled
    = the running segment is final and the arm rests (both at the tick's start); still = the
    estimate's aim point within NEAR_M of the running segment's end (`goal.final_approach`)."""
    m = M.init_metrics(10.0)
    final_next = final_running = False
    y_next = y_goal = np.asarray(ticks[0][0])
    for k, (tip, plan_now, final_now, boundary, rest, aim_now) in enumerate(ticks):
        still = goal.final_approach(jnp.asarray(y_goal), jnp.asarray(aim_now), NEAR_M)
        rel = M.release_step(m.released, jnp.asarray(final_running and rest), still)
        m = _tick(m, "deliver", tip, PALM, release=rel, t_s=0.1 * k, counts=k >= goal_tick, action_end=action_end)
        if plan_now:
            final_next, y_next = final_now, aim_now
        if boundary:
            final_running, y_goal = final_next, y_next
    return m


ABOVE = PALM + np.array([0.0, 0.0, RELEASE_M], np.float32)
BESIDE = PALM + np.array([OFF_PALM_M, 0.0, RELEASE_M], np.float32)
HIGH = PALM + np.array([0.0, 0.0, 0.35], np.float32)


def _approach(final_tip, final=True, tail=(), aim=None):
    """At rest high above; a non-final segment; then a segment planned final, ending at final_tip;
    the estimate's aim point at final_tip throughout (the hand at rest) unless `aim` is given."""
    a = final_tip if aim is None else aim
    return [
        (HIGH, True, False, True, True, a),  # plan (alpha 0.8) and start it
        (HIGH - [0, 0, 0.1], False, False, False, False, a),  # moving
        (
            final_tip + [0, 0, 0.01],
            True,
            final,
            True,
            True,
            final_tip,
        ),  # at rest: no release (not final); plan the last
        (final_tip + [0, 0, 0.005], False, False, False, False, a),  # moving
        (final_tip, False, False, False, True, a),  # at rest at the end of the final segment: release
        *tail,
    ]


def test_a_release_above_the_palm_succeeds_once_servoing_has_converged():
    m = _deliver(_approach(ABOVE))
    assert bool(m.released) and bool(m.success) and not bool(m.failed) and not bool(m.early_release)
    assert bool(m.within_3cm)
    assert float(m.time_to_goal_s) == pytest.approx(0.4, abs=1e-6)  # the release tick, not before
    # the same rest over the palm after a non-final segment: no release, no success
    m = _deliver(_approach(ABOVE, final=False))
    assert not bool(m.released) and not bool(m.success)


def test_no_release_while_the_estimate_has_moved_on_and_a_release_before_arrival_is_early():
    """Settled at the end of a final segment, but the hand's estimate is now 3 cm further on
    (> near_m: the hand still moves): no release. Settled with the estimate still there, but
    before the hand's arrival (goal tick 10): released, no success, early_release."""
    moved = ABOVE + np.array([0.03, 0.0, 0.0], np.float32)
    m = _deliver(_approach(ABOVE, aim=moved))
    assert not bool(m.released) and not bool(m.success)
    m = _deliver(_approach(ABOVE), goal_tick=10)
    assert bool(m.released) and bool(m.early_release) and not bool(m.success) and not bool(m.failed)
    # 1.9 cm on: within near_m, the hand counts as still
    m = _deliver(_approach(ABOVE, aim=ABOVE + np.array([0.019, 0.0, 0.0], np.float32)))
    assert bool(m.released)


def test_a_release_5_cm_off_the_palm_fails_and_nothing_succeeds_after_it():
    later = (  # the arm then plans another final segment and rests right above the palm
        (ABOVE + [0, 0, 0.01], True, True, True, True, ABOVE),
        (ABOVE, False, False, False, True, ABOVE),
        (ABOVE, False, False, False, True, ABOVE),
    )
    m = _deliver(_approach(BESIDE, tail=later))
    assert bool(m.released) and bool(m.failed) and not bool(m.success) and not bool(m.within_3cm)
    # passing over the palm before the release is no delivery either
    pass_over = [(ABOVE, False, False, False, False, BESIDE)] + _approach(BESIDE)
    assert not bool(_deliver(pass_over).success)


def _lands(offset_m, height_m=RELEASE_M, rot=EYE):
    tip = PALM + np.asarray(offset_m, np.float32) + np.array([0.0, 0.0, height_m], np.float32)
    item = tip + np.array([0.0, 0.0, ITEM_ABOVE_TIP_M], np.float32)
    palm_body = PALM - np.array([0.0, 0.0, PALM_SITE_Z_M], np.float32)
    ok, off = M.lands_on_palm(GEO, jnp.asarray(tip), jnp.asarray(PALM), jnp.asarray(item), palm_body, rot)
    return bool(ok), float(off)


PALM_SITE_Z_M = 0.016  # workcell.xml: site 'palm_centre' 1.6 cm above the hand body's origin (the palm's centre)


def test_the_item_lands_on_the_palm_ellipse_hand_worked():
    """The palm is a 4.5 x 5.5 cm (x, y) ellipse (GEO.palm_half_m = the model's): a cube dropped
    with its centre at (4, 0) or (0, 5) cm lands ((4/4.5)^2 = 0.79, (5/5.5)^2 = 0.83 <= 1); at
    (5, 0), (0, 6) or (3.5, 3.5) cm ((3.5/4.5)^2 + (3.5/5.5)^2 = 1.01) it misses; a 3 cm offset
    along y lands although the 3 cm criterion (within_3cm) fails just beyond 3 cm."""
    assert GEO.palm_half_m == (0.045, 0.055)
    for off, want in (((0.04, 0, 0), True), ((0, 0.05, 0), True), ((0.05, 0, 0), False), ((0, 0.06, 0), False)):
        ok, dist = _lands(off)
        assert ok == want, off
        assert dist == pytest.approx(np.linalg.norm(off), abs=EXACT_M)
    assert not _lands((0.035, 0.035, 0))[0]
    assert _lands((0.0, 0.032, 0))[0]
    tip = PALM + np.array([0.0, 0.032, RELEASE_M], np.float32)
    assert not bool(M.within_radius(jnp.asarray(tip), jnp.asarray(PALM)))
    # the drop height: 2 cm (the cube in the hand) and 20 cm (it bounces off) miss; 17 cm lands
    assert not _lands((0, 0, 0), height_m=0.02)[0] and not _lands((0, 0, 0), height_m=0.20)[0]
    assert _lands((0, 0, 0), height_m=0.17)[0]
    # in the hand's frame: the hand turned 90 deg about z swaps the ellipse's axes
    rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], np.float32)
    assert _lands((0.05, 0.0, 0), rot=rz)[0]  # (5, 0) world = (0, -5) hand: inside 5.5 cm
    assert not _lands((0.0, 0.05, 0), rot=rz)[0]  # (0, 5) world = (5, 0) hand: beyond 4.5 cm


def test_palm_geometry_matches_the_model():
    wc = workcell.load(C.Config())
    geo = M.Geometry.of(wc)
    assert geo.palm_half_m == pytest.approx(GEO.palm_half_m, abs=EXACT_M)
    m = wc.mj_model
    assert float(m.site("palm_centre").pos[2]) == pytest.approx(PALM_SITE_Z_M, abs=EXACT_M)
    tip_z = float(m.site("tip_gripper").pos[2])
    item = m.geom("carried_item")
    assert tip_z - float(item.pos[2]) == pytest.approx(ITEM_ABOVE_TIP_M, abs=EXACT_M)
    assert float(item.size[2]) == pytest.approx(ITEM_ABOVE_TIP_M, abs=EXACT_M)  # its bottom face is the tip


def test_every_delivery_starts_at_the_pick_pose_reachable_pointing_down():
    _, err, ang = _ik("gripper", hand.PICK_M[None], servo.DOWN)
    assert err[0] < IK_TOL_M and ang[0] < AXIS_TOL_RAD
    # away from every hand location: more than 25 cm horizontally
    assert np.min(np.linalg.norm(hand.LOCATIONS_M[:, :2] - hand.PICK_M[:2], axis=1)) > 0.25


# ----------------------------------------------------------------- the action's end (Sec. 2.3, 3.2)

BALL = np.array([0.2, 0.3, 0.7], np.float32)
TOUCH = BALL + np.array([0.0, -0.035, 0.0], np.float32)  # on the ball's surface (radius 3.5 cm)
MISS = BALL + np.array([0.0, -0.06, 0.0], np.float32)  # 2.5 cm short of the surface


def _run(ticks, kind="touch", aim=BALL, action_end="converged", endpoint=False, horizon_s=10.0):
    """(tip, counts, settled, n_segments) ticks at 0.1 s through measure."""
    m = M.init_metrics(horizon_s)
    for k, (tip, counts, settled, n_seg) in enumerate(ticks):
        m = _tick(
            m,
            kind,
            tip,
            aim,
            counts=counts,
            settled=settled,
            n_segments=n_seg,
            t_s=0.1 * k,
            endpoint=endpoint,
            action_end=action_end,
        )
    return m


# The ball arrives at tick 1; the tip touches at tick 2 (segment 3 running), the arm rests
# after Eq. 1's last segment at tick 4 (segment 5): the action ends there.
TOUCH_THEN_CONVERGE = [
    (TOUCH, False, True, 1),  # touching the ball before it arrived: not counted, and no end
    (MISS, True, False, 2),
    (TOUCH, True, False, 3),  # first counted touch
    (MISS, True, False, 4),
    (MISS, True, True, 5),  # settled: converged, the action ends
    (TOUCH, True, True, 6),  # after the end: nothing counts
]


def test_converged_action_times_its_end_and_counts_a_touch_before_it():
    m = _run(TOUCH_THEN_CONVERGE)
    assert bool(m.success) and bool(m.ended)
    assert float(m.time_to_goal_s) == pytest.approx(0.4, abs=EXACT_M)
    assert int(m.iterations) == 5
    # counted ticks only: the pre-arrival touch (distance 0) is not the minimum
    assert float(m.min_distance_m) == pytest.approx(0.0, abs=EXACT_M)
    m = _run([TOUCH_THEN_CONVERGE[0], *TOUCH_THEN_CONVERGE[3:]])  # never touched before converging
    assert not bool(m.success) and bool(m.ended)
    assert float(m.min_distance_m) == pytest.approx(0.025, abs=EXACT_M)  # the miss, not the later touch


def test_contact_action_ends_at_the_first_touch():
    m = _run(TOUCH_THEN_CONVERGE, action_end="contact")
    assert bool(m.success) and float(m.time_to_goal_s) == pytest.approx(0.2, abs=EXACT_M)
    assert int(m.iterations) == 3


def test_a_touch_that_never_converges_is_timed_at_the_horizon():
    ticks = [(MISS, True, False, 1), (TOUCH, True, False, 2), (MISS, True, False, 7)]
    m = _run(ticks, horizon_s=25.0)
    assert bool(m.success) and not bool(m.ended)
    assert float(m.time_to_goal_s) == pytest.approx(25.0, abs=EXACT_M) and int(m.iterations) == 7


def test_converged_bullseye_marks_where_the_action_converged_and_times_the_convergence():
    """Reached at (1, 0) cm, at (3, -2) cm after a non-final segment, the last segment ends at
    (0.5, 0) cm: the action's end, the mark (5 mm), timed there."""
    ticks = [
        (_on_disc(0.05, 0.05, depth=0.10), True, False, 1),
        (_on_disc(0.01, 0.0, depth=0.004), True, False, 2),  # reached
        (_on_disc(0.03, -0.02, depth=-0.003), True, False, 3),  # at rest, not converged
        (_on_disc(0.005, 0.0, depth=-0.003), True, True, 4),  # converged: the action ends
        (_on_disc(0.04, 0.0, depth=-0.003), True, True, 5),  # after the end
    ]
    m = _run(ticks, kind="aim", aim=CENTRE, endpoint=True)
    assert bool(m.success) and bool(m.endpoint_marked) and bool(m.ended)
    assert float(m.accuracy_m) == pytest.approx(0.005, abs=EXACT_M)
    assert float(m.time_to_goal_s) == pytest.approx(0.3, abs=EXACT_M) and int(m.iterations) == 4


def test_the_delivery_ends_at_its_release_whatever_the_action_end():
    for end in M.ACTION_ENDS:
        m = _deliver(_approach(ABOVE), action_end=end)
        assert bool(m.success) and bool(m.ended) and float(m.time_to_goal_s) == pytest.approx(0.4, abs=1e-6), end


# ----------------------------------------------------------------- ball waypoint order (Sec. 3.2)

N_WP = 22
DRAWS = 440_000  # starts drawn for the uniformity check: 20000 per waypoint, ~952 per (waypoint, start)
UNIFORM_TOL = 0.25  # |count / expected - 1| per (waypoint, start): ~7.7 sigma of a Poisson 952


def test_random_starts_exclude_the_waypoint_itself_and_are_uniform_over_the_other_21():
    src = servo.random_starts(np.random.default_rng(3), N_WP, repeats=DRAWS // N_WP)
    goal = np.repeat(np.arange(N_WP), DRAWS // N_WP)
    assert src.shape == goal.shape and np.all(src != goal) and src.min() >= 0 and src.max() < N_WP
    for i in range(N_WP):
        counts = np.bincount(src[goal == i], minlength=N_WP)
        assert counts[i] == 0
        expected = (DRAWS // N_WP) / (N_WP - 1)
        assert np.all(np.abs(np.delete(counts, i) / expected - 1) < UNIFORM_TOL), i


def test_random_starts_same_seed_same_order_and_no_permutation():
    a = servo.random_starts(np.random.default_rng(7), N_WP)
    b = servo.random_starts(np.random.default_rng(7), N_WP)
    c = servo.random_starts(np.random.default_rng(8), N_WP)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # each action draws on its own: over a few seeds, some start serves two waypoints
    assert any(len(set(servo.random_starts(np.random.default_rng(s), N_WP))) < N_WP for s in range(5))


def _starts_and_goals(exp):
    paths = np.asarray(exp.scenarios.target_pos_m)
    return paths[:, 0], paths[:, -1]


@pytest.fixture(scope="module")
def ball_builds():
    # 15 s: long enough to arrive from the farthest start (1.22 m at 10 cm/s)
    tour = servo.build("ball", C.Config(), seed=5, horizon_s=15.0)
    cfg = C.with_sets(C.Config(), ["experiment.ball_order=random"])  # as --set takes it
    rnd = servo.build("ball", cfg, seed=5, horizon_s=15.0)
    again = servo.from_config(C.replace(cfg, {"experiment.horizon_s": 15.0}), seed=5)
    return tour, rnd, again


def test_the_tour_starts_each_action_at_the_previous_waypoint(ball_builds):
    tour, _, _ = ball_builds
    start, goal = _starts_and_goals(tour)
    pts = servo.ball_waypoints()
    np.testing.assert_allclose(goal, pts, atol=EXACT_M)
    np.testing.assert_allclose(start, np.roll(pts, 1, axis=0), atol=EXACT_M)


def test_the_random_order_starts_each_action_at_another_waypoint_seeded(ball_builds):
    _, rnd, again = ball_builds
    pts = servo.ball_waypoints()
    start, goal = _starts_and_goals(rnd)
    np.testing.assert_allclose(goal, pts, atol=EXACT_M)  # every waypoint once, in order
    src = servo.random_starts(np.random.default_rng(5), N_WP)  # the build's draw, recomputed
    np.testing.assert_allclose(start, pts[src], atol=EXACT_M)
    assert rnd.labels == [f"waypoint {i} from {j}" for i, j in enumerate(src)]
    np.testing.assert_array_equal(np.asarray(again.scenarios.q0), np.asarray(rnd.scenarios.q0))
    np.testing.assert_array_equal(np.asarray(again.scenarios.target_pos_m), np.asarray(rnd.scenarios.target_pos_m))
    # the start pose touches the start waypoint's ball (as the tour's touches the previous one)
    assert len(rnd.labels) == N_WP and np.all(np.isfinite(np.asarray(rnd.scenarios.q0)))


# ----------------------------------------------------------------- the delivery in the loop (Sec. 3.5)

# The tip moves less than this over the tick before the release: the arm rests (its reference has
# ended; the servos' last few mm of lag, < 5 cm/s, half the hand's 10 cm/s carrying speed)
REST_TIP_M = 0.005


@pytest.fixture(scope="module")
def hand_traces():
    """Hybrid traces of two hand rollouts (seed 0) through `servo.trace_rollout`, the loop's own
    call site: location 0 (the hand carried 0.7 m, arriving at tick 85) and 1 (0.35 m, tick 40)."""
    exp = servo.build("hand", C.Config(), seed=0)
    tick_s = exp.task.wc.config.sim.tick_s
    return exp, tick_s, [servo.trace_rollout(exp, i, "hybrid") for i in (0, 1)]


@pytest.mark.e2e
def test_the_release_comes_at_rest_after_the_final_segment_and_after_the_hand_arrived(hand_traces):
    exp, tick_s, runs = hand_traces
    goal = np.asarray(exp.scenarios.goal_tick)
    for i, (m, tr) in zip((0, 1), runs):
        assert bool(m["released"]), i
        r = int(round(float(m["release_s"]) / tick_s))
        # the hand has arrived and stays: its aim site still from the goal tick on
        assert r >= goal[i] and not bool(m["early_release"]), (i, r, goal[i])
        target = tr.target_m
        assert np.allclose(target[goal[i] :], target[-1], atol=EXACT_M)
        # the start is the pick pose, not above the previous location
        np.testing.assert_allclose(tr.tip_m[0], hand.PICK_M, atol=IK_TOL_M)
        # the running segment at the release was planned with alpha = 1 (its plan: the last
        # plan_now tick before its boundary), and the arm rests
        b = int(np.flatnonzero(tr.boundary[:r])[-1])
        planned = int(np.flatnonzero(tr.plan_now[: b + 1])[-1])
        assert bool(tr.final[planned]), (i, planned)
        assert np.linalg.norm(tr.tip_m[r] - tr.tip_m[r - 1]) < REST_TIP_M
        # the plan's estimate came after the hand's arrival: the segment started after it
        assert b >= goal[i]
        assert np.all(np.isfinite(tr.tip_m))


# --------------------------------------------- convergence at the loop's real call site (Sec. 3.2)


@pytest.mark.e2e
def test_a_rest_on_an_estimate_the_ball_has_left_is_not_convergence():
    """Ball case 1 (seed 0), Kinect-only, at a 1.5 s cycle: the arm rests after an alpha = 1
    segment planned before the ball set off, and the ball arrives (the goal tick) while the
    estimate, 0.3 s late, still trails it by ~20 cm. That rest is not "servoing converged to its
    goal": the action must go on until the arm rests at an estimate that asks for no motion.
    Before the rule, the action ended at the arrival with the tip 206 mm from the ball."""
    cfg = C.replace(C.Config(), {"planner.cycle_s": 1.5})
    exp = servo.build("ball", cfg, repeats=1, seed=0, horizon_s=10.0)
    m, tr = servo.trace_rollout(exp, 1, "kinect_only")
    arrival_s = int(exp.scenarios.goal_tick[1]) * cfg.sim.tick_s
    assert bool(m["ended"]) and bool(m["success"])
    assert float(m["time_to_goal_s"]) > arrival_s + 1.0
    assert float(m["min_distance_m"]) <= M.SUCCESS_TOL_M


AIM_GEO = M.Geometry(
    ball_radius_m=0.04, disc_radius_m=0.05, face_half_x_m=0.1, face_z_m=(-0.1, 0.1), mouth_half_m=(0.03, 0.02)
)


def test_aim_succeeds_on_the_disc_only():
    # 'aim' (Sec. 3.3): the tip at the disc's plane (local y >= -tol) and within its radius in the
    # plane (local x, z). The disc faces -y with identity rotation: 4 cm off centre is on the 5 cm
    # disc, 6 cm is off it; 1 cm in front of the plane is short of the 5 mm tolerance.
    aim, rot, tol = jnp.zeros(3), jnp.eye(3), 0.005
    hit = lambda tip: bool(M.criterion("aim", AIM_GEO, tol, jnp.asarray(tip), aim, aim, rot)[0])  # noqa: E731
    assert (hit([0.04, 0.0, 0.0]), hit([0.0, 0.0, 0.06]), hit([0.0, -0.01, 0.0])) == (True, False, False)


def test_the_gripper_releases_once():
    # release_step: settled and still, and not released before; a second converged rest opens nothing.
    t, f = jnp.array(True), jnp.array(False)
    got = [bool(M.release_step(r, s, st)) for r, s, st in [(f, t, t), (t, t, t), (f, f, t), (f, t, f)]]
    assert got == [True, False, False, False]


# ----------------------------------------------------------------- straw to the mouth (Sec. 3.4)

MOUTH = np.array([0.0, 0.6, 0.8], np.float32)  # the mouth site; GEO's mouth ellipse is 5 cm x 2 cm (x, z)


def test_a_contact_beside_the_mouth_fails_and_a_later_contact_inside_it_is_no_success():
    # 'mouth' (Sec. 3.4): a contact with the face (local y >= -tol, |x| < 10 cm, z in the box) is a
    # success inside the mouth's ellipse and a failure outside it. 8 cm to the side: on the face,
    # (0.08 / 0.05)^2 = 2.56 > 1, outside the mouth; the mouth's centre: inside. The failed attempt
    # has ended the action's chance: the later contact inside the mouth does not make it a success.
    beside = MOUTH + np.array([0.08, 0.0, 0.0], np.float32)
    ok, bad, _, _ = M.criterion("mouth", GEO, TOL_M, jnp.asarray(beside), MOUTH, MOUTH, jnp.asarray(EYE))
    assert (bool(ok), bool(bad)) == (False, True)
    for action_end in M.ACTION_ENDS:
        m = M.init_metrics(10.0)
        m = _tick(m, "mouth", beside, MOUTH, t_s=1.0, action_end=action_end)
        assert bool(m.failed) and not bool(m.success)
        m = _tick(m, "mouth", MOUTH, MOUTH, t_s=1.1, settled=True, action_end=action_end)
        assert bool(m.failed) and not bool(m.success), action_end
        assert float(m.time_to_goal_s) == 10.0  # no successful action's end: the horizon
    # The same contact inside the mouth without the failure before it is a success (the control).
    m = _tick(M.init_metrics(10.0), "mouth", MOUTH, MOUTH, t_s=1.1, settled=True, action_end="contact")
    assert bool(m.success) and not bool(m.failed)
