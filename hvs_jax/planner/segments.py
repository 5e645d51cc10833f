"""The plan stage: segment boundaries and planning (paper Sec. 2.3-2.4, Fig. 3; Conclusions 3).

The next segment is planned from the expected end state of the running one (its q*, y*)
with the current estimate s: Eq. 1 (`goal.goal`) -> Eq. 2 (`ik.solve_one`) -> a timed joint
trajectory through waypoints on the tip's straight line (MoveIt's Cartesian path,
`cartesian.plan_segment`), at most one plan per tick. Parallel (Fig. 3): as soon
as a segment starts, the next is planned while it executes. Stop-and-go (the ~1 Hz cycle
the real arm showed, Conclusions 3): only once the arm has stopped and waited `pause_s`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jax.tree_util import register_dataclass

from hvs_jax import goal as goal_lib
from hvs_jax.planner import cartesian, ik, trajectory
from hvs_jax.workcell import Workcell

IK_ITERATIONS = 10  # warm-started from the previous plan: converges in <= 10 (tests/test_ik.py)
PLANNING = ("parallel", "stop_and_go")


@register_dataclass
@dataclass(frozen=True)
class PlanState:
    """The planner's memory: the running segment and the one planned to follow it."""

    segment: trajectory.Segment  # the running segment (joint space)
    seg_t_s: jax.Array  # time into the running segment
    wait_s: jax.Array  # stop-and-go pause left
    y_goal_m: jax.Array  # (3,) world: y* of the running segment's end, y_k(t0) of the next (Eq. 1)
    a_goal: jax.Array  # (3,) a* of the running segment
    q_next: jax.Array  # (6,) rad: q* of the segment planned to follow
    y_next_m: jax.Array  # (3,) its y*
    a_next: jax.Array  # (3,) its a*
    have_next: jax.Array  # bool: a planned segment is waiting
    n_segments: jax.Array  # int32: segments started

    def replace(self, **kw) -> PlanState:
        return dataclasses.replace(self, **kw)

    @classmethod
    def init(cls, q0, y0_m, a0, v_max_rad_s, a_max_rad_s2) -> PlanState:
        """At rest at q0 (tip y0_m, tool axis a0): a zero-length segment, nothing planned."""
        seg = trajectory.plan_segment(q0, q0, v_max_rad_s, a_max_rad_s2)
        return cls(
            segment=seg,
            seg_t_s=jnp.asarray(0.0),
            wait_s=jnp.asarray(0.0),
            y_goal_m=y0_m,
            a_goal=a0,
            q_next=q0,
            y_next_m=y0_m,
            a_next=a0,
            have_next=jnp.array(False),
            n_segments=jnp.asarray(0, jnp.int32),
        )


@register_dataclass
@dataclass(frozen=True)
class Planned:
    """This tick's planning outcome."""

    seg_t0_s: jax.Array  # time into the (possibly new) running segment at the tick's start
    plan_now: jax.Array  # bool: a segment was planned this tick
    boundary: jax.Array  # bool: a new segment started this tick
    converged: jax.Array  # bool: the IK of this tick's plan converged (meaningful when plan_now)
    yaw_held: jax.Array  # bool: this tick's plan kept the previous a* (meaningful when plan_now)


def plan_step(
    wc: Workcell,
    planning: str,
    path: str,
    approach: str,
    standoff_m: float,
    temperature_m,
    st: PlanState,
    s_m,
    s_ok,
    goal_params: goal_lib.GoalParams,
    weights: ik.IKWeights,
    yaw_hold_m,
    pause_s,
    v_max_rad_s,
    a_max_rad_s2,
    tick_s: float,
    tick_span_s,
) -> tuple[PlanState, Planned]:
    """The plan stage of one tick (module docstring). path: cartesian | joint, the waypoints'
    line (planner.cartesian); tick_span_s: the execution time this tick adds to the segment
    clock; temperature_m: None, or the soft 2 cm rule's (relaxed loop)."""
    if planning not in PLANNING:
        raise ValueError(f"unknown planning {planning!r} (known: {', '.join(PLANNING)})")
    at_rest = st.seg_t_s >= st.segment.duration_s
    wait_s = jnp.where(at_rest, st.wait_s - tick_s, st.wait_s)
    # Test the pause left before this tick's decrement, so the arm rests at least pause_s
    # (half a tick of margin against float error in sums of tick_s).
    may_plan = jnp.asarray(True) if planning == "parallel" else at_rest & (st.wait_s <= 0.5 * tick_s)
    plan_now = s_ok & ~st.have_next & may_plan
    g = goal_lib.goal(
        st.y_goal_m,
        s_m,
        goal_params,
        temperature_m,
        a_prev=st.a_goal,
        yaw_hold_m=yaw_hold_m,
        standoff_m=standoff_m,
        approach=approach,
    )
    q_prev = st.segment.q_goal
    r = ik.solve_one(wc, q_prev, g.y_m, g.a, weights, q_ref=q_prev, iterations=IK_ITERATIONS)
    q_next = jnp.where(plan_now, r.q, st.q_next)
    y_next = jnp.where(plan_now, g.y_m, st.y_next_m)
    have_next = st.have_next | plan_now
    boundary = at_rest & have_next
    new_seg = cartesian.plan_segment(wc, st.segment.q_goal, q_next, v_max_rad_s, a_max_rad_s2, weights, path)
    segment = jax.tree.map(lambda a, b: jnp.where(boundary, a, b), new_seg, st.segment)
    seg_t = jnp.where(boundary, 0.0, st.seg_t_s)
    y_goal = jnp.where(boundary, y_next, st.y_goal_m)
    a_next = jnp.where(plan_now, g.a, st.a_next)
    a_goal = jnp.where(boundary, a_next, st.a_goal)
    new = PlanState(
        segment=segment,
        seg_t_s=seg_t + tick_span_s,
        wait_s=jnp.where(boundary, pause_s, jnp.maximum(wait_s, 0.0)),
        y_goal_m=y_goal,
        a_goal=a_goal,
        q_next=q_next,
        y_next_m=y_next,
        a_next=a_next,
        have_next=have_next & ~boundary,
        n_segments=st.n_segments + boundary.astype(jnp.int32),
    )
    return new, Planned(
        seg_t0_s=seg_t, plan_now=plan_now, boundary=boundary, converged=r.converged, yaw_held=g.yaw_held
    )
