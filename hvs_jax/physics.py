"""Execution of joint references in MJX: position servos, implicitfast, fixed timestep.

The physics state carried between steps is (qpos, qvel) only; every other `mjx.Data`
field is recomputed by `mjx.step`, so XLA drops what the state does not need (camera and
geom poses) from the physics path. Mocap poses (targets, operator) do not act on the arm.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from mujoco import mjx

from hvs_jax.planner import trajectory
from hvs_jax.workcell import Workcell


def step(wc: Workcell, qpos: jax.Array, qvel: jax.Array, q_ref: jax.Array):
    """One physics step of one arm: the servos track `q_ref` (6,) [rad]; returns (qpos, qvel)."""
    m = wc.mjx_model
    d = mjx.make_data(m).replace(qpos=qpos, qvel=qvel, ctrl=q_ref)
    d = mjx.step(m, d)
    return d.qpos, d.qvel


def rollout(wc: Workcell, qpos0: jax.Array, q_ref: jax.Array):
    """Batched open-loop rollout: qpos0 (B, 6), q_ref (T, B, 6) -> final (qpos, qvel), each (B, 6)."""
    vstep = jax.vmap(lambda qp, qv, u: step(wc, qp, qv, u))

    def body(carry, u):
        return vstep(*carry, u), None

    (qpos, qvel), _ = jax.lax.scan(body, (qpos0, jnp.zeros_like(qpos0)), q_ref)
    return qpos, qvel


def execute(
    wc: Workcell,
    segment: trajectory.Segment,
    seg_t0_s,
    qpos,
    qvel,
    steps: int,
    control_every: int = 1,
    step0=0,
    kinematic: bool = False,
):
    """The execute stage: `steps` physics steps of the servos tracking `segment` from time seg_t0_s into it.

    The reference changes on the controller's grid, every `control_every` physics steps
    (sim.control_dt_s: the UR CB3's 125 Hz servo rate), and is held in between; each
    control period sends the reference at its end. step0: the rollout's physics step at
    the tick's start (the grid is the rollout's, not the tick's). `kinematic`: the arm lands
    exactly on the reference at the tick's end, at rest. Returns (qpos, qvel) (6,) each.
    """
    dt = wc.config.sim.timestep_s
    if kinematic:
        q_end, _, _ = trajectory.sample(segment, seg_t0_s + steps * dt)
        return q_end, jnp.zeros(6)

    def step_j(c, j):
        if control_every == 1:
            t_ref = seg_t0_s + (j + 1) * dt
        else:  # held since the last control instant; the value of the period's end
            n = step0 + j
            t_ref = seg_t0_s + ((jnp.floor(n / control_every) + 1.0) * control_every - step0) * dt
        q_ref, _, _ = trajectory.sample(segment, t_ref)
        return step(wc, c[0], c[1], q_ref), None

    (qpos, qvel), _ = jax.lax.scan(step_j, (qpos, qvel), jnp.arange(steps, dtype=jnp.float32))
    return qpos, qvel
