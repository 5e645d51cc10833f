"""The servo loop of the paper (Sec. 2.1-2.4) as one `lax.scan` over ticks of one rollout.

Each tick (`sim.tick_s`, one EinH frame) runs five named stages, each a pure function with
its own small state, in the module of its paper section:

  sense    sensing.sense.sense          the five cameras on the true scene, each at its rate,
                                        through its latency; EtoH fusion (Sec. 2.2, 3)
  switch   sensing.master.master_step   EtoH or EinH with hysteresis; the estimate s (Sec. 2.1)
  plan     planner.segments.plan_step   segment boundaries; Eq. 1 -> Eq. 2 -> a timed joint
                                        trajectory, parallel (Fig. 3) or stop-and-go (Concl. 3);
                                        the IK and segment only for the rollouts that plan on
                                        the tick (batching.where_needed)
  execute  physics.execute              MJX physics tracking the 125 Hz reference (or kinematic)
           planner.rate (planning =     the resolved-rate law for the final approach on EinH, beyond
           velocity)                    the paper (Conclusions 3): its reference instead of the segment's
  measure  metrics.measure              the experiment's criterion on the true scene (Sec. 3):
                                        the bulls-eye's endpoint, the gripper's release

Before them the target and the operator's arm move (mocap) and the scene's kinematics are
computed. `rollout(..., trace=True)` also returns a `Trace` per tick.

A Task with `relax` set runs the differentiable relaxation used by `hvs tune`: the Master's
choice becomes a probability (master.switch_soft) that blends the two estimates, the 2 cm
rule of Eq. 1 a sigmoid (goal.discount_soft), the stereo's 30 depth planes a dither of one
plane's width (stereo.dither_depth), and each tick is rematerialised on the backward pass.
Every rollout also accumulates a smooth surrogate of success and time to goal
(`Metrics.soft_success`, `Metrics.soft_time_s`, see `metrics.soft_progress`), hard or relaxed.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jax.tree_util import register_dataclass

from hvs_jax import batching, parallel, physics
from hvs_jax import goal as goal_lib
from hvs_jax import metrics as metrics_lib
from hvs_jax.metrics import INTERNAL_METRICS, SUCCESS_TOL_M, Metrics, soft_progress  # noqa: F401  (loop API)
from hvs_jax.params import LoopParams, default_params, replace_values, with_mode  # noqa: F401  (loop API)
from hvs_jax.planner import ik, rate, segments, trajectory
from hvs_jax.sensing import kinect, master, predict, sense, stereo
from hvs_jax.vec import safe_norm
from hvs_jax.workcell import IDENTITY_QUAT, PARK_Z_M, Workcell


@dataclass(frozen=True)
class Relaxation:
    """Temperatures of the differentiable relaxation (`hvs tune`); static, in metres.

    The defaults are assumed: a few millimetres to a centimetre, the scale of the sensors'
    errors, so the relaxed loop stays close to the hard one while its gradients are not
    zero almost everywhere.
    """

    switch_temperature_m: float = 0.01  # master.switch_soft: sigmoid((margin - hysteresis) / T)
    discount_temperature_m: float = 0.005  # goal.discount_soft: alpha -> 1 over ~T around near_m
    success_temperature_m: float = 0.002  # soft success: sigmoid((tol - soft min distance) / T)
    softmin_temperature_m: float = 0.0002  # soft min over ticks: -T log sum exp(-d_i / T)
    dither_depth: bool = True  # the stereo's depth planes as a dither (stereo.dither_depth)


SOFT_METRICS = Relaxation()  # the soft metrics' temperatures when the loop is hard


@dataclass(frozen=True)
class Task:
    """Static description of one experiment's loop; compared and hashed by value (a jit static arg),
    its Workcell and SensingSetup by identity: Tasks built alike on the same workcell
    (`workcell.load` and `sense.sensing_setup` return one object per set of arguments) are equal
    and share `batched_rollout`'s compiled function.

    Rates, latencies, timing, planning and execution come from the workcell's config
    (static keys); the rest is the experiment's protocol.
    """

    wc: Workcell
    sensing: sense.SensingSetup
    n_ticks: int
    approach: str = "operator"  # operator: a* = [sin g, cos g, 0] (Sec. 2.3); down: a* = -z (Sec. 3.5)
    standoff_m: float = 0.0  # aim point = estimate - standoff * a* (the surface facing the tool)
    criterion: str = "touch"  # touch | aim | mouth | deliver (metrics.CRITERIA)
    success_tol_m: float = SUCCESS_TOL_M
    operator_holds: bool = True  # the operator's arm follows the target
    relax: Relaxation | None = None  # None: the paper's hard rules; set: the relaxation for gradients
    execution: str | None = None  # physics | kinematic; None: planner.execution
    planning: str | None = None  # parallel | stop_and_go | velocity; None: planner.planning
    path: str | None = None  # cartesian | joint; None: planner.path
    action_end: str | None = None  # converged | contact (metrics.ACTION_ENDS); None: experiment.action_end
    prediction: str | None = None  # off | constant_velocity (sensing.predict); None: master.prediction

    def __post_init__(self):
        cfg = self.wc.config.planner
        object.__setattr__(self, "execution", self.execution or cfg.execution)
        object.__setattr__(self, "planning", self.planning or cfg.planning)
        object.__setattr__(self, "path", self.path or cfg.path)
        object.__setattr__(self, "action_end", self.action_end or self.wc.config.experiment.action_end)
        object.__setattr__(self, "prediction", self.prediction or self.wc.config.master.prediction)
        if self.prediction not in predict.PREDICTIONS:
            raise ValueError(f"unknown prediction {self.prediction!r} (known: {', '.join(predict.PREDICTIONS)})")

    @property
    def steps_per_tick(self) -> int:
        """MJX steps per tick (physics.steps_per_tick: tick_s / timestep_s, or the most a tick takes
        when the tick is not a whole number of steps, e.g. 13 for 8 ms)."""
        return physics.steps_per_tick(self.wc.config.sim)

    @property
    def control_every(self) -> int:
        """Physics steps per servo reference update (sim.control_dt_s: 125 Hz, the UR CB3's rate)."""
        sim = self.wc.config.sim
        return int(round(sim.control_dt_s / sim.timestep_s))

    @functools.cached_property
    def schedule(self) -> sense.Schedule:
        return sense.Schedule.from_config(self.wc.config)

    @functools.cached_property
    def geometry(self) -> metrics_lib.Geometry:
        return metrics_lib.Geometry.of(self.wc)


@register_dataclass
@dataclass(frozen=True)
class Scenario:
    """Per-rollout inputs: start pose, target path, noise key."""

    q0: jax.Array  # (6,)
    target_pos_m: jax.Array  # (n_ticks, 3) target body position per tick
    target_quat: jax.Array  # (4,) target body orientation
    key: jax.Array
    goal_tick: jax.Array  # () int: success counts from this tick on (the target has arrived and paused)


@register_dataclass
@dataclass(frozen=True)
class LoopState:
    """The one state pytree carried by the scan: each stage's own state."""

    qpos: jax.Array  # (6,) rad: the arm (execute)
    qvel: jax.Array  # (6,) rad/s
    sense: sense.SenseState
    master: master.MasterState
    predict: predict.PredictState  # the target-motion filter (master.prediction; idle when off)
    plan: segments.PlanState
    rate: rate.RateState  # the velocity law (planning = velocity; idle otherwise)
    metrics: Metrics


@register_dataclass
@dataclass(frozen=True)
class Trace:
    """Per-tick values of one rollout (`rollout(..., trace=True)`; a leading tick axis)."""

    tip_m: jax.Array  # (3,) world: the tool tip, at the tick's start
    target_m: jax.Array  # (3,) world: the target's aim site
    s_m: jax.Array  # (3,) world: the estimate in use (the Master's)
    s_plan_m: jax.Array  # (3,) world: the estimate Eq. 1 got (= s_m unless master.prediction / kalman_all)
    mode: jax.Array  # int32: master.ETOH / EINH
    p_einh: jax.Array  # probability of EinH (relaxed); = mode in the hard loop
    distance_m: jax.Array  # the criterion's distance
    boundary: jax.Array  # bool: a segment started
    plan_now: jax.Array  # bool: a segment was planned this tick
    final: jax.Array  # bool: this tick's plan is Eq. 1's last, alpha = 1 (meaningful when plan_now)
    y_goal_m: jax.Array  # (3,) world: y* of the running segment
    qpos: jax.Array  # (6,) rad, at the tick's start
    etoh_m: jax.Array  # (3,) world: EtoH estimate reaching the Master
    etoh_ok: jax.Array
    einh_m: jax.Array  # (3,) world: EinH estimate reaching the Master
    einh_ok: jax.Array
    # for recordings (hvs_jax.record): the scene's mocap poses and each Kinect's own detection
    # as sensed this tick (before the 5 Hz rate, latency and fusion)
    mocap_pos_m: jax.Array  # (nmocap, 3) world
    mocap_quat: jax.Array  # (nmocap, 4)
    kinect_m: jax.Array  # (4, 3) world
    kinect_ok: jax.Array  # (4,)
    segment: trajectory.Segment  # the running segment
    velocity_law: jax.Array  # bool: the resolved-rate law drove the arm this tick (planning = velocity)


def _operator_mocap(task: Task, mocap, target_pos):
    """Place the operator's forearm behind the held target (+y side) and the upper arm above it."""
    ids = task.wc.ids.operator_mocap
    torso, upper, fore = ids
    if not task.operator_holds:
        return mocap.at[upper, 2].set(PARK_Z_M).at[fore, 2].set(PARK_Z_M)
    hand = target_pos + jnp.array([0.0, 0.05, -0.03])
    elbow = hand + jnp.array([0.0, 0.28, 0.0])
    torso_pos = jnp.array([jnp.clip(target_pos[0], -0.6, 0.6), 1.35, 0.3])
    return mocap.at[fore].set(elbow).at[upper].set(elbow + jnp.array([0.0, 0.0, 0.3])).at[torso].set(torso_pos)


def init_state(task: Task, p: LoopParams, sc: Scenario) -> LoopState:
    wc = task.wc
    q0 = jnp.asarray(sc.q0, jnp.float32)
    y0, a0 = ik.tip_and_axis(wc, q0)  # the planner's own tip kinematics (planner.chain)
    v = p.values
    return LoopState(
        qpos=q0,
        qvel=jnp.zeros(6),
        sense=sense.SenseState.init(task.schedule),
        master=master.MasterState.init(y0),
        predict=predict.PredictState.init(y0),
        plan=segments.PlanState.init(q0, y0, a0, v.arm.max_velocity_rad_s, v.arm.max_acceleration_rad_s2),
        rate=rate.RateState.init(q0, a0),
        metrics=metrics_lib.init_metrics(task.n_ticks * wc.config.sim.tick_s),
    )


def _scene(task: Task, st: LoopState, target_pos, target_quat):
    """The true scene at the tick's start: mocap poses and the world poses they give (hvs_jax.scene)."""
    wc, s = task.wc, task.sensing
    mocap = jnp.asarray(wc.mocap_pos0)
    mocap = mocap.at[s.target.mocap].set(target_pos)
    mocap = _operator_mocap(task, mocap, target_pos)
    mocap_quat = jnp.tile(jnp.array(IDENTITY_QUAT), (wc.mj_model.nmocap, 1)).at[s.target.mocap].set(target_quat)
    return mocap, mocap_quat, sense.scene_kinematics(wc, st.qpos, mocap, mocap_quat)


def tick(task: Task, p: LoopParams, reg: kinect.Registration, he: stereo.HandEye, st: LoopState, xs):
    """One tick: scene, then sense, switch, plan, execute, measure. Returns (state, Trace)."""
    wc, s, relax, v = task.wc, task.sensing, task.relax, p.values
    i, target_pos, target_quat, key, goal_tick = xs
    tick_s = wc.config.sim.tick_s
    mocap, mocap_quat, d = _scene(task, st, target_pos, target_quat)

    sense_st, seen = sense.sense(
        s,
        task.schedule,
        p.kinect,
        p.stereo,
        reg,
        he,
        st.sense,
        d,
        i,
        key,
        dither=relax is not None and relax.dither_depth,
    )
    master_st, have = master.master_step(
        st.master,
        seen.etoh_m,
        seen.etoh_ok,
        seen.etoh_margin_m,
        seen.einh_m,
        seen.einh_ok,
        seen.einh_margin_m,
        v.master.hysteresis_m,
        p.kinect_only,
        None if relax is None else relax.switch_temperature_m,
        v.master.exit_margin_m,
    )
    velocity = task.planning == "velocity"
    position_planning = "stop_and_go" if velocity else task.planning  # velocity: the paper's cycle while far
    predict_st, s_plan, s_now = _predict(task, p, st, master_st, seen, position_planning)
    plan_st, planned = segments.plan_step(
        wc,
        position_planning,
        task.path,
        task.approach,
        task.standoff_m,
        None if relax is None else relax.discount_temperature_m,
        st.plan,
        s_plan,
        master_st.s_ok,
        p.goal,
        p.weights,
        v.goal.yaw_hold_m,
        v.planner.planning_s,
        v.planner.cycle_s,
        v.arm.max_velocity_rad_s,
        v.arm.max_acceleration_rad_s2,
        tick_s,
        dense=relax is not None,  # the relaxed loop is differentiated (hvs tune)
    )
    if velocity:
        qpos, qvel, plan_st, planned, rate_st = _velocity_execute(task, p, st, master_st, s_now, plan_st, planned, i)
    else:
        qpos, qvel = physics.execute_tick(
            wc, plan_st.segment, planned.seg_t0_s, st.qpos, st.qvel, i, task.execution == "kinematic"
        )
        rate_st = st.rate

    # measure, from the true scene at the tick's start
    tip, aim = d.site_xpos[wc.ids.tip_site], d.site_xpos[s.target.aim_site]
    ok, bad, dist, acc = metrics_lib.criterion(
        task.criterion, task.geometry, task.success_tol_m, tip, aim, target_pos, d.xmat[s.target.body].reshape(3, 3)
    )
    m = st.metrics
    at_rest = st.plan.at_rest()  # the arm's reference has ended (tick start)
    settled = st.plan.settled()  # at rest after Eq. 1's last segment: converged (tick start)
    if velocity:  # or the law has held the tip at the aim (planner.rate)
        at_rest = at_rest & ~st.rate.running
        settled = settled | st.rate.settled(_settle_ticks(v.planner.velocity_settle_s, tick_s))
    release = None
    if task.criterion == "deliver":  # one release, at the end of the final approach (Sec. 3.5)
        release = metrics_lib.release_step(m.released, settled)
        ok, bad = metrics_lib.deliver_outcome(ok, release)
    counts = i >= goal_tick
    hard_mode = master_st.mode if relax is None else jnp.int32(0)
    soft = soft_progress(
        m.soft_min_distance_m, m.soft_time_s, dist, counts, task.success_tol_m, tick_s, relax or SOFT_METRICS
    )
    events = metrics_lib.event_code(
        planned.boundary, planned.plan_now, planned.plan_now & planned.yaw_held, seen.etoh_ok, seen.einh_ok, hard_mode
    ) ^ (metrics_lib.ray_code(jnp.where(seen.kinect_fresh, seen.kinects.rays, 0), seen.stereo_rays) << jnp.uint32(6))
    metrics = metrics_lib.measure(
        m,
        ok=ok,
        bad=bad,
        dist_m=dist,
        acc_m=acc,
        counts=counts,
        t_s=i * tick_s,
        n_segments=st.plan.n_segments,
        mode=master_st.mode,
        have=have,
        ik_failed=planned.plan_now & ~planned.converged,
        soft=soft,
        events=events,
        at_rest=at_rest,
        settled=settled,
        endpoint=task.criterion == "aim",
        release=release,
        action_end=task.action_end,
    )

    new = LoopState(
        qpos=qpos,
        qvel=qvel,
        sense=sense_st,
        master=master_st,
        predict=predict_st,
        plan=plan_st,
        rate=rate_st,
        metrics=metrics,
    )
    trace = Trace(
        tip_m=tip,
        target_m=aim,
        s_m=master_st.s_m,
        s_plan_m=s_plan,
        mode=master_st.mode,
        p_einh=master_st.p_einh,
        distance_m=dist,
        boundary=planned.boundary,
        plan_now=planned.plan_now,
        final=planned.final,
        y_goal_m=plan_st.y_goal_m,
        qpos=st.qpos,
        etoh_m=seen.etoh_m,
        etoh_ok=seen.etoh_ok,
        einh_m=seen.einh_m,
        einh_ok=seen.einh_ok,
        mocap_pos_m=mocap,
        mocap_quat=mocap_quat,
        kinect_m=seen.kinects.position_m,
        kinect_ok=seen.kinects.detected,
        segment=plan_st.segment,
        velocity_law=rate_st.running,
    )
    return new, trace


def _predict(task: Task, p: LoopParams, st: LoopState, master_st, seen: sense.Sensed, planning: str):
    """The Kalman filter (sensing.predict) on the estimates, when master.prediction is on or master.fusion is
    kalman_all: (its state, the estimate for Eq. 1, the estimate for now). Off (the paper): the Master's
    estimate for both.

    prediction: the filter takes in the Master's estimate (EtoH or EinH, as it switches) and Eq. 1 gets
    the target predicted for the end of the segment planned now: it starts once the running one has
    ended and its start rule allows, and is assumed to last as long as the running one. kalman_all:
    the filter takes in every EtoH and EinH estimate as it arrives, each with its own noise, and the
    estimate is the filter's (for now; predicted as above when prediction is on too), whatever the
    Master's mode (which still decides the velocity law's take-over).
    """
    kalman_all = task.sensing.fusion == "kalman_all"
    if task.prediction == "off" and not kalman_all:
        return st.predict, master_st.s_m, master_st.s_m
    v, tick_s, sched = p.values, task.wc.config.sim.tick_s, task.schedule
    lat = jnp.array([sched.kinect_delay * tick_s, sched.stereo_delay * tick_s])  # by source: ETOH, EINH
    sig = jnp.stack([seen.etoh_sigma_m, seen.einh_sigma_m])
    if kalman_all:
        zs = jnp.stack([seen.etoh_m, seen.einh_m])
        sources = jnp.array([master.ETOH, master.EINH], jnp.int32)
        fresh = jnp.stack(
            [
                seen.etoh_ok & predict.is_new(st.predict, seen.etoh_m, master.ETOH),
                seen.einh_ok & ~p.kinect_only & predict.is_new(st.predict, seen.einh_m, master.EINH),
            ]
        )
    else:
        source = jnp.where((master_st.mode == master.EINH) & seen.einh_ok, master.EINH, master.ETOH).astype(jnp.int32)
        zs, sources = master_st.s_m[None], source[None]
        fresh = (master_st.s_ok & predict.is_new(st.predict, master_st.s_m, source))[None]
    pst = predict.step(
        st.predict, zs, fresh, sources, lat[sources], sig[sources], tick_s, v.master.prediction_q_m2_s3, not kalman_all
    )
    if task.prediction == "off":
        return pst, pst.p_m, pst.p_m
    seg = st.plan.segment
    remaining = jnp.maximum(seg.duration_s - st.plan.seg_t_s, 0.0)
    wait = segments.start_delay_s(
        planning, st.plan.seg_t_s, st.plan.n_segments, 0.0, v.planner.planning_s, v.planner.cycle_s
    )
    return pst, predict.predicted(pst, jnp.maximum(remaining, wait) + seg.duration_s), pst.p_m


def _settle_ticks(settle_s, tick_s) -> jax.Array:
    """planner.velocity_settle_s in whole ticks (rounded up; 1 s = 10 ticks of 0.1 s)."""
    return jnp.ceil(settle_s / tick_s - 1e-4).astype(jnp.int32)


def _velocity_execute(task: Task, p: LoopParams, st: LoopState, master_st, s_m, plan_st, planned, i):
    """planning = velocity: the execute stage with the resolved-rate law (planner.rate) on EinH.

    The law takes over from the running segment's reference at the tick's first control instant
    (its position and velocity there), steers the tip to Eq. 1's aim point while engaged, brakes to
    rest when not, and then leaves the arm to the position cycle at rest where it stopped
    (`PlanState.hold`): while the law runs, the plan stage's outcome is discarded (no segment
    starts or is counted, no plan is made). s_m: the estimate for now (predicted, with
    master.prediction). Returns (qpos, qvel, plan state, Planned, rate state).
    """
    wc, v = task.wc, p.values
    pl = v.planner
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
    engaged = master_st.s_ok & ((master_st.mode == master.EINH) | (safe_norm(aim - y_cmd) < pl.velocity_switch_m))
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
    held = st.plan.hold(r_next.q_cmd_rad, y_end, a_end, wc.config.sim.tick_s)
    plan_st = jax.tree.map(lambda a, b: jnp.where(running, a, b), held, plan_st)
    planned = dataclasses.replace(planned, boundary=planned.boundary & ~running, plan_now=planned.plan_now & ~running)
    dwell, anchor = rate.dwell_step(r.dwell_ticks, r.anchor_m, y_cmd, st.rate.engaged & engaged, p.goal.near_m)
    rate_st = r_next.replace(a_goal=g.a, running=running, engaged=engaged, dwell_ticks=dwell, anchor_m=anchor)
    return qpos, qvel, plan_st, planned, rate_st


def rollout(task: Task, p: LoopParams, sc: Scenario, trace: bool = False):
    """One rollout of the loop (Sec. 2.1-2.4): its final Metrics, and (trace=True) a Trace per tick.

    p: LoopParams (scalar leaves, SI units); sc: Scenario (q0 (6,) rad, target_pos_m
    (task.n_ticks, 3) world, target_quat (4,), key, goal_tick ()). Pure: vmap over (p, sc)
    for a batch (`batched_rollout`, `run_batch`); the same key gives the same numbers.
    """
    k_reg, k_he, k_ticks = jax.random.split(sc.key, 3)
    reg = kinect.registration(p.kinect, *kinect.registration_noise(k_reg))
    he = stereo.hand_eye(p.stereo, *stereo.hand_eye_noise(k_he))
    ticks = jnp.arange(task.n_ticks)
    keys = jax.random.split(k_ticks, task.n_ticks)
    quats = jnp.broadcast_to(sc.target_quat, (task.n_ticks, 4))
    goal_ticks = jnp.broadcast_to(sc.goal_tick, (task.n_ticks,))
    step = lambda c, x: tick(task, p, reg, he, c, x)  # noqa: E731
    # The carry batched from the first tick (batching.batched_like): vmap batches the tick in one
    # pass, not one more per carry leaf that only a later tick makes batched (~5 s of every
    # compile of the loop on 2 cores).
    state0 = batching.batched_like(init_state(task, p, sc), sc.goal_tick)
    final, tr = jax.lax.scan(step, state0, (ticks, sc.target_pos_m, quats, keys, goal_ticks))
    return (final.metrics, tr) if trace else final.metrics


@functools.lru_cache(maxsize=16)
def batched_rollout(task: Task):
    """jit(vmap(rollout)) over (LoopParams, Scenario) batches; one compiled function per task.

    The plan stage gathers the rollouts that plan on a tick within each device's block of the
    batch (`batching.where_needed`)."""
    return jax.jit(jax.vmap(lambda p, sc: rollout(task, p, sc)))


def cross(params: list[LoopParams], scenarios: Scenario) -> tuple[LoopParams, Scenario]:
    """Every LoopParams of the list on every scenario, as one batch, params-major."""
    n = jax.tree.leaves(scenarios)[0].shape[0]
    p_all = jax.tree.map(lambda *a: jnp.concatenate([jnp.broadcast_to(x, (n,) + jnp.shape(x)) for x in a]), *params)
    return p_all, jax.tree.map(lambda x: jnp.concatenate([x] * len(params)), scenarios)


def run_batch(task: Task, params: LoopParams, scenarios: Scenario, pad_to: int | None = None) -> dict:
    """Rollouts of a batch (leading axis of every leaf), padded and sharded over all devices.

    pad_to fixes the compiled batch size (chunks of a sweep share one shape); returns the
    Metrics fields as numpy arrays of the real batch size.
    """
    n = jax.tree.leaves(scenarios)[0].shape[0]
    size = parallel.padded_size(max(n, pad_to or 0))
    args = parallel.shard_batch(parallel.pad_batch((params, scenarios), size))
    metrics = batched_rollout(task)(*args)
    return {k: parallel.to_host(v)[:n] for k, v in dataclasses.asdict(metrics).items()}
