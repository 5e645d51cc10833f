"""The servo loop of the paper (Sec. 2.1-2.4) as one `lax.scan` over ticks of one rollout.

Per tick (`sim.tick_s`, one EinH frame):
  1. the target and the operator's arm move (mocap), the scene's kinematics are computed;
  2. the stereo senses every tick, the Kinects every `kinect_every` ticks (5 Hz); detections
     reach the Master after their latency (Sec. 3);
  3. the Master picks EtoH or EinH with hysteresis (Sec. 2.1); the estimate s follows it;
  4. at a segment boundary the planner starts the next segment (Fig. 3): in parallel mode
     the segment planned at the previous boundary starts from the expected end state and
     the one after it is planned now from s; in stop-and-go mode the arm waits, then plans
     from s (~1 Hz cycle, Conclusions 3). Planning is Eq. 1 -> Eq. 2 (IK) -> timed
     joint trajectory;
  5. the arm executes the tick: MJX physics tracking the trajectory (or kinematically).
Metrics accumulate in the carry; `rollout(..., trace=True)` also returns per-tick traces.

A Task with `relax` set runs the differentiable relaxation used by `hvs tune`: the Master's
choice becomes a probability (master.switch_soft) that blends the two estimates, the 2 cm
rule of Eq. 1 a sigmoid (goal.discount_soft), the stereo's 30 depth planes a dither of one
plane's width (stereo.dither_depth), and each tick is rematerialised on the backward pass. Every rollout also accumulates a smooth surrogate of success and time to
goal (`Metrics.soft_success`, `Metrics.soft_time_s`, see `soft_progress`), hard or relaxed.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jax.tree_util import register_dataclass

from hvs_jax import goal as goal_lib
from hvs_jax import kinematics, parallel, physics
from hvs_jax.planner import ik, trajectory
from hvs_jax.sensing import fusion, kinect, master, sense, stereo
from hvs_jax.workcell import PARK_Z_M, Workcell

IK_ITERATIONS = 10  # warm-started from the previous plan: converges in <= 10 (tests/test_ik.py)
SUCCESS_TOL_M = 0.005  # paper Sec. 3.2-3.3: within 5 mm of the target's surface
DELIVER_RADIUS_M = 0.03  # assumed: the released item's centre within 3 cm of the palm centre


@register_dataclass
@dataclass(frozen=True)
class LoopParams:
    """Traced parameters of one rollout (a batch of them is a sweep)."""

    goal: goal_lib.GoalParams
    weights: ik.IKWeights
    hysteresis_m: jax.Array
    kinect: kinect.KinectParams
    stereo: stereo.StereoParams
    v_max_rad_s: jax.Array  # (6,)
    a_max_rad_s2: jax.Array  # (6,)
    pause_s: jax.Array  # stop-and-go: wait before each new plan
    yaw_hold_m: jax.Array  # below this horizontal offset s - y, a* keeps its previous yaw
    kinect_only: jax.Array  # bool: the paper's "Kinect only" mode (the Master never picks EinH)

    def replace(self, **kw) -> "LoopParams":
        return dataclasses.replace(self, **kw)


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


@dataclass(frozen=True, eq=False)
class Task:
    """Static description of one experiment's loop; hashed by identity (a jit static arg)."""

    wc: Workcell
    sensing: sense.SensingSetup
    n_ticks: int
    execution: str = "physics"  # physics | kinematic
    planning: str = "parallel"  # parallel | stop_and_go
    approach: str = "operator"  # operator: a* = [sin g, cos g, 0] (Sec. 2.3); down: a* = -z (Sec. 3.5)
    standoff_m: float = 0.0  # aim point = estimate - standoff * a* (the surface facing the tool)
    criterion: str = "touch"  # touch | aim | mouth | deliver
    success_tol_m: float = SUCCESS_TOL_M
    operator_holds: bool = True  # the operator's arm follows the target
    relax: Relaxation | None = None  # None: the paper's hard rules; set: the relaxation for gradients

    @property
    def steps_per_tick(self) -> int:
        sim = self.wc.config.sim
        return int(round(sim.tick_s / sim.timestep_s))

    @property
    def kinect_every(self) -> int:
        cfg = self.wc.config
        return max(1, int(round(1.0 / (cfg.kinect.rate_hz * cfg.sim.tick_s))))

    @property
    def kinect_delay(self) -> int:
        cfg = self.wc.config
        return int(round(cfg.kinect.latency_s / cfg.sim.tick_s))

    @property
    def stereo_delay(self) -> int:
        cfg = self.wc.config
        return int(round(cfg.stereo.latency_s / cfg.sim.tick_s))


def default_params(cfg) -> LoopParams:
    """LoopParams from a Config (paper defaults where the paper gives them)."""
    v, a = trajectory.limits_from_config(cfg)
    pl = cfg.planner
    return LoopParams(
        goal=goal_lib.GoalParams.from_config(cfg, alpha=cfg.goal.alpha, near_m=cfg.goal.near_m),
        weights=ik.default_weights(pl.w1_m, pl.w2_rad, pl.c_rad),
        hysteresis_m=jnp.asarray(cfg.master.hysteresis_m, jnp.float32),
        kinect=kinect.KinectParams.from_config(cfg),
        stereo=stereo.StereoParams.from_config(cfg),
        v_max_rad_s=jnp.asarray(v, jnp.float32),
        a_max_rad_s2=jnp.asarray(a, jnp.float32),
        pause_s=jnp.asarray(pl.stop_and_go_pause_s, jnp.float32),
        # yaw(s - y) is ill-conditioned once the tool is near the target (the offset's direction
        # is noise): hold the last a* there (assumed; the paper does not say what it did).
        yaw_hold_m=jnp.asarray(cfg.goal.yaw_hold_m, jnp.float32),
        kinect_only=jnp.asarray(cfg.master.mode == "kinect_only"),
    )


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
class Metrics:
    """Summary of one rollout, accumulated in the carry."""

    success: jax.Array  # bool: the task criterion held at some tick
    failed: jax.Array  # bool: a wrong contact ended the attempt (mouth: outside the mouth)
    time_to_goal_s: jax.Array  # first success time (n_ticks * tick_s if never)
    iterations: jax.Array  # segments planned up to success
    accuracy_m: jax.Array  # aim criterion: tip to target centre at success
    final_distance_m: jax.Array  # tip to aim point at the last tick
    min_distance_m: jax.Array
    einh_ticks: jax.Array  # ticks spent in EinH
    lost_ticks: jax.Array  # ticks with no valid estimate from the active source
    ik_failures: jax.Array  # plans whose IK did not converge
    # Smooth surrogates (`hvs tune`, `soft_progress`): the soft minimum of the criterion's
    # distance over the counted ticks so far, soft success = sigmoid((tol - it) / T) and the
    # soft time to goal, the sum of tick_s * (1 - soft success) over the ticks.
    soft_min_distance_m: jax.Array
    soft_success: jax.Array
    soft_time_s: jax.Array
    # A checksum of the rollout's discrete path, tick by tick: segment boundaries, plans, the
    # yaw hold, detections, each sensor's count of rays kept on the target (their estimates
    # are means over those rays) and, in the hard loop, the Master's choice (relaxed, it only
    # blends). Equal
    # checksums = the same piece of the piecewise-smooth rollout, where finite differences
    # may be compared with autodiff.
    events: jax.Array


@register_dataclass
@dataclass(frozen=True)
class LoopState:
    """The one state pytree carried by the scan."""

    qpos: jax.Array
    qvel: jax.Array
    segment: trajectory.Segment
    seg_t_s: jax.Array  # time into the current segment
    wait_s: jax.Array  # stop-and-go pause left
    y_goal_m: jax.Array  # y* of the current segment's end: y_k(t0) of the next (Eq. 1)
    q_next: jax.Array  # q* of the segment planned to follow the running one
    y_next_m: jax.Array  # its y*
    a_goal: jax.Array  # a* of the running segment
    a_next: jax.Array  # a* of the planned one
    have_next: jax.Array  # bool: a planned segment is waiting
    mode: jax.Array  # master.ETOH / EINH
    p_einh: jax.Array  # probability of EinH (relaxed Master); = mode in the hard loop
    s_m: jax.Array  # the target estimate in use
    s_ok: jax.Array  # bool: an estimate has been obtained
    kinect_buf: jax.Array  # (delay + 1, 4): [x, y, z, ok] EtoH fused detections in flight
    stereo_buf: jax.Array  # (delay + 1, 4)
    n_segments: jax.Array
    metrics: Metrics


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


def approach_axis(task: Task, p: LoopParams, y_m, s_m, a_prev):
    """(a*, held) (Sec. 2.3): [sin g, cos g, 0], g = yaw(s - y) clipped, or a_prev held when
    s - y is shorter than yaw_hold_m horizontally; -z for delivery (Sec. 3.5)."""
    if task.approach == "down":
        return jnp.array([0.0, 0.0, -1.0]), jnp.array(False)
    a = goal_lib.approach_axis(goal_lib.goal_yaw(y_m, s_m, p.goal.yaw_limit_rad))
    held = jnp.linalg.norm((s_m - y_m)[:2]) < p.yaw_hold_m
    return jnp.where(held, a_prev, a), held


def plan(task: Task, p: LoopParams, y_prev_m, q_prev, a_prev, s_m):
    """Eq. 1 then Eq. 2 for the next segment from s = s_{k-1}, y*_{k-1}, q*_{k-1}.

    Returns y*, a*, q*, whether the IK converged and whether a* held its previous yaw.
    """
    a_star, yaw_held = approach_axis(task, p, y_prev_m, s_m, a_prev)
    aim = s_m - task.standoff_m * a_star
    temperature_m = None if task.relax is None else task.relax.discount_temperature_m
    y_star = goal_lib.goal_position(y_prev_m, aim, p.goal.alpha, p.goal.box_min_m, p.goal.box_max_m, p.goal.near_m,
                                    temperature_m)
    r = ik.solve_one(task.wc, q_prev, y_star, a_star, p.weights, q_ref=q_prev, iterations=IK_ITERATIONS)
    return y_star, a_star, r.q, r.converged, yaw_held


def _criterion(task: Task, d, target_pos, target_rot):
    """(success, failed, distance to the aim point, accuracy) at this tick, from the true scene."""
    wc = task.wc
    tip = d.site_xpos[wc.ids.tip_site]
    spec = task.sensing.target
    aim = d.site_xpos[spec.aim_site]
    dist = jnp.linalg.norm(tip - aim)
    if task.criterion == "touch":  # within 5 mm of the ball's surface (Sec. 3.2)
        r = float(wc.mj_model.geom("ball").size[0])
        ok = jnp.linalg.norm(tip - target_pos) <= r + task.success_tol_m
        return ok, jnp.array(False), jnp.maximum(jnp.linalg.norm(tip - target_pos) - r, 0.0), dist
    local = target_rot.T @ (tip - aim)  # target frame: the disc / face front is at local y = 0, facing -y
    if task.criterion == "aim":  # reached the disc (< 5 mm); accuracy = distance to the centre (Sec. 3.3)
        ok = (local[1] >= -task.success_tol_m) & (jnp.linalg.norm(local[jnp.array([0, 2])]) < 0.075)
        return ok, jnp.array(False), dist, jnp.linalg.norm(local[jnp.array([0, 2])])
    if task.criterion == "mouth":  # contact with the face; success if inside the mouth (Sec. 3.4)
        half = wc.mj_model.geom("mouth").size
        contact = (local[1] >= -task.success_tol_m) & (jnp.abs(local[0]) < 0.1) & (jnp.abs(local[2] + 0.0) < 0.14)
        inside = (local[0] / half[0]) ** 2 + (local[2] / half[2]) ** 2 <= 1.0
        return contact & inside, contact & ~inside, dist, dist
    # deliver: the item released over the palm: the gripper within 3 cm of the palm centre
    # horizontally (the 5 cm cube then lands on the ~9 x 11 cm palm) and 3-18 cm above it (Sec. 3.5).
    above = tip - aim
    ok = (jnp.linalg.norm(above[:2]) < DELIVER_RADIUS_M) & (above[2] > 0.03) & (above[2] < 0.18)
    return ok, jnp.array(False), jnp.linalg.norm(above[:2]), jnp.linalg.norm(above[:2])


INTERNAL_METRICS = ("events",)  # Metrics fields for checks (hvs tune), not for reports
NO_DISTANCE_M = 1e3  # the soft minimum before any counted tick: far beyond any criterion


def soft_progress(soft_min_m, soft_time_s, distance_m, counts, tol_m: float, tick_s: float, relax: Relaxation):
    """One tick of the smooth success and time-to-goal surrogates (Metrics.soft_*).

        m_i = -T_min log(exp(-m_{i-1} / T_min) + exp(-d_i / T_min))  (counted ticks; else m_{i-1})
        success_i = sigmoid((tol - m_i) / T_success),   time_i = time_{i-1} + tick_s (1 - success_i)

    m is a soft minimum of the criterion's distance, below the hard minimum by at most
    T_min log(ticks); success_i rises towards 1 once the tip has come within tol and stays
    there (a hard success is min d <= tol), so hovering near but outside the tolerance does
    not add up to a success. Returns (m_i, success_i, time_i).
    """
    t = relax.softmin_temperature_m
    m = -t * jnp.logaddexp(-soft_min_m / t, -distance_m / t)
    m = jnp.where(counts, m, soft_min_m)
    ok = jax.nn.sigmoid((tol_m - m) / relax.success_temperature_m)
    return m, ok, soft_time_s + tick_s * (1.0 - ok)


def _event_code(*flags) -> jax.Array:
    """The tick's discrete outcomes as the bits of one uint32."""
    return sum((jnp.asarray(f).astype(jnp.uint32) << k) for k, f in enumerate(flags)).astype(jnp.uint32)


def _ray_code(*counts) -> jax.Array:
    """The sensors' kept-ray counts (the discrete part of each estimate) mixed into one uint32."""
    flat = jnp.concatenate([jnp.atleast_1d(c) for c in counts]).astype(jnp.uint32)
    primes = jnp.asarray([1, 131, 17_161, 2_248_091, 4_256_249, 7_368_787, 9_999_991][:flat.shape[0]], jnp.uint32)
    return jnp.sum(flat * primes, dtype=jnp.uint32)


def _push(buf, value):
    """Delay line: append value, return (oldest, new buffer)."""
    buf = jnp.concatenate([buf[1:], value[None]], axis=0)
    return buf[0], buf


def init_state(task: Task, p: LoopParams, sc: Scenario) -> LoopState:
    wc = task.wc
    q0 = jnp.asarray(sc.q0, jnp.float32)
    y0, R0 = kinematics.tip_pose(wc, q0)
    a0 = R0[:, 2]
    seg = trajectory.plan_segment(q0, q0, p.v_max_rad_s, p.a_max_rad_s2)
    n = task.n_ticks * wc.config.sim.tick_s
    z = jnp.zeros
    return LoopState(
        qpos=q0, qvel=z(6), segment=seg, seg_t_s=jnp.asarray(0.0), wait_s=jnp.asarray(0.0),
        y_goal_m=y0, q_next=q0, y_next_m=y0, a_goal=a0, a_next=a0, have_next=jnp.array(False), mode=jnp.asarray(master.ETOH, jnp.int32),
        p_einh=jnp.asarray(0.0),
        s_m=y0, s_ok=jnp.array(False),
        kinect_buf=z((task.kinect_delay + 1, 4)), stereo_buf=z((task.stereo_delay + 1, 4)),
        n_segments=jnp.asarray(0, jnp.int32),
        metrics=Metrics(
            success=jnp.array(False), failed=jnp.array(False), time_to_goal_s=jnp.asarray(n, jnp.float32),
            iterations=jnp.asarray(0, jnp.int32), accuracy_m=jnp.asarray(1.0), final_distance_m=jnp.asarray(1.0),
            min_distance_m=jnp.asarray(10.0), einh_ticks=jnp.asarray(0, jnp.int32),
            lost_ticks=jnp.asarray(0, jnp.int32), ik_failures=jnp.asarray(0, jnp.int32),
            soft_min_distance_m=jnp.asarray(NO_DISTANCE_M), soft_success=jnp.asarray(0.0),
            soft_time_s=jnp.asarray(0.0), events=jnp.asarray(0, jnp.uint32),
        ),
    )


def tick(task: Task, p: LoopParams, reg: kinect.Registration, he: stereo.HandEye, st: LoopState, xs):
    """One tick of the loop: sense, switch, plan at a boundary, execute. Returns (state, trace)."""
    wc, s = task.wc, task.sensing
    i, target_pos, target_quat, key, goal_tick = xs
    t_s = i * wc.config.sim.tick_s
    mocap = jnp.asarray(wc.mocap_pos0)
    mocap = mocap.at[s.target.mocap].set(target_pos)
    mocap = _operator_mocap(task, mocap, target_pos)
    mocap_quat = jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (wc.mj_model.nmocap, 1)).at[s.target.mocap].set(target_quat)
    d = sense.scene_kinematics(wc, st.qpos, mocap, mocap_quat)

    # --- sensing, with rates and latencies (Sec. 3) ---
    k_kin, k_st = jax.random.split(key)
    kin_det = sense.sense_kinects(s, p.kinect, reg, d, k_kin)
    etoh_now, etoh_ok_now = fusion.fuse(kin_det, s.fusion)
    fresh = (i % task.kinect_every) == 0
    kin_entry = jnp.where(fresh, jnp.append(etoh_now, etoh_ok_now.astype(jnp.float32)), st.kinect_buf[-1])
    etoh, kinect_buf = _push(st.kinect_buf, kin_entry)
    st_det = sense.sense_stereo(s, p.stereo, he, d, k_st, dither=task.relax is not None and task.relax.dither_depth)
    einh, stereo_buf = _push(st.stereo_buf, jnp.append(st_det.position_m, st_det.detected.astype(jnp.float32)))
    etoh_ok, einh_ok = etoh[3] > 0.5, einh[3] > 0.5

    # --- the Master (Sec. 2.1) ---
    etoh_margin = sense.einh_margin_m(p.stereo, d, s, etoh[:3])
    einh_margin = sense.einh_margin_m(p.stereo, d, s, einh[:3])
    etoh_margin = jnp.where(etoh_ok, etoh_margin, -1.0)
    s_etoh = jnp.where(etoh_ok, etoh[:3], st.s_m)  # the last estimate when EtoH has none
    if task.relax is None:
        mode = master.switch(st.mode, etoh_margin, einh_ok, einh_margin, p.hysteresis_m, p.kinect_only)
        p_einh = mode.astype(jnp.float32)
        use_einh = (mode == master.EINH) & einh_ok
        s_new = jnp.where(use_einh, einh[:3], s_etoh)
    else:  # relaxed: EinH with probability p_einh, s the blend of the two estimates
        p_einh = master.switch_soft(st.p_einh, etoh_margin, einh_ok.astype(jnp.float32), einh_margin,
                                    p.hysteresis_m, task.relax.switch_temperature_m)
        p_einh = jnp.where(p.kinect_only, 0.0, p_einh)
        mode = jnp.where(p_einh > 0.5, master.EINH, master.ETOH).astype(jnp.int32)
        use_einh = (mode == master.EINH) & einh_ok
        w_einh = jnp.where(einh_ok, p_einh, 0.0)
        s_new = w_einh * einh[:3] + (1.0 - w_einh) * s_etoh
    have = use_einh | etoh_ok
    s_ok = st.s_ok | have

    # --- planning and segment boundaries (Sec. 2.3-2.4, Fig. 3) ---
    # The next segment is planned from the expected end state of the running one (q*, y* of
    # its end) with the current s; one IK per tick at most. Parallel: as soon as a segment
    # starts, the next is planned while it executes. Stop-and-go: only once the arm has
    # stopped and waited `pause_s`.
    at_rest = st.seg_t_s >= st.segment.duration_s
    tick_dt = wc.config.sim.tick_s
    wait_s = jnp.where(at_rest, st.wait_s - tick_dt, st.wait_s)
    # Test the pause left before this tick's decrement, so the arm rests at least pause_s
    # (half a tick of margin against float error in sums of tick_s).
    may_plan = jnp.asarray(True) if task.planning == "parallel" else at_rest & (st.wait_s <= 0.5 * tick_dt)
    plan_now = s_ok & ~st.have_next & may_plan
    y_plan, a_plan, q_plan, conv, yaw_held = plan(task, p, st.y_goal_m, st.segment.q_goal, st.a_goal, s_new)
    q_next = jnp.where(plan_now, q_plan, st.q_next)
    y_next = jnp.where(plan_now, y_plan, st.y_next_m)
    have_next = st.have_next | plan_now
    boundary = at_rest & have_next
    new_seg = trajectory.plan_segment(st.segment.q_goal, q_next, p.v_max_rad_s, p.a_max_rad_s2)
    segment = jax.tree.map(lambda a, b: jnp.where(boundary, a, b), new_seg, st.segment)
    seg_t = jnp.where(boundary, 0.0, st.seg_t_s)
    y_goal = jnp.where(boundary, y_next, st.y_goal_m)
    a_next = jnp.where(plan_now, a_plan, st.a_next)
    a_goal = jnp.where(boundary, a_next, st.a_goal)
    have_next = have_next & ~boundary
    wait_s = jnp.where(boundary, p.pause_s, jnp.maximum(wait_s, 0.0))
    n_segments = st.n_segments + boundary.astype(jnp.int32)

    # --- execution of the tick ---
    dt = wc.config.sim.timestep_s
    if task.execution == "kinematic":
        q_end, _, _ = trajectory.sample(segment, seg_t + task.steps_per_tick * dt)
        qpos, qvel = q_end, jnp.zeros(6)
    else:
        def step(c, j):
            q_ref, _, _ = trajectory.sample(segment, seg_t + (j + 1) * dt)
            return physics.step(wc, c[0], c[1], q_ref), None

        (qpos, qvel), _ = jax.lax.scan(step, (st.qpos, st.qvel), jnp.arange(task.steps_per_tick, dtype=jnp.float32))
    seg_t = seg_t + task.steps_per_tick * dt

    # --- metrics, from the true scene at the tick's start ---
    target_rot = d.xmat[s.target.body].reshape(3, 3)
    ok, bad, dist, acc = _criterion(task, d, target_pos, target_rot)
    m = st.metrics
    counts = i >= goal_tick
    ok, bad = ok & counts, bad & counts
    first = ok & ~m.success & ~m.failed
    hard_mode = mode if task.relax is None else jnp.int32(0)
    soft_min, soft_ok, soft_time = soft_progress(m.soft_min_distance_m, m.soft_time_s, dist, counts,
                                                 task.success_tol_m, tick_dt, task.relax or SOFT_METRICS)
    metrics = Metrics(
        success=m.success | first,
        failed=m.failed | (bad & ~m.success),
        time_to_goal_s=jnp.where(first, t_s, m.time_to_goal_s),
        iterations=jnp.where(first, st.n_segments, m.iterations),
        accuracy_m=jnp.where(first, acc, m.accuracy_m),
        final_distance_m=dist,
        min_distance_m=jnp.minimum(m.min_distance_m, dist),
        einh_ticks=m.einh_ticks + (mode == master.EINH).astype(jnp.int32),
        lost_ticks=m.lost_ticks + (~have).astype(jnp.int32),
        ik_failures=m.ik_failures + (plan_now & ~conv).astype(jnp.int32),
        soft_min_distance_m=soft_min, soft_success=soft_ok, soft_time_s=soft_time,
        events=(m.events * jnp.uint32(1_000_003) ^ _event_code(boundary, plan_now, plan_now & yaw_held, etoh_ok,
                                                               einh_ok, hard_mode)
                ^ (_ray_code(jnp.where(fresh, kin_det.rays, 0), st_det.rays) << jnp.uint32(6))),
    )
    new = LoopState(
        qpos=qpos, qvel=qvel, segment=segment, seg_t_s=seg_t, wait_s=wait_s, y_goal_m=y_goal,
        q_next=q_next, y_next_m=y_next, a_goal=a_goal, a_next=a_next, have_next=have_next, mode=mode, p_einh=p_einh,
        s_m=s_new, s_ok=s_ok,
        kinect_buf=kinect_buf, stereo_buf=stereo_buf, n_segments=n_segments, metrics=metrics,
    )
    trace = {"tip_m": d.site_xpos[wc.ids.tip_site], "target_m": d.site_xpos[s.target.aim_site], "s_m": s_new,
             "mode": mode, "p_einh": p_einh, "distance_m": dist, "boundary": boundary, "y_goal_m": y_goal, "qpos": st.qpos,
             "etoh_m": etoh[:3], "etoh_ok": etoh_ok, "einh_m": einh[:3], "einh_ok": einh_ok,
             # for recordings (hvs_jax.record): the scene's mocap poses, each Kinect's own detection
             # as sensed this tick (before the 5 Hz rate, latency and fusion) and the running
             # segment's fields, flat ("segment.q_goal", ...) so every trace value is an array
             "mocap_pos_m": mocap, "mocap_quat": mocap_quat, "kinect_m": kin_det.position_m,
             "kinect_ok": kin_det.detected,
             **{f"segment.{f.name}": getattr(segment, f.name) for f in dataclasses.fields(segment)}}
    return new, trace


def rollout(task: Task, p: LoopParams, sc: Scenario, trace: bool = False):
    """One rollout: final Metrics (and the per-tick trace if asked). Pure; vmap over (p, sc)."""
    k_reg, k_he, k_ticks = jax.random.split(sc.key, 3)
    reg = kinect.registration(p.kinect, *kinect.registration_noise(k_reg))
    he = stereo.hand_eye(p.stereo, *stereo.hand_eye_noise(k_he))
    ticks = jnp.arange(task.n_ticks)
    keys = jax.random.split(k_ticks, task.n_ticks)
    quats = jnp.broadcast_to(sc.target_quat, (task.n_ticks, 4))
    goal_ticks = jnp.broadcast_to(sc.goal_tick, (task.n_ticks,))
    step = lambda c, x: tick(task, p, reg, he, c, x)  # noqa: E731
    if task.relax is not None:  # gradients: recompute each tick on the way back, keep only the carry
        step = jax.checkpoint(step)
    final, tr = jax.lax.scan(step, init_state(task, p, sc),
                             (ticks, sc.target_pos_m, quats, keys, goal_ticks))
    return (final.metrics, tr) if trace else final.metrics


@functools.lru_cache(maxsize=16)
def batched_rollout(task: Task):
    """jit(vmap(rollout)) over (LoopParams, Scenario) batches; one compiled function per task."""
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
