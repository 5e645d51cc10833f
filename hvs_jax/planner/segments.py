"""The plan stage: segment boundaries and planning (paper Sec. 2.3-2.4, Fig. 3; Conclusions 3).

The next segment is planned from the expected end state of the running one (its q*, y*)
with the current estimate s: Eq. 1 (`goal.goal`) -> Eq. 2 (`ik.solve_one`) -> a timed joint
trajectory through waypoints on the tip's straight line (MoveIt's Cartesian path,
`cartesian.plan_segment`), at most one plan per tick.

The paper's timing: "The planner typically takes about 30ms per segment to generate a new
trajectory which typically takes 300ms to execute. [...] planning and execution proceed in
parallel [...] This trajectory is computed given the expected final joint state from the
previous segment [...] A segment finishes when both the planning and execution are
complete." (Sec. 2.4); "The current position based controller limits the servoing cycle to
~1 Hz in practice, when the arm must stop moving before executing a new plan."
(Conclusions 3). The rule, in both modes:

- a plan begins at the first tick at which none is waiting and an estimate exists, i.e.
  on the tick after the running segment started (Fig. 3: planned while it executes, from
  its expected end state), and is ready `planning_s` (~30 ms) later;
- segment k+1 starts at t_{k+1} = max(t_k + T_k, t_plan + planning_s) in `parallel` (Sec.
  2.4's last sentence), and at max(t_k + T_k, t_plan + planning_s, t_k + cycle_s) in
  `stop_and_go` (Conclusions 3: the ~1 Hz cycle the real arm showed).

Segments are rest to rest (`trajectory`), so the arm has stopped at t_k + T_k in both.
Assumed: the ~0.7 s by which the measured cycle exceeds planning and execution is an
overhead of the real controller after each stop (the paper does not say where it goes),
so the plan is made early in the cycle, on the estimate of that tick, as Eq. 1's
s_{k-1} = s(t0) reads; the arm's rest is seen at tick starts (t_k + T_k rounded up to the
tick grid), while planning_s and cycle_s place the start inside a tick: the new segment's
clock starts at -delay, and `trajectory.sample` holds q_start until it reaches 0.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jax.tree_util import register_dataclass

from hvs_jax import batching
from hvs_jax import goal as goal_lib
from hvs_jax.planner import cartesian, ik, trajectory
from hvs_jax.workcell import Workcell

IK_ITERATIONS = 10  # warm-started from the previous plan: converges in <= 10 (tests/test_ik.py)
PLANNING = ("parallel", "stop_and_go")
# A start due within this much of the tick's end waits for the next tick and starts at its
# start (at most this early): sums of tick_s in float32 are off by ~1e-7 s, and without it a
# start due exactly on a tick would fall on either tick by rounding. Far below any modelled time.
START_EPS_S = 1e-4


@register_dataclass
@dataclass(frozen=True)
class PlanState:
    """The planner's memory: the running segment and the one planned to follow it."""

    segment: trajectory.Segment  # the running segment (joint space)
    seg_t_s: jax.Array  # s since the running segment started, at the tick's start
    plan_t_s: jax.Array  # s since the waiting plan began, at the tick's start (when have_next)
    y_goal_m: jax.Array  # (3,) world: y* of the running segment's end, y_k(t0) of the next (Eq. 1)
    a_goal: jax.Array  # (3,) a* of the running segment
    q_next: jax.Array  # (6,) rad: q* of the segment planned to follow
    y_next_m: jax.Array  # (3,) its y*
    a_next: jax.Array  # (3,) its a*
    have_next: jax.Array  # bool: a planned segment is waiting
    final_next: jax.Array  # bool: the waiting segment is Eq. 1's last (alpha = 1 within near_m)
    final_running: jax.Array  # bool: the running segment is Eq. 1's last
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
            plan_t_s=jnp.asarray(0.0),
            y_goal_m=y0_m,
            a_goal=a0,
            q_next=q0,
            y_next_m=y0_m,
            a_next=a0,
            have_next=jnp.array(False),
            final_next=jnp.array(False),
            final_running=jnp.array(False),
            n_segments=jnp.asarray(0, jnp.int32),
        )

    def hold(self, q_rad, y_m, a, tick_span_s) -> PlanState:
        """This state a tick later, at rest at q_rad (tip y_m, axis a), nothing planned, the segments
        counted so far kept: where the position cycle resumes once the velocity law (planner.rate)
        has braked to rest."""
        seg = trajectory.plan_segment(q_rad, q_rad, jnp.ones(6), jnp.ones(6))
        return self.replace(
            segment=seg,
            seg_t_s=jnp.maximum(self.seg_t_s, 0.0) + tick_span_s,
            plan_t_s=self.plan_t_s + tick_span_s,
            y_goal_m=y_m,
            a_goal=a,
            q_next=q_rad,
            y_next_m=y_m,
            a_next=a,
            have_next=jnp.array(False),
            final_next=jnp.array(False),
            final_running=jnp.array(False),
        )

    def at_rest(self) -> jax.Array:
        """The running segment's reference has ended: the arm rests (segments are rest to rest)."""
        return self.seg_t_s >= self.segment.duration_s

    def settled(self) -> jax.Array:
        """The arm rests at the end of Eq. 1's last segment: servoing has converged (Sec. 2.3, "This
        procedure iteratively leads the robot's end-effector to the target point until convergence.
        When the target is less than 2 cm away, the discount used is alpha = 1.0"). At a tick's start."""
        return self.final_running & self.at_rest()


@register_dataclass
@dataclass(frozen=True)
class Planned:
    """This tick's planning outcome."""

    seg_t0_s: jax.Array  # s into the (possibly new) running segment at the tick's start; -delay on a boundary
    plan_now: jax.Array  # bool: a segment was planned this tick
    boundary: jax.Array  # bool: a new segment started this tick
    converged: jax.Array  # bool: the IK of this tick's plan converged (meaningful when plan_now)
    yaw_held: jax.Array  # bool: this tick's plan kept the previous a* (meaningful when plan_now)
    final: jax.Array  # bool: this tick's plan is Eq. 1's last, alpha = 1 within near_m (meaningful when plan_now)


def start_delay_s(planning: str, seg_t_s, n_segments, plan_t_s, planning_s, cycle_s):
    """From this tick's start, how long the waiting plan must still wait to start (>= 0), in s.

    parallel: until its plan is complete, planning_s after it began ("A segment finishes when
    both the planning and execution are complete", Sec. 2.4); stop_and_go: also until cycle_s
    after the running segment started (the ~1 Hz cycle, Conclusions 3), which the first
    segment (n_segments = 0, nothing ran) does not wait for. The arm at rest is tested apart.
    """
    wait = jnp.maximum(jnp.asarray(planning_s, jnp.float32) - plan_t_s, 0.0)
    if planning == "stop_and_go":
        cycle_left = jnp.where(n_segments > 0, jnp.asarray(cycle_s, jnp.float32) - seg_t_s, 0.0)
        wait = jnp.maximum(wait, cycle_left)
    return wait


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
    planning_s,
    cycle_s,
    v_max_rad_s,
    a_max_rad_s2,
    tick_span_s,
    dense: bool = True,
) -> tuple[PlanState, Planned]:
    """The plan stage of one tick (module docstring). path: cartesian | joint, the waypoints'
    line (planner.cartesian); tick_span_s: the execution time this tick adds to the clocks;
    planning_s, cycle_s: planner.planning_s, planner.cycle_s; temperature_m: None, or the
    soft 2 cm rule's (relaxed loop). dense: the IK and the segment are computed for every
    rollout and selected; else, under vmap, only for the rollouts that plan or start a segment
    this tick (`batching.where_needed`, the same values; no reverse-mode derivative)."""
    if planning not in PLANNING:
        raise ValueError(f"unknown planning {planning!r} (known: {', '.join(PLANNING)})")
    at_rest = st.at_rest()
    # Plan whenever no plan waits (Fig. 3): the tick after a segment starts, in both modes.
    plan_now = s_ok & ~st.have_next
    plan_t = jnp.where(plan_now, 0.0, st.plan_t_s)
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

    def solve(q, y, a, w):
        r = ik.solve_one(wc, q, y, a, w, q_ref=q, iterations=IK_ITERATIONS)
        return r.q, r.converged

    # Not planning: the waiting plan stays; `converged` is meaningful only when plan_now.
    q_next, converged = batching.where_needed(
        plan_now, solve, (q_prev, g.y_m, g.a, weights), (st.q_next, jnp.bool_(True)), dense=dense
    )
    y_next = jnp.where(plan_now, g.y_m, st.y_next_m)
    have_next = st.have_next | plan_now
    delay = start_delay_s(planning, st.seg_t_s, st.n_segments, plan_t, planning_s, cycle_s)
    boundary = at_rest & have_next & (delay < tick_span_s - START_EPS_S)
    segment = batching.where_needed(
        boundary,
        lambda q0, q1, v, a, w: cartesian.plan_segment(wc, q0, q1, v, a, w, path),
        (
            st.segment.q_goal,
            q_next,
            jnp.asarray(v_max_rad_s, jnp.float32),
            jnp.asarray(a_max_rad_s2, jnp.float32),
            weights,
        ),
        st.segment,
        dense=dense,
    )
    seg_t = jnp.where(boundary, -delay, st.seg_t_s)
    y_goal = jnp.where(boundary, y_next, st.y_goal_m)
    a_next = jnp.where(plan_now, g.a, st.a_next)
    a_goal = jnp.where(boundary, a_next, st.a_goal)
    final = goal_lib.final_approach(st.y_goal_m, s_m - standoff_m * g.a, goal_params.near_m)
    final_next = jnp.where(plan_now, final, st.final_next)
    new = PlanState(
        segment=segment,
        seg_t_s=seg_t + tick_span_s,
        plan_t_s=plan_t + tick_span_s,
        y_goal_m=y_goal,
        a_goal=a_goal,
        q_next=q_next,
        y_next_m=y_next,
        a_next=a_next,
        have_next=have_next & ~boundary,
        final_next=final_next,
        final_running=jnp.where(boundary, final_next, st.final_running),
        n_segments=st.n_segments + boundary.astype(jnp.int32),
    )
    return new, Planned(
        seg_t0_s=seg_t,
        plan_now=plan_now,
        boundary=boundary,
        converged=converged,
        yaw_held=g.yaw_held,
        final=final,
    )
