"""Execution of joint references in MJX: position servos, implicitfast, fixed timestep.

The physics state carried between steps is (qpos, qvel) only; every other `mjx.Data`
field is recomputed by `mjx.step`, so XLA drops what the state does not need (camera and
geom poses) from the physics path. Mocap poses (targets, operator) do not act on the arm.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from mujoco import mjx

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
