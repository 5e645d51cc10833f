"""Segment trajectories (Sec. 2.3, 2.4): limits, exact endpoints, synchronised joints, gradients."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import hvs_jax  # noqa: F401  (must precede any jax import)
from hvs_jax.planner import trajectory as tr

LIMIT_RTOL = 1e-4  # float32: sampled |qd|, |qdd| may exceed the limit by this fraction
SYNC_ATOL_RAD = 1e-5  # float32 joint angles of a few rad: q - q_start vs sigma * dq
FD_RTOL = 2e-2  # float32 central differences on a dense time grid

V_MAX, A_MAX = tr.limits_from_config()
N_T = 4001

plan_jit = jax.jit(tr.plan_segment)
sample_jit = jax.jit(tr.sample)


def _grid(seg, n=N_T, margin_s=0.05):
    return jnp.linspace(-margin_s, float(seg.duration_s) + margin_s, n)


def _single_joint_time(d, v, a):
    """Minimum rest-to-rest time of one joint alone, worked from the trapezoid by hand."""
    if d == 0.0:
        return 0.0
    if d <= v * v / a:  # never reaches v: accelerate half way, decelerate half way
        return 2.0 * math.sqrt(d / a)
    return d / v + v / a


def test_worked_examples():
    v = jnp.full(6, 1.0)
    a = jnp.full(6, 2.0)
    q0 = jnp.zeros(6)
    # Trapezoid: 2 rad at 1 rad/s, 2 rad/s^2: 0.5 s up (0.25 rad), 1.5 s cruise, 0.5 s down.
    seg = tr.plan_segment(q0, q0.at[0].set(2.0), v, a)
    np.testing.assert_allclose(seg.duration_s, 2.5, rtol=1e-6)
    np.testing.assert_allclose(seg.accel_fraction, 0.2, rtol=1e-6)
    q, qd, qdd = tr.sample(seg, jnp.array([0.25, 0.5, 1.25, 2.25]))
    np.testing.assert_allclose(q[:, 0], [0.0625, 0.25, 1.0, 2.0 - 0.0625], rtol=1e-5)
    np.testing.assert_allclose(qd[:, 0], [0.5, 1.0, 1.0, 0.5], rtol=1e-5)
    np.testing.assert_allclose(qdd[:, 0], [2.0, 0.0, 0.0, -2.0], rtol=1e-5)
    # Triangle: 0.18 rad never reaches 1 rad/s: 0.3 s up to 0.6 rad/s, 0.3 s down.
    seg = tr.plan_segment(q0, q0.at[3].set(-0.18), v, a)
    np.testing.assert_allclose(seg.duration_s, 0.6, rtol=1e-6)
    q, qd, _ = tr.sample(seg, 0.3)
    np.testing.assert_allclose([q[3], qd[3]], [-0.09, -0.6], rtol=1e-5)


def _random_segment(seed, spread_rad):
    rng = np.random.default_rng(seed)
    q0 = rng.uniform(-3.0, 3.0, 6).astype(np.float32)
    q1 = (q0 + rng.uniform(-spread_rad, spread_rad, 6)).astype(np.float32)
    scale = rng.uniform(0.3, 2.0, 2).astype(np.float32)
    return jnp.asarray(q0), jnp.asarray(q1), V_MAX * scale[0], A_MAX * scale[1]


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), spread_rad=st.sampled_from([0.05, 0.5, 3.0]))
def test_limits_endpoints_sync_property(seed, spread_rad):
    q0, q1, v, a = _random_segment(seed, spread_rad)
    seg = plan_jit(q0, q1, v, a)
    T = float(seg.duration_s)
    t = _grid(seg)
    q, qd, qdd = sample_jit(seg, t)
    for x in (q, qd, qdd):
        assert bool(jnp.all(jnp.isfinite(x)))

    # Limits, per joint.
    assert bool(jnp.all(jnp.abs(qd) <= v * (1 + LIMIT_RTOL)))
    assert bool(jnp.all(jnp.abs(qdd) <= a * (1 + LIMIT_RTOL)))
    # Time-optimal for a shared profile: some joint reaches its acceleration limit, and the
    # duration is no shorter than the slowest joint alone would need.
    assert float(jnp.max(jnp.abs(qdd) / a)) > 1 - 1e-3
    t_alone = [_single_joint_time(abs(float(d)), float(vj), float(aj)) for d, vj, aj in zip(q1 - q0, v, a)]
    assert T >= max(t_alone) * (1 - 1e-5)

    # Endpoints exact; before and after the segment the arm holds still.
    q_a, qd_a, qdd_a = tr.sample(seg, jnp.array([-1.0, 0.0, T, T + 1.0]))
    np.testing.assert_array_equal(q_a[:2], np.stack([q0, q0]))
    np.testing.assert_array_equal(q_a[2:], np.stack([q1, q1]))
    np.testing.assert_array_equal(qd_a, 0.0)
    np.testing.assert_array_equal(qdd_a, 0.0)

    # Synchronised: q(t) - q_start = sigma(t) dq with one sigma for all joints.
    dq = q1 - q0
    j = int(jnp.argmax(jnp.abs(dq)))
    sigma = (q[:, j] - q0[j]) / dq[j]
    np.testing.assert_allclose(q - q0, sigma[:, None] * dq, atol=SYNC_ATOL_RAD)
    assert bool(jnp.all(jnp.diff(sigma) >= -SYNC_ATOL_RAD / abs(float(dq[j]))))  # monotone progress

    # qd and qdd are the time derivatives of q (central differences on the grid).
    dt = float(t[1] - t[0])
    inner = (t[1:-1] > 0.02 * T) & (t[1:-1] < 0.98 * T)
    fd_qd = (q[2:] - q[:-2]) / (2 * dt)
    np.testing.assert_allclose(fd_qd[inner], qd[1:-1][inner], atol=FD_RTOL * float(jnp.max(v)))


def test_slowest_joint_sets_duration():
    # Joint 1 binds both limits (largest dq, equal limits): T is joint 1's own minimum time.
    v = jnp.full(6, 1.0)
    a = jnp.full(6, 1.4)
    q0 = jnp.zeros(6)
    q1 = jnp.array([0.3, 2.0, -0.5, 0.1, 0.0, 1.0])
    seg = tr.plan_segment(q0, q1, v, a)
    np.testing.assert_allclose(seg.duration_s, _single_joint_time(2.0, 1.0, 1.4), rtol=1e-6)
    _, qd, qdd = tr.sample(seg, _grid(seg))
    np.testing.assert_allclose(jnp.max(jnp.abs(qd), axis=0), jnp.abs(q1) / 2.0 * 1.0, rtol=1e-3)
    np.testing.assert_allclose(jnp.max(jnp.abs(qdd), axis=0), jnp.abs(q1) / 2.0 * 1.4, rtol=1e-3)


def test_waypoints_depend_on_distance():
    q0 = jnp.zeros(6)
    for dq_max, n in [(0.0, 1), (0.05, 1), (0.25, 3), (0.95, 10), (5.0, tr.N_MAX)]:
        q1 = jnp.array([0.0, -dq_max, 0.5 * dq_max, 0.0, 0.0, 0.0])
        seg = tr.plan_segment(q0, q1, V_MAX, A_MAX)
        assert int(seg.n_waypoints) == n
        W = np.asarray(seg.waypoints_rad)
        assert W.shape == (tr.N_MAX + 1, 6)
        np.testing.assert_array_equal(W[0], q0)
        np.testing.assert_array_equal(W[n:], np.broadcast_to(q1, W[n:].shape))
        np.testing.assert_allclose(W[: n + 1], np.linspace(0.0, 1.0, n + 1)[:, None] * np.asarray(q1), atol=1e-6)
    seg = tr.plan_segment(q0, jnp.full(6, 1.0), V_MAX, A_MAX, step_rad=0.5, n_max=4)
    assert int(seg.n_waypoints) == 2 and seg.n_max == 4


def test_zero_length_segment():
    q0 = jnp.array([0.3, -1.0, 1.2, 0.0, -1.57, 2.0])
    seg = tr.plan_segment(q0, q0, V_MAX, A_MAX)
    assert float(tr.duration(seg)) == 0.0
    q, qd, qdd = tr.sample(seg, jnp.array([-0.1, 0.0, 0.1, 10.0]))
    np.testing.assert_array_equal(q, np.broadcast_to(q0, q.shape))
    np.testing.assert_array_equal(qd, 0.0)
    np.testing.assert_array_equal(qdd, 0.0)
    waystate = lambda qg, t: jnp.stack(tr.sample(tr.plan_segment(q0, qg, V_MAX, A_MAX), t))  # noqa: E731
    jac = jax.jit(jax.vmap(jax.jacrev(waystate), in_axes=(None, 0)))(q0, jnp.array([0.0, 0.1]))
    assert jac.shape == (2, 3, 6, 6) and bool(jnp.all(jnp.isfinite(jac)))
    g_T = jax.grad(lambda qg: tr.plan_segment(q0, qg, V_MAX, A_MAX).duration_s)(q0)
    assert bool(jnp.all(jnp.isfinite(g_T)))


def test_gradient_wrt_goal():
    q0 = jnp.array([0.0, -1.5, 1.0, 0.2, -1.0, 0.5])
    q1 = q0 + jnp.array([0.8, -0.3, 0.4, 0.1, 0.0, -0.2])
    seg = tr.plan_segment(q0, q1, V_MAX, A_MAX)
    t = 0.4 * float(seg.duration_s)

    @jax.jit
    def q_at(qg):
        return tr.sample(tr.plan_segment(q0, qg, V_MAX, A_MAX), t)[0]

    jac_rev = jax.jacrev(q_at)(q1)
    jac_fwd = jax.jacfwd(q_at)(q1)
    assert bool(jnp.all(jnp.isfinite(jac_rev)))
    np.testing.assert_allclose(jac_rev, jac_fwd, atol=1e-5)
    eps = 1e-3
    fd = np.stack([(q_at(q1.at[i].add(eps)) - q_at(q1.at[i].add(-eps))) / (2 * eps) for i in range(6)], axis=1)
    np.testing.assert_allclose(jac_rev, fd, atol=5e-3)


@pytest.mark.parametrize("batch", [(), (1,), (3, 2)])
def test_batch_shapes(batch):
    rng = np.random.default_rng(1)
    q0 = jnp.asarray(rng.uniform(-2, 2, batch + (6,)), jnp.float32)
    q1 = jnp.asarray(rng.uniform(-2, 2, batch + (6,)), jnp.float32)
    seg = plan_jit(q0, q1, V_MAX, A_MAX)
    assert seg.duration_s.shape == batch and seg.n_waypoints.shape == batch
    assert seg.waypoints_rad.shape == batch + (tr.N_MAX + 1, 6)
    t = 0.5 * seg.duration_s
    q, qd, qdd = sample_jit(seg, t)
    assert q.shape == qd.shape == qdd.shape == batch + (6,)
    # Batched against one segment at a time.
    for i in np.ndindex(*batch):
        s_i = tr.plan_segment(q0[i], q1[i], V_MAX, A_MAX)
        np.testing.assert_allclose(seg.duration_s[i], s_i.duration_s, rtol=1e-6)
        np.testing.assert_allclose(q[i], tr.sample(s_i, t[i])[0], atol=1e-6)
    # One segment sampled on a time grid.
    if batch == ():
        assert tr.sample(seg, jnp.linspace(0, 1, 7))[0].shape == (7, 6)


def test_vmap_jit_no_recompile():
    f = jax.jit(jax.vmap(lambda a, b, t: tr.sample(tr.plan_segment(a, b, V_MAX, A_MAX), t)))
    q0 = jnp.zeros((4, 6))
    f(q0, q0 + 0.3, jnp.full(4, 0.2))
    f(q0 + 1.0, q0 - 0.3, jnp.full(4, 0.1))
    assert f._cache_size() == 1
