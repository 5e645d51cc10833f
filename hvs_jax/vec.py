"""Small vector helpers shared by the goal, IK, sensing and recording code (one of each).

Device side (jax): norms and normalisation that stay finite, with finite gradients, at
zero. Host side (numpy float64): MuJoCo quaternions (w, x, y, z) as rotation matrices.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

SAFE_SQ_EPS = 1e-12  # |x|^2 below this counts as zero in safe_norm (|x| < 1e-6)


def safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
    """|x| over `axis`, with a finite (zero) gradient at x = 0 (double where)."""
    sq = jnp.sum(x * x, axis=axis)
    ok = sq > SAFE_SQ_EPS
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def safe_normalize(v: jax.Array, eps: float = 1e-9) -> jax.Array:
    """v / |v| along the last axis; a vector shorter than eps stays zero (no NaN, finite gradient)."""
    n2 = jnp.sum(v * v, axis=-1, keepdims=True)
    safe = jnp.where(n2 > eps * eps, n2, 1.0)
    return jnp.where(n2 > eps * eps, v / jnp.sqrt(safe), 0.0)


def quat_to_mat(quat_wxyz) -> np.ndarray:
    """The rotation matrix (3, 3) float64 of a unit quaternion (w, x, y, z), by MuJoCo's mju_quat2Mat."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat_wxyz, np.float64))
    return mat.reshape(3, 3)
