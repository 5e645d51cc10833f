"""The goal update of Eq. 1 (Sec. 2.3): the closed-loop law, the box, the yaw, gradients, batches."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import hvs_jax  # noqa: F401  (must precede any jax import)
from hvs_jax import config as config_lib
from hvs_jax import goal as G

RATIO_RTOL = 1e-4  # float32: relative error of |s - y*| / |s - y| against 1 - alpha
LAND_ATOL_M = 1e-6  # float32 positions of ~1 m: the landing step hits s to ~1 ulp
BOUNDARY_M = 1e-6  # distances this close to near_m may round either way: no claim there

PARAMS = G.GoalParams.from_config()
goal_jit = jax.jit(G.goal)


def test_from_config_is_the_paper():
    p = G.GoalParams.from_config(config_lib.Config())
    np.testing.assert_allclose(p.alpha, 0.8)
    np.testing.assert_allclose(p.near_m, 0.02)
    np.testing.assert_allclose(p.box_min_m, [-0.9, -0.9, 0.2])
    np.testing.assert_allclose(p.box_max_m, [0.9, 0.9, 1.2])
    np.testing.assert_allclose(p.yaw_limit_rad, math.pi / 4)
    assert all(isinstance(x, jax.Array) for x in jax.tree.leaves(p))


def test_discount_hard_rule():
    # "less than 2 cm": exactly 2 cm still uses alpha.
    d = jnp.array([0.0, 0.0199, 0.02, 0.021, 1.0])
    np.testing.assert_array_equal(G.discount(d, 0.8, 0.02), np.float32([1.0, 1.0, 0.8, 0.8, 0.8]))


def _run_static_target(y0, s, params, steps):
    """Iterate y_{k+1} = y*_k (perfect sensing, perfect execution) against a static target."""
    ys = [jnp.asarray(y0, jnp.float32)]
    for _ in range(steps):
        ys.append(goal_jit(ys[-1], s, params)[0])
    return np.asarray(ys)


def _check_law(ys, s, alpha, near_m):
    """Each step either shrinks |s - y| by exactly (1 - alpha) on the same ray, or lands on s."""
    landed_at = None
    for k in range(len(ys) - 1):
        d_k = np.linalg.norm(s - ys[k])
        d_next = np.linalg.norm(s - ys[k + 1])
        if landed_at is not None:
            np.testing.assert_allclose(ys[k + 1], s, atol=LAND_ATOL_M)
        elif d_k < near_m - BOUNDARY_M:
            np.testing.assert_allclose(ys[k + 1], s, atol=LAND_ATOL_M)
            landed_at = k + 1
        elif d_k > near_m + BOUNDARY_M:
            np.testing.assert_allclose(d_next / d_k, 1.0 - alpha, rtol=RATIO_RTOL)
            u_k, u_next = (s - ys[k]) / d_k, (s - ys[k + 1]) / max(d_next, 1e-30)
            np.testing.assert_allclose(u_next, u_k, atol=1e-3)
    return landed_at


def test_closed_loop_law_worked_example():
    # d0 = 0.6 m, alpha = 0.8: 0.6 -> 0.12 -> 0.024 -> 0.0048 (< 2 cm) -> 0 at step 4.
    s = np.array([0.1, -0.2, 0.7], np.float32)
    y0 = s + 0.6 * np.array([0.0, 0.6, 0.8], np.float32)
    ys = _run_static_target(y0, s, PARAMS, 6)
    d = np.linalg.norm(ys - s, axis=-1)
    np.testing.assert_allclose(d[:4], [0.6, 0.12, 0.024, 0.0048], rtol=1e-4)
    np.testing.assert_allclose(ys[4:], np.broadcast_to(s, (3, 3)), atol=LAND_ATOL_M)
    assert _check_law(ys, s, 0.8, 0.02) == 4


@settings(max_examples=25, deadline=None)
@given(
    alpha=st.floats(0.3, 0.95),
    d0=st.floats(0.03, 0.45),
    direction=st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(lambda v: np.linalg.norm(v) > 0.1),
)
def test_closed_loop_law_property(alpha, d0, direction):
    s = np.array([0.0, 0.1, 0.7], np.float32)  # |y - s| <= 0.45 keeps every y* inside the box
    u = np.asarray(direction, np.float32) / np.linalg.norm(direction)
    y0 = (s + d0 * u).astype(np.float32)
    params = PARAMS.replace(alpha=jnp.float32(alpha))
    # Steps to get below 2 cm: smallest k with (1 - alpha)^k d0 < 0.02, then one to land.
    k_below = max(0, math.ceil(math.log(0.02 / d0) / math.log(1.0 - alpha) + 1e-9))
    ys = _run_static_target(y0, s, params, k_below + 3)
    landed_at = _check_law(ys, s, alpha, 0.02)
    assert landed_at is not None and abs(landed_at - (k_below + 1)) <= 1  # +-1: rounding at 2 cm


def test_box_clipping():
    y = jnp.array([0.5, 0.0, 0.5])
    s = jnp.array([3.0, -3.0, -1.0])  # far outside on every axis
    y_star = G.goal(y, s, PARAMS)[0]
    np.testing.assert_allclose(y_star, [0.9, -0.9, 0.2], atol=1e-7)
    # One axis out, the others follow Eq. 1 unclipped.
    s = jnp.array([0.1, 0.2, 2.0])
    y_star = G.goal(y, s, PARAMS)[0]
    unclipped = y + 0.8 * (s - y)
    np.testing.assert_allclose(y_star, [unclipped[0], unclipped[1], 1.2], atol=1e-6)


@pytest.mark.parametrize(
    "dxy, gamma",
    [
        ((0.0, 1.0), 0.0),  # straight at the operator side (+y)
        ((1.0, 1.0), math.pi / 4),
        ((-0.3, 0.3 * math.sqrt(3)), -math.pi / 6),
        ((1.0, 0.0), math.pi / 4),  # pi/2 clipped
        ((-1.0, 0.0), -math.pi / 4),  # -pi/2 clipped
        ((0.0, 0.0), 0.0),  # only vertical offset: yaw defined as 0
    ],
)
def test_yaw_values_and_clip(dxy, gamma):
    y = jnp.array([0.2, -0.1, 0.6])
    s = y + jnp.array([dxy[0], dxy[1], 0.3])
    _, a_star, g, _ = G.goal(y, s, PARAMS)
    np.testing.assert_allclose(g, gamma, atol=1e-6)
    np.testing.assert_allclose(a_star, [math.sin(gamma), math.cos(gamma), 0.0], atol=1e-6)


@settings(max_examples=25, deadline=None)
@given(dx=st.floats(-1.0, 1.0), dy=st.floats(-1.0, 1.0), dz=st.floats(-0.5, 0.5))
def test_approach_axis_unit_and_towards_target(dx, dy, dz):
    y = jnp.array([0.0, 0.0, 0.7])
    s = y + jnp.array([dx, dy, dz], jnp.float32)
    _, a_star, g, _ = G.goal(y, s, PARAMS)
    assert abs(float(g)) <= math.pi / 4 + 1e-6
    np.testing.assert_allclose(np.linalg.norm(a_star), 1.0, atol=1e-6)
    assert a_star[2] == 0.0
    h = math.hypot(dx, dy)
    if h > 1e-3 and abs(math.atan2(dx, dy)) < math.pi / 4 - 1e-3:  # unclipped: a* along s - y
        np.testing.assert_allclose(a_star[:2], np.array([dx, dy]) / h, atol=1e-4)


def _scalar_goal(y, s, alpha, temperature_m=None):
    params = PARAMS.replace(alpha=alpha)
    y_star, a_star, g, _ = G.goal(y, s, params, temperature_m)
    return jnp.sum(y_star) + jnp.sum(a_star) + g


@pytest.mark.parametrize("temperature_m", [None, 1e-3])
@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (0.0, 0.0, 0.01), (1e-7, 0.0, 0.0)])
def test_no_nan_and_finite_gradients_at_target(temperature_m, offset):
    y = jnp.array([0.1, 0.2, 0.7])
    s = y + jnp.array(offset, jnp.float32)
    out = G.goal(y, s, PARAMS, temperature_m)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in out)
    grads = jax.grad(_scalar_goal, argnums=(0, 1, 2))(y, s, jnp.float32(0.8), temperature_m)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in grads)


def test_gradient_matches_finite_differences():
    # Away from the 2 cm switch and the clip, dy*/ds = alpha I (Eq. 1).
    y = jnp.array([0.1, 0.2, 0.7])
    s = jnp.array([0.3, 0.5, 0.6])
    jac = jax.jacfwd(lambda s_: G.goal(y, s_, PARAMS)[0])(s)
    np.testing.assert_allclose(jac, 0.8 * np.eye(3), atol=1e-6)
    jac_rev = jax.jacrev(lambda s_: G.goal(y, s_, PARAMS)[0])(s)
    np.testing.assert_allclose(jac_rev, jac, atol=1e-6)
    # dgamma/ds_x = dy / (dx^2 + dy^2) for gamma = atan2(dx, dy), against central differences.
    f = lambda sx: G.goal(y, s.at[0].set(sx), PARAMS)[2]  # noqa: E731
    eps = 1e-3
    fd = (f(s[0] + eps) - f(s[0] - eps)) / (2 * eps)
    np.testing.assert_allclose(jax.grad(f)(s[0]), 0.3 / (0.2**2 + 0.3**2), rtol=1e-4)
    np.testing.assert_allclose(fd, jax.grad(f)(s[0]), rtol=1e-2)


@pytest.mark.parametrize("batch", [(), (1,), (3, 2)])
def test_batch_shapes(batch):
    rng = np.random.default_rng(0)
    y = jnp.asarray(rng.uniform(-0.5, 0.5, batch + (3,)) + [0, 0, 0.7], jnp.float32)
    s = jnp.asarray(rng.uniform(-0.5, 0.5, batch + (3,)) + [0, 0, 0.7], jnp.float32)
    y_star, a_star, g, _ = goal_jit(y, s, PARAMS)
    assert y_star.shape == batch + (3,) and a_star.shape == batch + (3,) and g.shape == batch
    # Batched against elementwise.
    flat = [G.goal(yi, si, PARAMS) for yi, si in zip(y.reshape(-1, 3), s.reshape(-1, 3))]
    np.testing.assert_allclose(y_star.reshape(-1, 3), np.stack([f[0] for f in flat]), atol=1e-6)
    np.testing.assert_allclose(g.reshape(-1), np.stack([f[2] for f in flat]), atol=1e-6)
    # Per-element parameters broadcast as well.
    params = PARAMS.replace(alpha=jnp.full(batch, 0.5), yaw_limit_rad=jnp.full(batch, 0.1))
    y_star, _, g, _ = G.goal(y, s, params)
    assert y_star.shape == batch + (3,) and g.shape == batch
    assert bool(jnp.all(jnp.abs(g) <= 0.1 + 1e-7))
    assert G.discount(jnp.zeros(batch), 0.8, 0.02).shape == batch


def test_vmap_over_params_no_recompile():
    alphas = jnp.array([0.5, 0.8, 1.0])
    params = jax.tree.map(lambda x: jnp.broadcast_to(x, (3,) + x.shape), PARAMS).replace(alpha=alphas)
    y = jnp.array([0.0, 0.0, 0.7])
    s = jnp.array([0.0, 0.5, 0.7])
    f = jax.jit(jax.vmap(G.goal, in_axes=(None, None, 0)))
    y_star = f(y, s, params)[0]
    np.testing.assert_allclose(y_star[:, 1], 0.5 * alphas, atol=1e-6)
    f(y + 0.01, s, params.replace(alpha=alphas * 0.9))
    assert f._cache_size() == 1


def test_discount_soft_tends_to_hard():
    d = jnp.concatenate([jnp.linspace(0.0, 0.019, 20), jnp.linspace(0.021, 0.5, 20)])
    hard = G.discount(d, 0.8, 0.02)
    errors = [float(jnp.max(jnp.abs(G.discount_soft(d, 0.8, 0.02, t) - hard))) for t in (1e-2, 1e-3, 1e-4, 1e-6)]
    assert all(a > b for a, b in zip(errors, errors[1:]))
    assert errors[-1] < 1e-6
    # At exactly near_m the relaxation sits halfway; it is always within [alpha, 1].
    np.testing.assert_allclose(G.discount_soft(0.02, 0.8, 0.02, 1e-3), 0.9, atol=1e-6)
    soft = G.discount_soft(d, 0.8, 0.02, 1e-2)
    assert bool(jnp.all((soft >= 0.8) & (soft <= 1.0)))
    # Its gradient in distance is finite and non-positive (closer -> larger discount).
    g = jax.vmap(jax.grad(lambda x: G.discount_soft(x, 0.8, 0.02, 1e-3)))(d)
    assert bool(jnp.all(jnp.isfinite(g) & (g <= 0.0)))
    # A zero temperature does not produce NaN.
    assert bool(jnp.all(jnp.isfinite(G.discount_soft(jnp.array([0.0, 0.02, 1.0]), 0.8, 0.02, 0.0))))


STANDOFF_ATOL_M = 1e-6  # float32 positions of ~1 m


def test_the_tip_aims_at_the_standoff_before_the_target_along_the_approach_axis():
    # Sec. 2.3 with the tool's standoff: the aim is s - standoff a*, the surface facing the tool.
    # s is 0.3 m straight ahead in y from y: gamma* = 0, a* = [0, 1, 0], the aim 0.05 m short of s
    # in y; alpha = 0.8 of the 0.25 m to it: y* = y + [0, 0.2, 0]. "down": a* = -z, the aim 0.05 m
    # above s; 0.01 m away (within near_m) y* is the aim itself.
    y, s, standoff = jnp.array([0.1, 0.2, 0.6]), jnp.array([0.1, 0.5, 0.6]), 0.05
    g = G.goal(y, s, PARAMS, standoff_m=standoff)
    np.testing.assert_allclose(g.a, [0.0, 1.0, 0.0], atol=STANDOFF_ATOL_M)
    np.testing.assert_allclose(g.y_m, [0.1, 0.4, 0.6], atol=STANDOFF_ATOL_M)
    near = jnp.array([0.1, 0.2, 0.56])  # 0.01 m above the aim
    s_down = jnp.array([0.1, 0.2, 0.5])  # aim = s + [0, 0, 0.05] = [0.1, 0.2, 0.55]
    g = G.goal(near, s_down, PARAMS, standoff_m=standoff, approach="down")
    np.testing.assert_allclose(g.a, [0.0, 0.0, -1.0])
    np.testing.assert_allclose(g.y_m, [0.1, 0.2, 0.55], atol=STANDOFF_ATOL_M)


def test_the_approach_axis_is_held_only_closer_than_yaw_hold_horizontally():
    # 'operator' with a_prev: a* = a_prev (held) when s - y is shorter than yaw_hold_m in x-y,
    # else [sin gamma*, cos gamma*, 0]. s is 0.01 m away in x (gamma* = pi/2 clipped to pi/4),
    # then 0.10 m away, against yaw_hold_m = 0.03.
    a_prev = jnp.array([0.0, 1.0, 0.0])
    y = jnp.array([0.0, 0.3, 0.6])
    kw = dict(a_prev=a_prev, yaw_hold_m=0.03)
    near = G.goal(y, y + jnp.array([0.01, 0.0, 0.0]), PARAMS, **kw)
    far = G.goal(y, y + jnp.array([0.10, 0.0, 0.0]), PARAMS, **kw)
    assert bool(near.yaw_held) and not bool(far.yaw_held)
    np.testing.assert_allclose(near.a, a_prev)
    s45 = math.sin(math.pi / 4)
    np.testing.assert_allclose(far.a, [s45, s45, 0.0], atol=STANDOFF_ATOL_M)
