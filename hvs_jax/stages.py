"""The loop's stages (paper Sec. 2.1-2.4, 3), each in one signature:

    new_state, out = stage(task, p, state, inputs)

task: the static `loop.Task` (shapes, rates, protocol); p: the traced `params.LoopParams`;
state: the stage's own part of `loop.LoopState`; inputs: what earlier stages of the tick
produced (a small pytree named for the stage). Each stage unpacks (task, p) into the
arguments of its rules, the pure functions of the paper's equations in the module of their
section (sensing.sense, sensing.master, sensing.predict, planner.segments, physics,
planner.rate, metrics), and runs under `jax.named_scope` of its name, so a profile or an HLO
dump shows the cycle. `loop.tick` composes them in the paper's order:

  sense -> switch -> predict -> plan -> execute -> measure

A new stage is one function here of that shape, a field in `loop.LoopState` for its state,
and one line in `loop.tick`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from jax.tree_util import register_dataclass

from hvs_jax import goal as goal_lib
from hvs_jax import metrics as metrics_lib
from hvs_jax import physics, scene
from hvs_jax.params import LoopParams
from hvs_jax.planner import ik, rate, segments
from hvs_jax.sensing import kinect, stereo
from hvs_jax.sensing import master as master_lib
from hvs_jax.sensing import predict as predict_lib
from hvs_jax.sensing import sense as sense_lib
from hvs_jax.vec import safe_norm

if TYPE_CHECKING:  # loop imports this module; the Task type is only annotated here
    from hvs_jax.loop import Task


@register_dataclass
@dataclass(frozen=True)
class TickInputs:
    """The scan's per-tick inputs (a leading tick axis in `loop.rollout`)."""

    tick: jax.Array  # int32: the tick's index i; its start is at i * sim.tick_s
    target_pos_m: jax.Array  # (3,) world: the target body's position
    target_quat: jax.Array  # (4,) the target body's orientation
    key: jax.Array  # this tick's noise key
    goal_tick: jax.Array  # int32: success counts from this tick on


@register_dataclass
@dataclass(frozen=True)
class Calibration:
    """The calibration errors of one rollout, drawn once (Sec. 2.1): each Kinect's registration
    and the stereo's hand-eye."""

    registration: kinect.Registration
    hand_eye: stereo.HandEye


def calibration(p: LoopParams, k_registration: jax.Array, k_hand_eye: jax.Array) -> Calibration:
    """The rollout's registration and hand-eye errors, each from its own key (common random numbers)."""
    return Calibration(
        registration=kinect.registration(p.kinect, *kinect.registration_noise(k_registration)),
        hand_eye=stereo.hand_eye(p.stereo, *stereo.hand_eye_noise(k_hand_eye)),
    )


@register_dataclass
@dataclass(frozen=True)
class World:
    """The true scene at the tick's start: mocap poses and the world poses they give."""

    mocap_pos_m: jax.Array  # (nmocap, 3) world
    mocap_quat: jax.Array  # (nmocap, 4)
    pose: scene.ScenePose  # bodies, sites and cameras (hvs_jax.scene)


@register_dataclass
@dataclass(frozen=True)
class SenseInputs:
    world: World
    calibration: Calibration
    tick: jax.Array  # int32
    key: jax.Array


@register_dataclass
@dataclass(frozen=True)
class Estimate:
    """The estimate the planner and the velocity law use this tick (the predict stage's output)."""

    s_plan_m: jax.Array  # (3,) world: the estimate Eq. 1 gets (predicted to the segment's end when on)
    s_now_m: jax.Array  # (3,) world: the estimate for now (with prediction: planner.velocity_lead_s ahead)
    s_ok: jax.Array  # bool: the Master has an estimate


@register_dataclass
@dataclass(frozen=True)
class PredictInputs:
    plan: segments.PlanState  # the plan at the tick's start (the running segment)
    master: master_lib.MasterState  # this tick's switch
    seen: sense_lib.Sensed


@register_dataclass
@dataclass(frozen=True)
class Arm:
    """The execute stage's state: the arm and the velocity law (planning = velocity)."""

    qpos: jax.Array  # (6,) rad
    qvel: jax.Array  # (6,) rad/s
    rate: rate.RateState


@register_dataclass
@dataclass(frozen=True)
class ExecuteInputs:
    plan_before: segments.PlanState  # the plan at the tick's start
    plan: segments.PlanState  # after this tick's plan stage
    planned: segments.Planned
    master: master_lib.MasterState
    estimate: Estimate
    tick: jax.Array  # int32


@register_dataclass
@dataclass(frozen=True)
class Executed:
    """The plan as executed: the velocity law, while it runs, discards the plan stage's outcome."""

    plan: segments.PlanState
    planned: segments.Planned


@register_dataclass
@dataclass(frozen=True)
class MeasureInputs:
    world: World
    tick_inputs: TickInputs  # this tick's inputs
    plan_before: segments.PlanState  # the plan at the tick's start
    rate_before: rate.RateState  # the velocity law at the tick's start
    master: master_lib.MasterState
    have: jax.Array  # bool: the Master has a valid estimate this tick
    seen: sense_lib.Sensed
    planned: segments.Planned


@register_dataclass
@dataclass(frozen=True)
class Measured:
    tip_m: jax.Array  # (3,) world: the tool tip at the tick's start
    aim_m: jax.Array  # (3,) world: the target's aim site
    distance_m: jax.Array  # the criterion's distance


@dataclass(frozen=True)
class Relaxation:
    """Temperatures of the differentiable relaxation (`hvs tune`); static, in metres.

    The defaults are assumed: a few millimetres to a centimetre, the scale of the sensors'
    errors, so the relaxed loop stays close to the hard one while its gradients are not
    zero almost everywhere.
    """

    switch_temperature_m: float = 0.01  # sensing.master.switch_soft: sigmoid((margin - hysteresis) / T)
    discount_temperature_m: float = 0.005  # goal.discount_soft: alpha -> 1 over ~T around near_m
    success_temperature_m: float = 0.002  # soft success: sigmoid((tol - soft min distance) / T)
    softmin_temperature_m: float = 0.0002  # soft min over ticks: -T log sum exp(-d_i / T)
    dither_depth: bool = True  # the stereo's depth planes as a dither (stereo.dither_depth)


SOFT_METRICS = Relaxation()  # the soft metrics' temperatures when the loop is hard


def _temperature(task: Task, name: str):
    return None if task.relax is None else getattr(task.relax, name)


def position_planning(task: Task) -> str:
    """The position cycle's planning: planner.planning, or stop_and_go under planning = velocity
    (the paper's cycle while the law is not engaged)."""
    return "stop_and_go" if task.planning == "velocity" else task.planning


def sense(
    task: Task, p: LoopParams, state: sense_lib.SenseState, inputs: SenseInputs
) -> tuple[sense_lib.SenseState, sense_lib.Sensed]:
    """The five cameras on the true scene, each at its rate, through its latency; EtoH fusion
    (Sec. 2.2, 3; sensing.sense.sense)."""
    with jax.named_scope("sense"):
        cal = inputs.calibration
        return sense_lib.sense(
            task.sensing,
            task.schedule,
            p.kinect,
            p.stereo,
            cal.registration,
            cal.hand_eye,
            state,
            inputs.world.pose,
            inputs.tick,
            inputs.key,
            dither=task.relax is not None and task.relax.dither_depth,
        )


def switch(task: Task, p: LoopParams, state: master_lib.MasterState, inputs: sense_lib.Sensed):
    """EtoH or EinH with hysteresis, and the estimate s (Sec. 2.1; sensing.master.master_step).
    Returns (MasterState, have: a valid estimate this tick)."""
    with jax.named_scope("switch"):
        m = p.values.master
        return master_lib.master_step(
            state,
            inputs.etoh_m,
            inputs.etoh_ok,
            inputs.etoh_margin_m,
            inputs.einh_m,
            inputs.einh_ok,
            inputs.einh_margin_m,
            m.hysteresis_m,
            p.kinect_only,
            _temperature(task, "switch_temperature_m"),
            m.exit_margin_m,
        )


def predict(
    task: Task, p: LoopParams, state: predict_lib.PredictState, inputs: PredictInputs
) -> tuple[predict_lib.PredictState, Estimate]:
    """The Kalman filter (sensing.predict) on the estimates, when master.prediction is on or
    master.fusion is kalman_all; off (the paper), the Master's estimate for both uses.

    prediction: the filter takes in the Master's estimate (EtoH or EinH, as it switches) and Eq. 1 gets
    the target predicted for the end of the segment planned now: it starts once the running one has
    ended and its start rule allows, and is assumed to last as long as the running one; the velocity
    law gets it planner.velocity_lead_s past the tick's start (0: now). kalman_all:
    the filter takes in every EtoH and EinH estimate as it arrives, each with its own noise, and the
    estimate is the filter's (for now; predicted as above when prediction is on too), whatever the
    Master's mode (which still decides the velocity law's take-over).
    """
    with jax.named_scope("predict"):
        master_st, seen = inputs.master, inputs.seen
        kalman_all = task.sensing.fusion == "kalman_all"
        if task.prediction == "off" and not kalman_all:
            return state, Estimate(s_plan_m=master_st.s_m, s_now_m=master_st.s_m, s_ok=master_st.s_ok)
        v, tick_s, sched = p.values, task.wc.config.sim.tick_s, task.schedule
        lat = jnp.array([sched.kinect_delay * tick_s, sched.stereo_delay * tick_s])  # by source: ETOH, EINH
        sig = jnp.stack([seen.etoh_sigma_m, seen.einh_sigma_m])
        if kalman_all:
            zs = jnp.stack([seen.etoh_m, seen.einh_m])
            sources = jnp.array([master_lib.ETOH, master_lib.EINH], jnp.int32)
            fresh = jnp.stack(
                [
                    seen.etoh_ok & predict_lib.is_new(state, seen.etoh_m, master_lib.ETOH),
                    seen.einh_ok & ~p.kinect_only & predict_lib.is_new(state, seen.einh_m, master_lib.EINH),
                ]
            )
        else:
            einh = (master_st.mode == master_lib.EINH) & seen.einh_ok
            source = jnp.where(einh, master_lib.EINH, master_lib.ETOH).astype(jnp.int32)
            zs, sources = master_st.s_m[None], source[None]
            fresh = (master_st.s_ok & predict_lib.is_new(state, master_st.s_m, source))[None]
        pst = predict_lib.step(
            state, zs, fresh, sources, lat[sources], sig[sources], tick_s, v.master.prediction_q_m2_s3, not kalman_all
        )
        if task.prediction == "off":
            return pst, Estimate(s_plan_m=pst.p_m, s_now_m=pst.p_m, s_ok=master_st.s_ok)
        plan, pl = inputs.plan, v.planner
        seg = plan.segment
        remaining = jnp.maximum(seg.duration_s - plan.seg_t_s, 0.0)
        wait = segments.start_delay_s(
            position_planning(task), plan.seg_t_s, plan.n_segments, 0.0, pl.planning_s, pl.cycle_s
        )
        s_plan = predict_lib.predicted(pst, jnp.maximum(remaining, wait) + seg.duration_s)
        s_now = predict_lib.predicted(pst, pl.velocity_lead_s)  # the velocity law's aim, led (0: now)
        return pst, Estimate(s_plan_m=s_plan, s_now_m=s_now, s_ok=master_st.s_ok)


def plan(
    task: Task, p: LoopParams, state: segments.PlanState, inputs: Estimate
) -> tuple[segments.PlanState, segments.Planned]:
    """Segment boundaries; Eq. 1 -> Eq. 2 -> a timed joint trajectory, parallel (Fig. 3) or
    stop-and-go (Concl. 3) (planner.segments.plan_step)."""
    with jax.named_scope("plan"):
        v = p.values
        return segments.plan_step(
            task.wc,
            position_planning(task),
            task.path,
            task.approach,
            task.standoff_m,
            _temperature(task, "discount_temperature_m"),
            state,
            inputs.s_plan_m,
            inputs.s_ok,
            p.goal,
            p.weights,
            v.goal.yaw_hold_m,
            v.planner.planning_s,
            v.planner.cycle_s,
            v.arm.max_velocity_rad_s,
            v.arm.max_acceleration_rad_s2,
            task.wc.config.sim.tick_s,
            dense=task.relax is not None,  # the relaxed loop is differentiated (hvs tune)
        )


def execute(task: Task, p: LoopParams, state: Arm, inputs: ExecuteInputs) -> tuple[Arm, Executed]:
    """MJX physics (or kinematic) tracking the running segment's 125 Hz reference (physics), or,
    with planning = velocity, the resolved-rate law's reference while it runs (`_velocity_law`)."""
    with jax.named_scope("execute"):
        if task.planning == "velocity":
            return _velocity_law(task, p, state, inputs)
        qpos, qvel = physics.execute_tick(
            task.wc,
            inputs.plan.segment,
            inputs.planned.seg_t0_s,
            state.qpos,
            state.qvel,
            inputs.tick,
            task.execution == "kinematic",
        )
        return Arm(qpos=qpos, qvel=qvel, rate=state.rate), Executed(plan=inputs.plan, planned=inputs.planned)


def settle_ticks(settle_s, tick_s) -> jax.Array:
    """planner.velocity_settle_s in whole ticks (rounded up; 1 s = 10 ticks of 0.1 s)."""
    return jnp.ceil(settle_s / tick_s - 1e-4).astype(jnp.int32)


def _velocity_law(task: Task, p: LoopParams, st: Arm, x: ExecuteInputs) -> tuple[Arm, Executed]:
    """planning = velocity: the execute stage with the resolved-rate law (planner.rate) on EinH.

    The law takes over from the running segment's reference at the tick's first control instant
    (its position and velocity there), steers the tip to Eq. 1's aim point while engaged, brakes to
    rest when not, and then leaves the arm to the position cycle at rest where it stopped
    (`PlanState.hold`): while the law runs, the plan stage's outcome is discarded (no segment
    starts or is counted, no plan is made). The estimate for now is used (predicted, with
    master.prediction).
    """
    wc, v = task.wc, p.values
    pl = v.planner
    plan_st, planned, master_st, s_m, i = x.plan, x.planned, x.master, x.estimate.s_now_m, x.tick
    seg_q, seg_qd, c0 = rate.segment_reference(plan_st.segment, planned.seg_t0_s, wc.config.sim, i)
    r = st.rate
    r = r.replace(
        q_cmd_rad=jnp.where(r.running, r.q_cmd_rad, seg_q[0]),
        qd_cmd_rad_s=jnp.where(r.running, r.qd_cmd_rad_s, seg_qd[0]),
        a_goal=jnp.where(r.running, r.a_goal, plan_st.a_goal),
    )
    y_cmd, _ = ik.tip_and_axis(wc, r.q_cmd_rad)
    g = goal_lib.goal(
        y_cmd,
        s_m,
        p.goal,
        a_prev=r.a_goal,
        yaw_hold_m=v.goal.yaw_hold_m,
        standoff_m=task.standoff_m,
        approach=task.approach,
    )
    aim = s_m - task.standoff_m * g.a
    engaged = master_st.s_ok & ((master_st.mode == master_lib.EINH) | (safe_norm(aim - y_cmd) < pl.velocity_switch_m))
    running = engaged | (st.rate.running & rate.moving(r))
    law, _, r_next = rate.tick_reference(
        wc,
        r,
        aim,
        g.a,
        engaged,
        i,
        pl.velocity_gain_1_s,
        pl.velocity_damping_m,
        v.arm.max_velocity_rad_s,
        v.arm.max_acceleration_rad_s2,
    )
    refs = jnp.where(running, law, seg_q)
    qpos, qvel = physics.execute_held(wc, refs, c0, st.qpos, st.qvel, i, task.execution == "kinematic")
    y_end, a_end = ik.tip_and_axis(wc, r_next.q_cmd_rad)
    held = x.plan_before.hold(r_next.q_cmd_rad, y_end, a_end, wc.config.sim.tick_s)
    plan_st = jax.tree.map(lambda a, b: jnp.where(running, a, b), held, plan_st)
    planned = dataclasses.replace(planned, boundary=planned.boundary & ~running, plan_now=planned.plan_now & ~running)
    tracking = task.velocity_converged == "tracking"  # the dwell about the moving aim, not a point
    anchor_in = aim if tracking else r.anchor_m
    dwell, anchor = rate.dwell_step(r.dwell_ticks, anchor_in, y_cmd, st.rate.engaged & engaged, p.goal.near_m)
    rate_st = r_next.replace(a_goal=g.a, running=running, engaged=engaged, dwell_ticks=dwell, anchor_m=anchor)
    return Arm(qpos=qpos, qvel=qvel, rate=rate_st), Executed(plan=plan_st, planned=planned)


def measure(
    task: Task, p: LoopParams, state: metrics_lib.Metrics, inputs: MeasureInputs
) -> tuple[metrics_lib.Metrics, Measured]:
    """The experiment's criterion on the true scene at the tick's start (Sec. 3): success, time
    to goal, iterations, the bulls-eye's endpoint and the gripper's release (metrics). The
    release is the controller's decision (`metrics.release_step`): settled, and the Master's
    estimate now still within goal.near_m of the settled segment's end; the item's landing is
    judged from the true scene (the carried cube's centre, `metrics.lands_on_palm`)."""
    with jax.named_scope("measure"):
        wc, s, relax, v = task.wc, task.sensing, task.relax, p.values
        tick_s = wc.config.sim.tick_s
        d, i, planned, seen, master_st = (
            inputs.world.pose,
            inputs.tick_inputs.tick,
            inputs.planned,
            inputs.seen,
            inputs.master,
        )
        tip, aim = d.site_xpos[wc.ids.tip_site], d.site_xpos[s.target.aim_site]
        deliver = task.criterion == "deliver"
        item = d.geom_xpos[wc.mj_model.geom("carried_item").id] if deliver else None  # the gripper's cube
        ok, bad, dist, acc = metrics_lib.criterion(
            task.criterion,
            task.geometry,
            task.success_tol_m,
            tip,
            aim,
            inputs.tick_inputs.target_pos_m,
            d.xmat[s.target.body].reshape(3, 3),
            item_m=item,
        )
        plan_before = inputs.plan_before
        # Converged (Sec. 2.3, "until convergence"; Sec. 3.2, "until servoing converged to its
        # goal"): at rest after Eq. 1's last segment, and the estimate now still asks for no
        # motion: from it, Eq. 1 would plan another final (alpha = 1) segment, its aim point within
        # goal.near_m of the settled segment's end. A rest on an estimate the target has since left
        # is not convergence.
        aim_now = master_st.s_m - task.standoff_m * plan_before.a_goal
        still = master_st.s_ok & goal_lib.final_approach(plan_before.y_goal_m, aim_now, p.goal.near_m)
        settled = plan_before.settled() & still
        if task.planning == "velocity":  # or the law has held the tip at the aim (planner.rate)
            law_settled = inputs.rate_before.settled(settle_ticks(v.planner.velocity_settle_s, tick_s))
            settled = settled | law_settled
            if task.velocity_converged == "tracking":  # converged on the moving aim: it needs no
                still = still | law_settled  # agreement with a rest point (there is none on a moving palm)
        release, near_centre = None, False
        if deliver:  # one release, once servoing has converged on the hand (at rest, or tracked: above)
            release = metrics_lib.release_step(state.released, settled, still)
            ok, bad = metrics_lib.deliver_outcome(ok, release)
            near_centre = metrics_lib.within_radius(tip, aim)
        counts = i >= inputs.tick_inputs.goal_tick
        hard_mode = master_st.mode if relax is None else jnp.int32(0)
        soft = metrics_lib.soft_progress(
            state.soft_min_distance_m,
            state.soft_time_s,
            dist,
            counts,
            task.success_tol_m,
            tick_s,
            relax or SOFT_METRICS,
        )
        flags = metrics_lib.event_code(
            planned.boundary,
            planned.plan_now,
            planned.plan_now & planned.yaw_held,
            seen.etoh_ok,
            seen.einh_ok,
            hard_mode,
        )
        rays = metrics_lib.ray_code(jnp.where(seen.kinect_fresh, seen.kinects.rays, 0), seen.stereo_rays)
        events = flags ^ (rays << jnp.uint32(6))
        new = metrics_lib.measure(
            state,
            ok=ok,
            bad=bad,
            dist_m=dist,
            acc_m=acc,
            counts=counts,
            t_s=i * tick_s,
            n_segments=inputs.plan_before.n_segments,
            mode=master_st.mode,
            have=inputs.have,
            ik_failed=planned.plan_now & ~planned.converged,
            soft=soft,
            events=events,
            settled=settled,
            endpoint=task.criterion == "aim",
            release=release,
            near_centre=near_centre,
            action_end=task.action_end,
        )
        return new, Measured(tip_m=tip, aim_m=aim, distance_m=dist)


STAGES = (sense, switch, predict, plan, execute, measure)  # in the tick's order (loop.tick)
