"""The final approach by velocity: a resolved-rate law on the tool tip (beyond the paper, Conclusions 3).

"The current position based controller limits the servoing cycle to ~1 Hz in practice, when
the arm must stop moving before executing a new plan. We are working towards implementing a
velocity based controller for the final approach to target, which will allow continuous
operation." (Conclusions 3). `planner.planning = "velocity"` is that controller
(docs/beyond.md): the paper's stop-and-go position cycle while the Master is on EtoH, and
once it is on EinH (or the estimate lies within `planner.velocity_switch_m` of the tip), at
every 125 Hz control instant c (period dt = sim.control_dt_s) on the commanded joints q_c:

    e_c   = [aim - y(q_c);  a(q_c) x a*]                       tip error (m), axis error (rad)
    dq_c  = J^T (J J^T + lambda^2 I)^-1 e_c                    damped least squares, J = J(q_c) (6, 6)
    qd*_c = K dq_c  scaled by min(1, v_j / |K dq_j|, b_j / |K dq_j|)
            b_j = a_j dt (sqrt(1/4 + 2 |dq_j| / (a_j dt^2)) - 1/2)
    qd_c  = qd_{c-1} + r (qd*_c - qd_{c-1}),  r = min(1, min_j a_j dt / |qd*_j - qd_{c-1,j}|)
    q_{c+1} = q_c + qd_c dt

K = planner.velocity_gain_1_s, lambda = planner.velocity_damping_m; v_j, a_j the UR10's joint
velocity and acceleration limits (arm.*): the velocity scale keeps the direction, b_j is the
braking cap (the fastest speed from which steps of dt, slowing by a_j dt each, stop within
|dq_j|: the discrete form of sqrt(2 a d), so the law never asks for a speed it cannot stop
from), and the acceleration limit blends towards qd* as fast as every joint allows. aim and a*
are Eq. 1's: aim = s - standoff a*, a* = [sin g*, cos g*, 0] from yaw(s - y) (`goal.goal`).

The estimate's age: s is a world-frame position of the target (the EinH pose comes from the
arm's joint state at capture, Sec. 2.1), and y(q_c) is the commanded tip now, so the arm's own
motion since the frame was taken is not in the error; only the target's motion since capture
is (prediction: not yet modelled). The law runs on the commanded joint state, as a UR servo
stream does; the servos' tracking lag is outside it. Hence the stability bound of the linear
law (limits inactive, lambda -> 0, J J^+ = I): e_{c+1} = (1 - K dt) e_c, monotone for
K dt < 1, a decaying oscillation for 1 < K dt < 2, unstable beyond (held to a limit cycle by
the limits); at 125 Hz, K < 125 1/s converges without oscillation (tests/test_rate.py).

When EinH is lost (and the estimate is beyond the switch distance) the law brakes to rest at
its acceleration limits, and the position cycle resumes from the joints where it stopped
(`segments.PlanState.hold`). Converged (`RateState.settled`, `dwell_step`): the law's analogue
of the position cycle's "at rest after Eq. 1's last segment": engaged, the commanded tip has
stayed within goal.near_m (Eq. 1's 2 cm) of where it was planner.velocity_settle_s ago. The law
keeps following the estimate meanwhile: each EinH frame's error is a few cm, so no one frame is
the goal, and the gain averages them over ~1 / K; the tip is still while the target is.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jax.tree_util import register_dataclass
from jax.typing import ArrayLike

from hvs_jax.config import SimConfig
from hvs_jax.planner import ik, trajectory
from hvs_jax.timegrid import grid
from hvs_jax.vec import safe_norm, solve_spd
from hvs_jax.workcell import Workcell

_TINY = 1e-12


@register_dataclass
@dataclass(frozen=True)
class RateState:
    """The velocity law's memory between ticks."""

    q_cmd_rad: jax.Array  # (6,) commanded joints at the next control instant
    qd_cmd_rad_s: jax.Array  # (6,) commanded joint velocity over the last control period
    a_goal: jax.Array  # (3,) a* of the last update (its yaw is held near the target, goal.goal)
    running: jax.Array  # bool: the law drives the arm (engaged, or braking to rest)
    engaged: jax.Array  # bool: the law steers to the estimate (EinH, or within the switch distance)
    dwell_ticks: jax.Array  # int32: tick starts, engaged throughout, with the tip within near_m of anchor_m
    anchor_m: jax.Array  # (3,) world: the commanded tip where the current dwell began (tracking: the law's aim)

    def replace(self, **kw) -> RateState:
        return dataclasses.replace(self, **kw)

    @classmethod
    def init(cls, q0: jax.Array, a0: jax.Array) -> RateState:
        """At rest, disengaged, commanding q0 (6,) [rad], with a* = a0 (3,) (unit, world)."""
        return cls(
            q_cmd_rad=q0,
            qd_cmd_rad_s=jnp.zeros(6),
            a_goal=a0,
            running=jnp.array(False),
            engaged=jnp.array(False),
            dwell_ticks=jnp.asarray(0, jnp.int32),
            anchor_m=jnp.zeros(3),
        )

    def settled(self, settle_ticks: ArrayLike) -> jax.Array:
        """Converged at a tick's start: engaged, the tip still (within near_m) for settle_ticks (`dwell_step`)."""
        return self.engaged & (self.dwell_ticks >= settle_ticks)


def dwell_step(
    dwell_ticks: jax.Array, anchor_m: jax.Array, y_m: jax.Array, engaged: ArrayLike, near_m: ArrayLike
) -> tuple[jax.Array, jax.Array]:
    """The stillness clock (`RateState.settled`): (dwell_ticks + 1, anchor) while engaged and the
    commanded tip y_m (3,) [m] is within near_m [m] of the anchor (3,) [m]; else (0, y_m), the dwell
    starting anew. dwell_ticks: int32 ticks. With planner.velocity_converged = "tracking" the caller
    passes the law's aim as the anchor each tick, so the clock counts ticks the tip follows it."""
    still = engaged & (safe_norm(y_m - anchor_m) < near_m)
    return jnp.where(still, dwell_ticks + 1, 0).astype(jnp.int32), jnp.where(still, anchor_m, y_m)


def tip_error(
    wc: Workcell, q: jax.Array, aim_m: jax.Array, a_star: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """e = [aim - y(q); a(q) x a*] (6,), the tip y (3,) [m] and the task Jacobian J (6, 6) at q (6,)
    [rad]; aim_m (3,) [m], a_star (3,) unit, world."""
    y, a, jac_p, jac_r = ik.pose_and_jacobian(wc, q)
    e = jnp.concatenate([aim_m - y, jnp.cross(a, a_star)])
    return e, y, jnp.concatenate([jac_p, jac_r])


def dls_step(jac: jax.Array, e: jax.Array, damping_m: ArrayLike) -> jax.Array:
    """dq = J^T (J J^T + lambda^2 I)^-1 e (6,) [rad]: the damped least-squares joint step for task error
    e (6,) and Jacobian J (6, 6) (`tip_error`), lambda = damping_m."""
    A = jac @ jac.T + jnp.square(damping_m) * jnp.eye(6)
    return jac.T @ solve_spd(A, e)


def limit_velocity(
    qd_prev: jax.Array, dq: jax.Array, gain_1_s: ArrayLike, v_max: ArrayLike, a_max: ArrayLike, dt_s: ArrayLike
) -> jax.Array:
    """The commanded joint velocity (6,) [rad/s]: qd* = K dq within the velocity limit and the braking cap
    (module docstring), both by one scale (the direction kept), then reached from qd_prev at most
    a dt per joint (one scale r of the change). NaN-free at dq = 0 and qd* = qd_prev. qd_prev (6,)
    [rad/s], dq (6,) [rad], gain_1_s K [1/s], v_max (6,) [rad/s], a_max (6,) [rad/s^2], dt_s [s]."""
    qd_star = gain_1_s * dq
    speed = jnp.abs(qd_star)
    a_dt = a_max * dt_s
    brake = a_dt * (jnp.sqrt(0.25 + 2.0 * jnp.abs(dq) / (a_dt * dt_s)) - 0.5)
    cap = jnp.minimum(v_max, brake)
    scale = jnp.min(jnp.where(speed > cap, cap / jnp.maximum(speed, _TINY), 1.0))
    qd_star = scale * qd_star
    change = qd_star - qd_prev
    step = jnp.abs(change)
    r = jnp.min(jnp.where(step > a_max * dt_s, a_max * dt_s / jnp.maximum(step, _TINY), 1.0))
    return qd_prev + r * change


def control_step(
    wc: Workcell,
    q: jax.Array,
    qd_prev: jax.Array,
    aim_m: jax.Array,
    a_star: jax.Array,
    engaged: ArrayLike,
    gain_1_s: ArrayLike,
    damping_m: ArrayLike,
    v_max: ArrayLike,
    a_max: ArrayLike,
    dt_s: ArrayLike,
) -> tuple[jax.Array, jax.Array]:
    """One 125 Hz update of the law (module docstring): (q_next [rad], qd [rad/s]) (6,) each. Not
    engaged: brake to rest (qd* = 0) at the acceleration limits. Units as `tip_error`, `dls_step` and
    `limit_velocity`."""
    e, _, jac = tip_error(wc, q, aim_m, a_star)
    dq = jnp.where(engaged, dls_step(jac, e, damping_m), 0.0)
    qd = limit_velocity(qd_prev, dq, gain_1_s, v_max, a_max, dt_s)
    return q + qd * dt_s, qd


def control_instants(sim: SimConfig, tick: ArrayLike) -> tuple[jax.Array, jax.Array, int]:
    """The 125 Hz instants in tick `tick` (int) on the rollout's grid (`timegrid.grid`): the first's
    index c0 (int32), how many fall inside the tick (int32), and the most any tick has (static)."""
    _, _, ctrl, span = grid(sim)
    t0 = jnp.asarray(tick, jnp.int32) * span
    first = -(-t0 // ctrl)
    end = -(-(t0 + span) // ctrl)
    return first, end - first, -(-span // ctrl)


def tick_reference(
    wc: Workcell,
    st: RateState,
    aim_m: jax.Array,
    a_star: jax.Array,
    engaged: ArrayLike,
    tick: ArrayLike,
    gain_1_s: ArrayLike,
    damping_m: ArrayLike,
    v_max: ArrayLike,
    a_max: ArrayLike,
) -> tuple[jax.Array, jax.Array, RateState]:
    """The law over tick `tick`: the references for the control periods that overlap the tick,
    (K + 1, 6) rad, [k] the one sent for the period ending at instant c0 + k (`physics.execute_held`),
    its index c0, and the state after the tick's updates (q_cmd at the next tick's first instant)."""
    sim = wc.config.sim
    dt = sim.control_dt_s
    c0, count, n_max = control_instants(sim, tick)

    def one(c, k):
        q, qd = c
        q_new, qd_new = control_step(wc, q, qd, aim_m, a_star, engaged, gain_1_s, damping_m, v_max, a_max, dt)
        live = k < count
        q, qd = jnp.where(live, q_new, q), jnp.where(live, qd_new, qd)
        return (q, qd), q

    (q, qd), qs = jax.lax.scan(one, (st.q_cmd_rad, st.qd_cmd_rad_s), jnp.arange(n_max))
    refs = jnp.concatenate([st.q_cmd_rad[None], qs])
    return refs, c0, st.replace(q_cmd_rad=q, qd_cmd_rad_s=qd)


def segment_reference(
    segment: trajectory.Segment, seg_t0_s: ArrayLike, sim: SimConfig, tick: ArrayLike
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """A segment's references for the control periods that overlap tick `tick`, as `tick_reference`
    gives the law's: [k] the segment at instant c0 + k (seg_t0_s: s into it at the tick's start).
    Returns q (K + 1, 6) [rad], qd (K + 1, 6) [rad/s] and c0 (int32)."""
    quantum, _, ctrl, span = grid(sim)
    c0, _, n_max = control_instants(sim, tick)
    t = seg_t0_s + ((c0 + jnp.arange(n_max + 1)) * ctrl - jnp.asarray(tick, jnp.int32) * span) * quantum
    q, qd, _ = trajectory.sample(segment, t)
    return q, qd, c0


def moving(st: RateState) -> jax.Array:
    """bool: the law's commanded velocity is not yet zero (braking after it disengaged)."""
    return jnp.any(st.qd_cmd_rad_s != 0.0)
