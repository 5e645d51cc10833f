"""MoveIt's Cartesian path between two planned poses (paper Sec. 2.3).

"We use the ROS MoveIt! Cartesian path planner to minimize the objective function (2) on the
current segment time period (t0, te) with several joint space waypoints (depending on the
distance), obtained by interpolating waypoints between q*_{k-1} and q*_k to increase the
smoothness of the trajectory. The maximum velocity and acceleration are limited." (Sec. 2.3)

A Cartesian path moves the tool tip on the straight line between the two poses: here the
segment's waypoints, at the path fractions f_i of `trajectory.waypoint_fractions`, are

    q_i = argmin_q Eq. 2 with y* = y_{k-1} + f_i (y_k - y_{k-1}),  a* = slerp-like
          normalised lerp of a_{k-1}, a_k,  and the C term around q_ref = the joint lerp,

each warm-started at the joint-space lerp (`trajectory.joint_waypoints`) for
`CARTESIAN_IK_ITERATIONS` Levenberg-Marquardt steps (`ik.solve_one`), where y, a are the
tip and tool axis by forward kinematics at q*_{k-1} and q*_k (equal to y*_{k-1}, y*_k up to
the IK's tolerance), so the end waypoints are the planned joint goals exactly. Timing is
`trajectory.time_segment`'s, under the joint limits. A waypoint whose IK stalls keeps the
best iterate, never worse in Eq. 2 than the lerp it started at.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hvs_jax.planner import ik, trajectory
from hvs_jax.vec import safe_normalize
from hvs_jax.workcell import Workcell

CARTESIAN_IK_ITERATIONS = 4  # from the joint lerp, a few mm off the line: converges in 2-3 (tests/test_cartesian.py)
PATHS = ("cartesian", "joint")


def line_targets(y_start_m, y_goal_m, a_start, a_goal, fractions):
    """Tip targets (F, 3) on the straight line and tool axes (F, 3), at path fractions (F,)."""
    f = fractions[:, None]
    y = y_start_m[None] * (1.0 - f) + y_goal_m[None] * f
    a = safe_normalize(a_start[None] * (1.0 - f) + a_goal[None] * f)
    return y, a


def cartesian_waypoints(wc: Workcell, q_start, q_goal, n, weights: ik.IKWeights, n_max: int = trajectory.N_MAX):
    """Joint waypoints (n_max + 1, 6) whose tips lie on the line between the tips of q_start
    and q_goal (6,); [0] = q_start and [n:] = q_goal exactly."""
    fractions = trajectory.waypoint_fractions(n, n_max)
    guess = trajectory.joint_waypoints(q_start, q_goal, n, n_max)
    (y0, a0), (y1, a1) = ik.tip_and_axis(wc, q_start), ik.tip_and_axis(wc, q_goal)
    y, a = line_targets(y0, y1, a0, a1, fractions)
    solve = lambda q, yy, aa: ik.solve_one(wc, q, yy, aa, weights, q_ref=q, iterations=CARTESIAN_IK_ITERATIONS).q  # noqa: E731
    q = jax.vmap(solve)(guess, y, a)
    inner = ((fractions > 0.0) & (fractions < 1.0))[:, None]
    return jnp.where(inner, q, guess)


def plan_segment(wc: Workcell, q_start, q_goal, v_max, a_max, weights: ik.IKWeights, path: str = "cartesian"):
    """The segment from q*_{k-1} to q*_k (Sec. 2.3) on MoveIt's Cartesian path (`path =
    "cartesian"`) or the joint-space line ("joint", `trajectory.plan_segment`)."""
    if path == "joint":
        return trajectory.plan_segment(q_start, q_goal, v_max, a_max)
    if path != "cartesian":
        raise ValueError(f"unknown path {path!r} (known: {', '.join(PATHS)})")
    q_start, q_goal, v_max, a_max = trajectory.joint_arrays(q_start, q_goal, v_max, a_max)
    n = trajectory.n_intervals(q_start, q_goal)
    return trajectory.time_segment(
        q_start, q_goal, cartesian_waypoints(wc, q_start, q_goal, n, weights), n, v_max, a_max
    )
