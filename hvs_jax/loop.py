"""The servo loop of the paper (Sec. 2.1-2.4) as one `lax.scan` over ticks of one rollout.

Each tick (`sim.tick_s`, one EinH frame) runs six stages, each
`new_state, out = stage(task, p, state, inputs)` in hvs_jax.stages, calling the rules of the
module of its paper section:

  sense    sensing.sense.sense          the five cameras on the true scene, each at its rate,
                                        through its latency; EtoH fusion (Sec. 2.2, 3)
  switch   sensing.master.master_step   EtoH or EinH with hysteresis; the estimate s (Sec. 2.1)
  predict  sensing.predict              the target-motion filter, beyond the paper (off by default)
  plan     planner.segments.plan_step   segment boundaries; Eq. 1 -> Eq. 2 -> a timed joint
                                        trajectory, parallel (Fig. 3) or stop-and-go (Concl. 3);
                                        the IK and segment only for the rollouts that plan on
                                        the tick (batching.where_needed)
  execute  physics.execute_tick         MJX physics tracking the 125 Hz reference (or kinematic)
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

from hvs_jax import batching, parallel, physics, progress, stages
from hvs_jax import metrics as metrics_lib
from hvs_jax.metrics import INTERNAL_METRICS, SUCCESS_TOL_M, Metrics, soft_progress  # noqa: F401  (loop API)
from hvs_jax.params import LoopParams, default_params, replace_values, with_mode  # noqa: F401  (loop API)
from hvs_jax.planner import ik, rate, segments, trajectory
from hvs_jax.sensing import master, predict, sense
from hvs_jax.stages import SOFT_METRICS, Relaxation  # noqa: F401  (loop API)
from hvs_jax.workcell import IDENTITY_QUAT, PARK_Z_M, Workcell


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
    velocity_converged: str | None = None  # still | tracking (planning = velocity); None: planner.velocity_converged

    def __post_init__(self):
        cfg = self.wc.config.planner
        object.__setattr__(self, "execution", self.execution or cfg.execution)
        object.__setattr__(self, "planning", self.planning or cfg.planning)
        object.__setattr__(self, "path", self.path or cfg.path)
        object.__setattr__(self, "action_end", self.action_end or self.wc.config.experiment.action_end)
        object.__setattr__(self, "prediction", self.prediction or self.wc.config.master.prediction)
        object.__setattr__(self, "velocity_converged", self.velocity_converged or cfg.velocity_converged)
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


def _world(task: Task, qpos, x: stages.TickInputs) -> stages.World:
    """The true scene at the tick's start: the target and the operator's arm placed (mocap), and
    the world poses they and the arm's joints give (hvs_jax.scene)."""
    wc, s = task.wc, task.sensing
    mocap = jnp.asarray(wc.mocap_pos0)
    mocap = mocap.at[s.target.mocap].set(x.target_pos_m)
    mocap = _operator_mocap(task, mocap, x.target_pos_m)
    mocap_quat = jnp.tile(jnp.array(IDENTITY_QUAT), (wc.mj_model.nmocap, 1)).at[s.target.mocap].set(x.target_quat)
    return stages.World(mocap, mocap_quat, sense.scene_kinematics(wc, qpos, mocap, mocap_quat))


def tick(task: Task, p: LoopParams, cal: stages.Calibration, st: LoopState, x: stages.TickInputs):
    """One tick of the paper's cycle (Sec. 2.1-2.4): the world, then sense, switch, predict, plan,
    execute, measure, each `new_state, out = stage(task, p, state, inputs)` (hvs_jax.stages).
    Returns (state, Trace)."""
    world = _world(task, st.qpos, x)
    sense_st, seen = stages.sense(task, p, st.sense, stages.SenseInputs(world, cal, x.tick, x.key))
    master_st, have = stages.switch(task, p, st.master, seen)
    predict_st, est = stages.predict(task, p, st.predict, stages.PredictInputs(st.plan, master_st, seen))
    plan_st, planned = stages.plan(task, p, st.plan, est)
    arm, done = stages.execute(
        task,
        p,
        stages.Arm(st.qpos, st.qvel, st.rate),
        stages.ExecuteInputs(st.plan, plan_st, planned, master_st, est, x.tick),
    )
    metrics, measured = stages.measure(
        task, p, st.metrics, stages.MeasureInputs(world, x, st.plan, st.rate, master_st, have, seen, done.planned)
    )
    new = LoopState(
        qpos=arm.qpos,
        qvel=arm.qvel,
        sense=sense_st,
        master=master_st,
        predict=predict_st,
        plan=done.plan,
        rate=arm.rate,
        metrics=metrics,
    )
    return new, _trace(st, world, seen, master_st, est, done, arm, measured)


def _trace(st: LoopState, world, seen, master_st, est, done, arm, measured) -> Trace:
    """The tick's Trace from its stages' outputs."""
    return Trace(
        tip_m=measured.tip_m,
        target_m=measured.aim_m,
        s_m=master_st.s_m,
        s_plan_m=est.s_plan_m,
        mode=master_st.mode,
        p_einh=master_st.p_einh,
        distance_m=measured.distance_m,
        boundary=done.planned.boundary,
        plan_now=done.planned.plan_now,
        final=done.planned.final,
        y_goal_m=done.plan.y_goal_m,
        qpos=st.qpos,
        etoh_m=seen.etoh_m,
        etoh_ok=seen.etoh_ok,
        einh_m=seen.einh_m,
        einh_ok=seen.einh_ok,
        mocap_pos_m=world.mocap_pos_m,
        mocap_quat=world.mocap_quat,
        kinect_m=seen.kinects.position_m,
        kinect_ok=seen.kinects.detected,
        segment=done.plan.segment,
        velocity_law=arm.rate.running,
    )


def tick_inputs(task: Task, sc: Scenario, key: jax.Array) -> stages.TickInputs:
    """The scan's inputs for every tick of `sc` (a leading tick axis), each tick's noise key split from `key`."""
    ticks, keys = jnp.arange(task.n_ticks), jax.random.split(key, task.n_ticks)
    return stages.TickInputs(
        tick=ticks,
        target_pos_m=sc.target_pos_m,
        target_quat=jnp.broadcast_to(sc.target_quat, (task.n_ticks, 4)),
        key=keys,
        goal_tick=jnp.broadcast_to(sc.goal_tick, (task.n_ticks,)),
    )


def rollout(task: Task, p: LoopParams, sc: Scenario, trace: bool = False):
    """One rollout of the loop (Sec. 2.1-2.4): its final Metrics, and (trace=True) a Trace per tick.

    p: LoopParams (scalar leaves, SI units); sc: Scenario (q0 (6,) rad, target_pos_m
    (task.n_ticks, 3) world, target_quat (4,), key, goal_tick ()). Pure: vmap over (p, sc)
    for a batch (`batched_rollout`, `run_batch`); the same key gives the same numbers.
    """
    k_reg, k_he, k_ticks = jax.random.split(sc.key, 3)
    cal = stages.calibration(p, k_reg, k_he)
    xs = tick_inputs(task, sc, k_ticks)
    step = lambda c, x: tick(task, p, cal, c, x)  # noqa: E731
    # The carry batched from the first tick (batching.batched_like): vmap batches the tick in one
    # pass, not one more per carry leaf that only a later tick makes batched (~5 s of every
    # compile of the loop on 2 cores).
    state0 = batching.batched_like(init_state(task, p, sc), sc.goal_tick)
    final, tr = jax.lax.scan(step, state0, xs)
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
    Metrics fields as numpy arrays of the real batch size, as the loop carries them: a rollout
    that never succeeded has the horizon as its time to goal (a censored time, what the tuner's
    objective takes). `results.rollout_rows` and `load_results` give the analysis view, where a
    value that is not defined is None / NaN.
    """
    n = jax.tree.leaves(scenarios)[0].shape[0]
    size = parallel.padded_size(max(n, pad_to or 0))
    args = parallel.shard_batch(parallel.pad_batch((params, scenarios), size))
    fn = batched_rollout(task)
    what = f"{n} rollouts of {task.n_ticks * task.wc.config.sim.tick_s:g} s"
    if fn._cache_size() == 0:  # this process has not compiled the loop for this task yet
        what = f"compiling the loop for {size} rollouts (cached on disk after the first run), then {what}"
    with progress.working(f"  {what}"):
        metrics = fn(*args)
        return {k: parallel.to_host(v)[:n] for k, v in dataclasses.asdict(metrics).items()}
