"""Small vector helpers shared by the goal, IK, physics, sensing and recording code (one of each).

Device side (jax): norms and normalisation that stay finite, with finite gradients, at
zero; the unrolled Cholesky solve of a small SPD system. Host side (numpy float64): MuJoCo
quaternions (w, x, y, z) as rotation matrices.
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


def solve_spd(A: jax.Array, b: jax.Array) -> jax.Array:
    """A^-1 b for a symmetric positive definite A (n, n): Cholesky, unrolled to scalars.

    For the 6x6 systems of this arm (the IK's damped normal equations, the physics' implicit
    update) this is faster under vmap on XLA:CPU than a LAPACK call per matrix: ~7x
    jnp.linalg.solve (LU) in the IK; with it in place of MJX's cho_factor/cho_solve a whole
    physics step takes 0.83-0.87x the time (docs/physics_step.md). An A that is not positive
    definite in float32 gives a non-finite result, as a singular A does through LU.
    """
    n = A.shape[0]
    L = [[None] * n for _ in range(n)]
    inv = [None] * n  # 1 / L[j][j]
    for j in range(n):
        d = A[j, j]
        for k in range(j):
            d = d - L[j][k] * L[j][k]
        inv[j] = jax.lax.rsqrt(d)
        for i in range(j + 1, n):
            v = A[i, j]
            for k in range(j):
                v = v - L[i][k] * L[j][k]
            L[i][j] = v * inv[j]
    y = [None] * n  # L y = b
    for i in range(n):
        v = b[i]
        for k in range(i):
            v = v - L[i][k] * y[k]
        y[i] = v * inv[i]
    x = [None] * n  # L^T x = y
    for i in reversed(range(n)):
        v = y[i]
        for k in range(i + 1, n):
            v = v - L[k][i] * x[k]
        x[i] = v * inv[i]
    return jnp.stack(x)


def quat_to_mat(quat_wxyz) -> np.ndarray:
    """The rotation matrix (3, 3) float64 of a unit quaternion (w, x, y, z), by MuJoCo's mju_quat2Mat."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat_wxyz, np.float64))
    return mat.reshape(3, 3)
