"""MJX execution against MuJoCo C, and the servos tracking a joint reference."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from hvs_jax import parallel, physics

STEPS = 150  # 0.3 s at 2 ms
MJX_VS_C_TOL_RAD = 1e-3  # float32 MJX against float64 C over 150 implicit steps
TRACK_TOL_RAD = 0.01  # servo steady-state error after 0.3 s for a 0.1 rad step


@pytest.fixture(scope="module")
def rolled(wc):
    rng = np.random.default_rng(1)
    batch = parallel.padded_size(4)
    q0 = np.broadcast_to(wc.home_q, (batch, 6)).astype(np.float32)
    target = (q0 + rng.uniform(-0.1, 0.1, (batch, 6))).astype(np.float32)
    q_ref = np.broadcast_to(target, (STEPS, batch, 6))
    f = jax.jit(lambda a, b: physics.rollout(wc, a, b))
    qpos, qvel = f(parallel.shard_batch(jnp.asarray(q0)), parallel.shard_batch(jnp.asarray(q_ref), axis=1))
    return q0, target, np.asarray(qpos), np.asarray(qvel)


def test_mjx_matches_mujoco_c(wc, rolled):
    q0, target, qpos, _ = rolled
    m = wc.mj_model
    d = mujoco.MjData(m)
    for i in range(len(q0)):
        mujoco.mj_resetData(m, d)
        d.qpos[:6] = q0[i]
        d.ctrl[:] = target[i]
        for _ in range(STEPS):
            mujoco.mj_step(m, d)
        np.testing.assert_allclose(qpos[i], d.qpos[:6], atol=MJX_VS_C_TOL_RAD)


def test_servos_track_the_reference(rolled):
    _, target, qpos, qvel = rolled
    np.testing.assert_allclose(qpos, target, atol=TRACK_TOL_RAD)
    assert np.all(np.isfinite(qvel))


def test_pad_and_shard_round_trip():
    x = jnp.arange(3 * 2.0).reshape(3, 2)
    n = parallel.padded_size(3)
    padded = parallel.pad_batch(x, n)
    assert padded.shape == (n, 2) and n % parallel.n_devices() == 0
    np.testing.assert_array_equal(padded[:3], x)
    np.testing.assert_array_equal(padded[3:], jnp.broadcast_to(x[-1], (n - 3, 2)))
    sharded = parallel.shard_batch(padded)
    assert len(sharded.sharding.device_set) == parallel.n_devices()


def test_execute_holds_the_reference_on_the_125_hz_grid(wc):
    """physics.execute against a step-by-step servo that latches a new reference every
    control period (the CB3's 125 Hz: every 4 physics steps of 2 ms) on the rollout's grid."""
    from hvs_jax.planner import trajectory

    q0 = jnp.asarray(wc.home_q, jnp.float32)
    seg = trajectory.plan_segment(q0, q0 + 0.2, jnp.full(6, 2.0), jnp.full(6, 1.4))
    k, dt, steps, step0, t0 = 4, wc.config.sim.timestep_s, 10, 50, 0.3
    got = jax.jit(lambda: physics.execute(wc, seg, t0, q0, jnp.zeros(6), steps, k, step0))()
    qpos, qvel, q_ref = q0, jnp.zeros(6), None
    for j in range(steps):
        n = step0 + j
        if q_ref is None or n % k == 0:  # a control instant: latch the reference of the period's end
            period_end = (n // k + 1) * k
            q_ref = trajectory.sample(seg, t0 + (period_end - step0) * dt)[0]
        qpos, qvel = physics.step(wc, qpos, qvel, q_ref)
    np.testing.assert_allclose(np.asarray(got[0]), np.asarray(qpos), atol=1e-6)
    every_step = jax.jit(lambda: physics.execute(wc, seg, t0, q0, jnp.zeros(6), steps, 1, step0))()
    assert not np.allclose(np.asarray(got[0]), np.asarray(every_step[0]), atol=1e-7, rtol=0)
