"""The Eq. 2 IK (hvs_jax.planner.ik) and the workspace reachability map (hvs_jax.planner.reach).

References: MuJoCo C (float64 FK and mj_jacSite of the same model) for the goals and the
Jacobian, and a closed-form UR10 reachability condition worked from the DH numbers of
docs/design.md (`analytic_reachable` below) for the reachability mask. Every jitted function is
a module fixture, so each compiles once (a few s each on 2 cores).
"""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import hvs_jax  # noqa: F401  (must precede any jax import)
from hvs_jax.planner import ik, reach

JAC_TOL = 1e-4  # float32 MJX against float64 MuJoCo C, m/rad and rad/rad
# A natural pose in the UR controller's convention (found with this IK, 0.30 m touch tip):
# tip at the box centre (0, 0, 0.7), tool axis +y, elbow up and behind the tool, EinH
# camera above it. Only a centre to sample around: the tests hold for any tool length.
NATURAL_Q_UR = np.array([2.0020, -2.9150, 1.7771, -2.0037, -2.0020, 3.1416])
N_REACHABLE, N_UNREACHABLE, N_DEGENERATE = 12, 2, 2


def to_qpos(wc, q_ur):
    """UR-convention angles to the model's qpos, wrapped into [-pi, pi) (inside every limit).

    MuJoCo turns a hinge by qpos - qpos0, so a nonzero qpos0 shifts the joint zero; adding it
    keeps the geometry whatever qpos0 the workcell sets. One turn keeps a hinge's pose.
    """
    q = np.asarray(q_ur, np.float64) + wc.mj_model.qpos0[:6]
    return (np.mod(q + np.pi, 2 * np.pi) - np.pi).astype(np.float32)


def c_tip(wc, qs):
    """float64 MuJoCo C tip position (N, 3) and tool axis (N, 3) at float32 joint vectors."""
    m, d = wc.mj_model, mujoco.MjData(wc.mj_model)
    site = wc.ids.tip_site
    ys, axes = [], []
    for q in np.asarray(qs, np.float64).reshape(-1, 6):
        d.qpos[:6] = q
        mujoco.mj_kinematics(m, d)
        ys.append(d.site_xpos[site].copy())
        axes.append(d.site_xmat[site].reshape(3, 3)[:, 2].copy())
    return np.array(ys), np.array(axes)


# ------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def solve_fn(wc):
    """The batched IK with default weights, q_ref = q_init; compiles once per shape."""
    return jax.jit(lambda q0, y, a, w: ik.solve(wc, q0, y, a, w))


@pytest.fixture(scope="module")
def problems(wc):
    """(q_init, y_goal, a_goal, q_goal) of N_REACHABLE + N_UNREACHABLE + N_DEGENERATE goals.

    Reachable: FK of random q within 0.5 rad of the natural pose, solved from 0.25 rad away.
    Unreachable: points 3 m from the shoulder. Degenerate: reachable y*, a* = 0.
    """
    rng = np.random.default_rng(2018)
    n = N_REACHABLE + N_UNREACHABLE + N_DEGENERATE
    q_goal = to_qpos(wc, NATURAL_Q_UR + rng.uniform(-0.5, 0.5, (n, 6)))
    y, a = c_tip(wc, q_goal)
    q_init = (q_goal + rng.uniform(-0.25, 0.25, (n, 6))).astype(np.float32)
    k = N_REACHABLE
    y[k : k + N_UNREACHABLE] = [(3.0, 0.0, 1.47), (0.0, -3.0, 0.5)]
    a[k : k + N_UNREACHABLE] = (0.0, 1.0, 0.0)
    a[k + N_UNREACHABLE :] = 0.0
    return q_init, y.astype(np.float32), a.astype(np.float32), q_goal


@pytest.fixture(scope="module")
def result(solve_fn, problems):
    q_init, y, a, _ = problems
    return jax.tree.map(np.asarray, solve_fn(q_init, y, a, ik.default_weights()))


@pytest.fixture(scope="module")
def reach_default(wc):
    """The default grid (7, 7, 6) with the tool axis along +y; timed, since it must stay cheap."""
    import time

    t0 = time.perf_counter()
    out = reach.reachability(wc)
    out["seconds"] = time.perf_counter() - t0
    return out


# ------------------------------------------------------------------------ IK


def test_jacobian_matches_mujoco_c(wc):
    """The kinematics-only Jacobian (axis x lever arm) is mj_jacSite's, at the tip."""
    rng = np.random.default_rng(7)
    qs = rng.uniform(-np.pi, np.pi, (4, 6)).astype(np.float32)
    fn = jax.jit(jax.vmap(lambda q: ik._pose_and_jacobian(wc, q, wc.ids.tip_site)))
    y, a, jacp, jacr = (np.asarray(x, np.float64) for x in fn(qs))
    m, d = wc.mj_model, mujoco.MjData(wc.mj_model)
    for i, q in enumerate(qs.astype(np.float64)):
        d.qpos[:6] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, wc.ids.tip_site)
        np.testing.assert_allclose(jacp[i], jp[:, :6], atol=JAC_TOL)
        np.testing.assert_allclose(jacr[i], jr[:, :6], atol=JAC_TOL)
        np.testing.assert_allclose(y[i], d.site_xpos[wc.ids.tip_site], atol=1e-5)


def test_converges_on_reachable_goals(wc, result):
    """From 0.25 rad away, every reachable goal within 1 mm and 0.5 deg, status 0, in the limits."""
    s = slice(0, N_REACHABLE)
    assert result.pos_err_m[s].max() <= ik.POS_TOL_M, result.pos_err_m[s]
    assert result.ang_err_rad[s].max() <= ik.ANG_TOL_RAD, np.degrees(result.ang_err_rad[s])
    assert result.converged[s].all()
    assert (result.status[s] == ik.STATUS_CONVERGED).all()
    lo, hi = wc.joint_limits
    assert ((result.q >= lo) & (result.q <= hi)).all()


def test_reported_errors_are_the_true_ones(wc, problems, result):
    """pos_err_m and ang_err_rad agree with MuJoCo C FK at the returned q."""
    _, y_goal, a_goal, _ = problems
    s = slice(0, N_REACHABLE)
    y, a = c_tip(wc, result.q[s])
    np.testing.assert_allclose(result.pos_err_m[s], np.linalg.norm(y - y_goal[s], axis=1), atol=2e-5)
    ang = np.arccos(np.clip(np.sum(a * a_goal[s], axis=1), -1, 1))
    np.testing.assert_allclose(result.ang_err_rad[s], ang, atol=1e-3)  # arccos is coarse near 0


def test_unreachable_goal_is_a_status_not_an_error(wc, result):
    """A point 3 m away: status 2 (stalled), not converged, q finite."""
    s = slice(N_REACHABLE, N_REACHABLE + N_UNREACHABLE)
    assert (result.status[s] == ik.STATUS_STALLED).all(), result.status[s]
    assert not result.converged[s].any()
    assert np.isfinite(result.q[s]).all()
    # The tip reaches at most 1.78 m from the shoulder (see the corner test), so it stays
    # over a metre short of a point 3 m away.
    assert (result.pos_err_m[s] > 1.0).all(), result.pos_err_m[s]


def test_degenerate_approach_gives_no_nan(result):
    """a* = 0 drops the orientation term: finite everything, the position still converges."""
    s = slice(N_REACHABLE + N_UNREACHABLE, None)
    for leaf in jax.tree.leaves(result):
        assert np.isfinite(np.asarray(leaf, np.float64)).all()
    assert (result.ang_err_rad[s] == 0.0).all()
    assert (result.pos_err_m[s] <= ik.POS_TOL_M).all()
    assert (result.status[s] == ik.STATUS_CONVERGED).all()


def test_no_recompile_on_new_values(solve_fn, problems, result):
    """A second call with new values of the same shapes reuses the compiled IK."""
    q_init, y, a, _ = problems
    compiles = []
    listener = lambda event, *_, **__: compiles.append(event) if "compile" in event else None  # noqa: E731
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        before = solve_fn._cache_size()
        w = ik.default_weights(w1_m=2e-3)
        out = solve_fn(q_init + 0.01, y + 0.001, a, w)
        jax.block_until_ready(out)
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert solve_fn._cache_size() == before
    assert not [e for e in compiles if "backend_compile" in e], compiles
    assert np.asarray(out.converged)[:N_REACHABLE].all()


@pytest.mark.parametrize("batch", [(), (1,), (3, 2)])
def test_batch_shapes(wc, batch):
    """Leading batch dims broadcast across q_init, y_goal, a_goal and the weights."""
    rng = np.random.default_rng(len(batch))
    q_goal = to_qpos(wc, NATURAL_Q_UR + rng.uniform(-0.3, 0.3, batch + (6,)))
    y, a = (x.reshape(batch + (3,)).astype(np.float32) for x in c_tip(wc, q_goal))
    q_init = to_qpos(wc, NATURAL_Q_UR)  # (6,): broadcast against the goals
    w = ik.default_weights()
    w = w.replace(c=jnp.broadcast_to(w.c, batch + (6,)))  # batched weights, as a sweep has
    out = jax.jit(lambda q0, y, a, w: ik.solve(wc, q0, y, a, w, iterations=15))(q_init, y, a, w)
    assert out.q.shape == batch + (6,)
    for leaf in (out.pos_err_m, out.ang_err_rad, out.converged, out.status):
        assert leaf.shape == batch
    assert np.asarray(out.converged).all(), np.asarray(out.pos_err_m)


def test_single_problem_is_pure_and_vmappable(wc, problems, result):
    """solve_one under vmap gives what the batched solve gives."""
    q_init, y, a, _ = problems
    w = ik.default_weights()
    one = jax.jit(jax.vmap(lambda q0, yg, ag: ik.solve_one(wc, q0, yg, ag, w)))
    out = one(q_init[:2], y[:2], a[:2])
    np.testing.assert_allclose(np.asarray(out.q), result.q[:2], atol=1e-5)


def test_non_finite_goal_is_a_status(solve_fn, problems):
    """A NaN goal comes back as status 2 with a finite q (same shapes: no recompile)."""
    q_init, y, a, _ = problems
    y = y.copy()
    y[0] = np.nan
    out = jax.tree.map(np.asarray, solve_fn(q_init, y, a, ik.default_weights()))
    assert out.status[0] == ik.STATUS_STALLED and not out.converged[0]
    assert np.isfinite(out.q).all()
    assert out.converged[1:N_REACHABLE].all()  # the other problems are untouched


def test_weights_are_a_pytree():
    w = ik.default_weights()
    leaves, tree = jax.tree.flatten(w)
    assert [x.shape for x in leaves] == [(3,), (3,), (6,)]
    w2 = jax.tree.unflatten(tree, [x * 2 for x in leaves])
    assert isinstance(w2, ik.IKWeights) and float(w2.c[0]) == 2 * float(w.c[0])


# ------------------------------------------------------------------------ reachability

# UR10 numbers (docs/design.md DH and URDF offsets) for the closed-form reachability condition.
D4 = 0.163941  # joints 2-4 axes' offset from the base axis, along those axes
D5 = 0.1157  # wrist_2 -> wrist_3 along the wrist_2 axis
D6 = 0.0922  # wrist_3 axis point -> flange along the tool axis
WRIST1_TO_2 = 0.1149
SHOULDER_H, SHOULDER_Z = 0.220941, 1.6 - 0.1273  # shoulder_lift anchor: along h, height
A2, A3 = 0.612, 0.5723


def tool_m(wc):
    """wrist_3 axis point -> tool tip along the tool axis: d6 plus the tip site's offset (assumed tool)."""
    return D6 + float(wc.mj_model.site_pos[wc.ids.tip_site][2])


def analytic_reachable(points, approach, tool_len):
    """Closed-form: can the touch tip be at each point with the tool axis along `approach`?

    With z6 the tool axis, the wrist_3 point is p3 = tip - tool_len z6. The axes of joints 2-4
    share a horizontal direction h (set by shoulder_pan), and every point from the shoulder
    to the wrist_2 anchor sits D4 along h from the base axis; the wrist_2 axis z5 is normal
    to h (wrist_1 turns about h) and to z6 (wrist_2 turns z6 about z5). So h . p3 = D4 (two
    pans, if |p3_xy| >= D4), z5 = +-(z6 x h) normalised, the wrist_1 anchor is
    p1 = p3 - D5 z5 - WRIST1_TO_2 h, and the planar shoulder-elbow-wrist triangle closes iff
    its distance from the shoulder_lift anchor (normal to h) lies in [A2 - A3, A2 + A3].
    Every joint has a full turn of range (elbow +-pi, the rest +-2 pi), so no limit cuts in.
    Returns (reachable (P,) bool, margin (P,) m: distance to the nearest boundary, signed).
    """
    z6 = np.asarray(approach, float) / np.linalg.norm(approach)
    reachable, margin = [], []
    for tip in np.asarray(points, float):
        p3 = tip - tool_len * z6
        r_xy = math.hypot(p3[0], p3[1])
        best = r_xy - D4
        if r_xy >= D4:
            best = -np.inf
            phi0, dphi = math.atan2(p3[1], p3[0]), math.acos(D4 / r_xy)
            for phi in (phi0 + dphi, phi0 - dphi):
                h = np.array([math.cos(phi), math.sin(phi), 0.0])
                n = np.cross(z6, h)
                for sign in (1.0, -1.0):
                    z5 = sign * n / max(np.linalg.norm(n), 1e-12)
                    p1 = p3 - D5 * z5 - WRIST1_TO_2 * h
                    v = p1 - (SHOULDER_H * h + np.array([0.0, 0.0, SHOULDER_Z]))
                    dist = np.linalg.norm(v - (v @ h) * h)
                    best = max(best, min(dist - (A2 - A3), A2 + A3 - dist, r_xy - D4))
        reachable.append(best >= 0)
        margin.append(best)
    return np.array(reachable), np.array(margin)


def test_reachability_matches_closed_form(wc, reach_default):
    """The IK's reachable mask is the closed-form one, up to the tolerances' band at its edge.

    The IK accepts 1 mm and 0.5 deg, and 0.5 deg of tool axis moves the wrist point by up to
    (tool_len + D5) * 0.5 deg (4.4 mm with the 0.30 m tip): points that close to the edge of
    the exact set may go either way (measured: 4 of 294 just outside it count as reachable,
    at -0.1 and -3.2 mm, the arm stretched straight).
    """
    out = reach_default
    tool_len = tool_m(wc)
    expect, margin = analytic_reachable(out["points"], out["approach"], tool_len)
    band = ik.POS_TOL_M + (tool_len + D5) * ik.ANG_TOL_RAD + 1e-3
    missed = expect & ~out["reachable"] & (margin > band)
    extra = ~expect & out["reachable"] & (margin < -band)
    assert not missed.any(), out["points"][missed]
    assert not extra.any(), out["points"][extra]
    assert (out["reachable"] <= out["reachable_position"]).all()  # the axis only constrains


def test_reachable_fractions(reach_default):
    """The fractions of the (7, 7, 6) grid, measured with 8-32 restarts and 60-100 iterations.

    Measured with the 0.30 m touch tip: 159-160/294 = 0.54 with the tool axis along +y (the
    closed form: 156, the rest within the tolerance band), 278/294 = 0.946 for the position
    alone (with the old 0.208 m tip: 162 and 250). The axis along +y loses the -y half at
    low z (the wrist would have to be 0.39 m further back) and the column x = 0, y = 0.3 to
    0.5 (the wrist_3 point would lie within D4 of the base axis, where no UR wrist can be);
    the position alone loses only the bottom corners, out of reach.
    """
    out = reach_default
    assert out["points"].shape == (7 * 7 * 6, 3)
    assert 0.48 <= out["fraction"] <= 0.60, out["fraction"]
    assert 0.88 <= out["fraction_position"] <= 0.98, out["fraction_position"]
    assert out["seconds"] < 60.0, out["seconds"]


def test_centre_reachable_far_bottom_corner_not(wc, reach_default):
    """Box centre (0, 0, 0.7): reachable with the axis +y. Corner (0.9, 0.9, 0.2): out of reach.

    The corner is sqrt(0.9^2 + 0.9^2 + 1.27^2) = 1.80 m from the shoulder (0, 0, 1.47). The
    tip is the shoulder plus a vector normal to h of length <= A2 + A3, plus D4 h + D5 z5
    (orthogonal, so hypot(D4, D5) long), plus tool_len z6: at most 1.18 + 0.20 + 0.39 = 1.78 m
    from it with the 0.30 m tip (the grid's farthest position-reachable point is 1.59 m).
    """
    out = reach.reachability(wc, points_per_axis=(3, 3, 3), restarts=8)
    pts = out["points"]
    centre = np.flatnonzero(np.all(np.isclose(pts, (0.0, 0.0, 0.7)), axis=1))
    corner = np.flatnonzero(np.all(np.isclose(pts, (0.9, 0.9, 0.2)), axis=1))
    assert out["reachable"][centre].all() and out["reachable_position"][centre].all()
    assert not out["reachable"][corner].any() and not out["reachable_position"][corner].any()
    far = np.linalg.norm(reach_default["points"] - (0.0, 0.0, SHOULDER_Z), axis=1)
    bound = A2 + A3 + math.hypot(D4, D5) + tool_m(wc)
    assert not reach_default["reachable_position"][far > bound].any()
    # The bound alone puts the corner out of reach (a tool over 0.32 m long would not).
    assert np.linalg.norm(np.subtract((0.9, 0.9, 0.2), (0.0, 0.0, SHOULDER_Z))) > bound
