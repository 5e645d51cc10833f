"""The discounted goal update of the servo loop (paper Sec. 2.3, Eq. 1).

    y*_k = y_k(t0) + alpha (s_{k-1} - y_k(t0)),  alpha = 0.8, or 1.0 when |s - y| < 2 cm
    y*_k clipped to the workspace box; gamma* = yaw(s_{k-1} - y_k(t0)) clipped to +-pi/4;
    a*_k = [sin gamma*, cos gamma*, 0]

y is the end effector's position at the start of the segment, s the tracked target. yaw
is measured from +y (towards the operator) and positive towards +x, so that a* points from
y towards s in the horizontal plane: gamma = atan2(dx, dy).

Every function is pure, never returns NaN (nor a NaN gradient, s == y included) and maps
over leading batch dims by broadcasting: positions (..., 3), scalars (...). `GoalParams`
holds the tunable terms as jax arrays, so a sweep vmaps over them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from hvs_jax import config as config_lib

ALPHA = 0.8  # movement discount, paper Sec. 2.3
NEAR_M = 0.02  # below this distance the discount is 1.0, paper Sec. 2.3
# A horizontal offset shorter than this has no defined yaw; it is taken as 0 (facing +y).
YAW_MIN_OFFSET_M = 1e-6
_TINY = 1e-12


def _safe_norm(x: jax.Array) -> jax.Array:
    """|x| over the last axis, with a finite (zero) gradient at x = 0 (double-where)."""
    sq = jnp.sum(x * x, axis=-1)
    ok = sq > _TINY
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class GoalParams:
    """Terms of the goal update (Eq. 1 and its constraints, Sec. 2.3), all jax arrays."""

    alpha: jax.Array  # (...) unitless discount in (0, 1], paper 0.8
    near_m: jax.Array  # (...) m, distance below which alpha = 1, paper 0.02
    box_min_m: jax.Array  # (..., 3) m, workspace box lower corner, paper (-0.9, -0.9, 0.2)
    box_max_m: jax.Array  # (..., 3) m, workspace box upper corner, paper (0.9, 0.9, 1.2)
    yaw_limit_rad: jax.Array  # (...) rad, |gamma*| bound, paper pi/4

    def replace(self, **kw) -> "GoalParams":
        return dataclasses.replace(self, **kw)

    @classmethod
    def from_config(
        cls, cfg: config_lib.Config | None = None, alpha: float = ALPHA, near_m: float = NEAR_M
    ) -> "GoalParams":
        """GoalParams from a Config's workspace section (default Config()), alpha and near_m."""
        ws = (cfg if cfg is not None else config_lib.Config()).workspace
        return cls(
            alpha=jnp.asarray(alpha, jnp.float32),
            near_m=jnp.asarray(near_m, jnp.float32),
            box_min_m=jnp.asarray(ws.box_min_m, jnp.float32),
            box_max_m=jnp.asarray(ws.box_max_m, jnp.float32),
            yaw_limit_rad=jnp.asarray(ws.yaw_limit_rad, jnp.float32),
        )


def discount(distance_m, alpha, near_m=NEAR_M) -> jax.Array:
    """The discount of Eq. 1: alpha, or 1.0 when the target is closer than near_m (Sec. 2.3)."""
    distance_m, alpha, near_m = (jnp.asarray(x, jnp.float32) for x in (distance_m, alpha, near_m))
    return jnp.where(distance_m < near_m, jnp.ones_like(alpha), alpha)


def discount_soft(distance_m, alpha, near_m=NEAR_M, temperature_m=1e-3) -> jax.Array:
    """Sigmoid relaxation of `discount` (Sec. 2.3), -> the hard rule as temperature_m -> 0."""
    distance_m, alpha, near_m, temperature_m = (
        jnp.asarray(x, jnp.float32) for x in (distance_m, alpha, near_m, temperature_m)
    )
    w_near = jax.nn.sigmoid((near_m - distance_m) / jnp.maximum(temperature_m, _TINY))
    return alpha + (1.0 - alpha) * w_near


def goal_position(
    y_m, s_m, alpha, box_min_m, box_max_m, near_m=NEAR_M, temperature_m=None
) -> jax.Array:
    """y* = y + alpha (s - y), alpha -> 1 within near_m, clipped to the box (Eq. 1, Sec. 2.3).

    temperature_m=None uses the hard discount; a value uses `discount_soft` (for gradients).
    """
    y_m, s_m = jnp.asarray(y_m, jnp.float32), jnp.asarray(s_m, jnp.float32)
    d = s_m - y_m
    dist = _safe_norm(d)
    if temperature_m is None:
        a = discount(dist, alpha, near_m)
    else:
        a = discount_soft(dist, alpha, near_m, temperature_m)
    return jnp.clip(y_m + a[..., None] * d, jnp.asarray(box_min_m), jnp.asarray(box_max_m))


def goal_yaw(y_m, s_m, yaw_limit_rad, min_offset_m=YAW_MIN_OFFSET_M) -> jax.Array:
    """gamma* = yaw(s - y) = atan2(dx, dy) clipped to +-yaw_limit_rad; 0 for no horizontal offset (Sec. 2.3)."""
    d = jnp.asarray(s_m, jnp.float32) - jnp.asarray(y_m, jnp.float32)
    dx, dy = d[..., 0], d[..., 1]
    ok = dx * dx + dy * dy > min_offset_m**2
    # Double where: atan2(0, 0) has a NaN gradient even in the branch that is not taken.
    gamma = jnp.where(ok, jnp.arctan2(jnp.where(ok, dx, 0.0), jnp.where(ok, dy, 1.0)), 0.0)
    lim = jnp.asarray(yaw_limit_rad, jnp.float32)
    return jnp.clip(gamma, -lim, lim)


def approach_axis(gamma_rad) -> jax.Array:
    """a* = [sin gamma, cos gamma, 0] (..., 3), a unit vector (Sec. 2.3)."""
    g = jnp.asarray(gamma_rad, jnp.float32)
    return jnp.stack([jnp.sin(g), jnp.cos(g), jnp.zeros_like(g)], axis=-1)


def goal(y_m, s_m, params: GoalParams, temperature_m=None):
    """(y*, a*, gamma*) of segment k from y = y_k(t0) and s = s_{k-1} (Eq. 1, Sec. 2.3)."""
    y_star = goal_position(
        y_m, s_m, params.alpha, params.box_min_m, params.box_max_m, params.near_m, temperature_m
    )
    gamma = goal_yaw(y_m, s_m, params.yaw_limit_rad)
    return y_star, approach_axis(gamma), gamma
