"""MoveIt's Cartesian path (paper Sec. 2.3): the tip moves on the straight line between poses."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hvs_jax import kinematics
from hvs_jax.planner import cartesian, ik, trajectory
from hvs_jax.workcell import TOWARD_OPERATOR

LINE_TOL_M = 0.003  # tip off the line between waypoints: chords of a 0.1 rad joint step
JOINT_PATH_OFF_M = 0.01  # the joint-space line bows away by more than this (the test can fail)
SAMPLES = 101
VEL_TOL = 1e-4  # relative: the trapezoid's limit speed is reached exactly


@pytest.fixture(scope="module")
def ends(wc):
    """Two arm poses 35 cm apart with the tool towards the operator, by IK from home."""
    y0, _ = jax.jit(lambda q: kinematics.tip_pose(wc, q))(jnp.asarray(wc.home_q))
    a = jnp.asarray(TOWARD_OPERATOR, jnp.float32)
    solve = jax.jit(lambda q, y: ik.solve_one(wc, q, y, a, iterations=60))  # one compile, not eager ops
    q0 = solve(jnp.asarray(wc.home_q, jnp.float32), y0 + jnp.array([-0.15, -0.05, -0.1]))
    q1 = solve(q0.q, y0 + jnp.array([0.15, -0.1, 0.1]))
    assert bool(q0.converged) and bool(q1.converged)
    return q0.q, q1.q


def _tip_path(wc, seg):
    tips, qd = _tip_path_fn(wc)(seg)
    return np.asarray(tips), np.asarray(qd)


@functools.cache
def _tip_path_fn(wc):
    """The tip's path and the joint velocities at SAMPLES instants of a segment, jitted once per workcell."""

    @jax.jit
    def path(seg):
        t = jnp.linspace(0.0, seg.duration_s, SAMPLES)
        q, qd, _ = jax.vmap(lambda tt: trajectory.sample(seg, tt))(t)
        return jax.vmap(lambda qq: kinematics.tip_pose(wc, qq)[0])(q), qd

    return path


def _off_line_m(tips):
    a, b = tips[0], tips[-1]
    u = (b - a) / np.linalg.norm(b - a)
    rel = tips - a
    return np.linalg.norm(rel - (rel @ u)[:, None] * u, axis=1)


@pytest.fixture(scope="module")
def segs(wc, ends):
    v, a = trajectory.limits_from_config(wc.config)
    w = ik.default_weights(wc.config)
    plan = jax.jit(lambda q0, q1, path: cartesian.plan_segment(wc, q0, q1, v, a, w, path), static_argnums=2)
    return {p: plan(*ends, p) for p in cartesian.PATHS}, v


def test_the_tip_moves_on_the_straight_line(wc, segs):
    s, _ = segs
    off_cart = _off_line_m(_tip_path(wc, s["cartesian"])[0])
    off_joint = _off_line_m(_tip_path(wc, s["joint"])[0])
    assert off_joint.max() > JOINT_PATH_OFF_M  # the check can fail: a joint-space line bows
    assert off_cart.max() < LINE_TOL_M


def test_the_cartesian_segment_keeps_its_ends_and_limits(wc, ends, segs):
    s, v_max = segs
    seg = s["cartesian"]
    W, n = np.asarray(seg.waypoints_rad), int(seg.n_waypoints)
    np.testing.assert_array_equal(W[0], np.asarray(ends[0]))
    np.testing.assert_array_equal(W[n:], np.broadcast_to(np.asarray(ends[1]), W[n:].shape))
    _, qd = _tip_path(wc, seg)
    assert np.all(np.abs(qd) <= np.asarray(v_max) * (1 + VEL_TOL))
    assert np.all(np.isfinite(np.asarray(seg.duration_s))) and float(seg.duration_s) > 0


def test_a_zero_length_cartesian_segment_is_a_value(wc, ends):
    v, a = trajectory.limits_from_config(wc.config)
    seg = cartesian.plan_segment(wc, ends[0], ends[0], v, a, ik.default_weights(wc.config))
    assert float(seg.duration_s) == 0.0
    assert np.all(np.isfinite(np.asarray(seg.waypoints_rad)))


def test_line_targets_by_hand():
    y, a = cartesian.line_targets(
        jnp.zeros(3),
        jnp.array([1.0, 2.0, 0.0]),
        jnp.array([1.0, 0.0, 0.0]),
        jnp.array([0.0, 1.0, 0.0]),
        jnp.array([0.0, 0.5, 1.0]),
    )
    np.testing.assert_allclose(y, [[0, 0, 0], [0.5, 1.0, 0], [1, 2, 0]], atol=1e-7)
    np.testing.assert_allclose(a[1], [np.sqrt(0.5), np.sqrt(0.5), 0], atol=1e-6)
