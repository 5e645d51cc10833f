"""Reachability of the workspace box (Sec. 2.3) with the tool at a fixed approach axis.

A grid over the box of the planned goal y* (workspace.box_min_m .. box_max_m) is solved
with the Eq. 2 IK from several joint-space restarts at once (one vmapped call), keeping the
best restart per point. A point is reachable when the tip gets within 1 mm and the tool
axis within 0.5 deg of `approach`; the position-only variant sets W2 = 0.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from hvs_jax.planner import ik
from hvs_jax.workcell import Workcell

DEFAULT_RESTARTS = 16
DEFAULT_ITERATIONS = 60


def grid_points(wc: Workcell, points_per_axis=(7, 7, 6)) -> np.ndarray:
    """(nx * ny * nz, 3) m: a regular grid over the workspace box, x slowest, z fastest."""
    ws = wc.config.workspace
    axes = [np.linspace(lo, hi, int(n)) for lo, hi, n in zip(ws.box_min_m, ws.box_max_m, points_per_axis)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3).astype(np.float32)


def restart_seeds(wc: Workcell, restarts: int, seed: int = 0) -> np.ndarray:
    """(restarts, 6) rad: joint-space starts, uniform over one turn of each joint (inside its limits).

    One turn covers every pose of a hinge, so the seeds sample all the arm's branches
    (shoulder left/right, elbow up/down, wrist flipped) whatever the joint zero convention.
    """
    lo, hi = wc.joint_limits
    lo1, hi1 = np.maximum(lo, -math.pi), np.minimum(hi, math.pi)
    u = np.random.default_rng(seed).uniform(size=(restarts, 6))
    return (lo1 + u * (hi1 - lo1)).astype(np.float32)


@partial(jax.jit, static_argnames=("wc", "iterations", "tool"))
def _solve_grid(wc, seeds, points, approach, weights, iterations, tool):
    """IK of every (point, seed) pair; per point the restart with the smallest scaled error."""
    res = ik.solve(wc, seeds[None, :, :], points[:, None, :], approach, weights, iterations=iterations, tool=tool)
    orient = jnp.any(weights.w2 > 0)
    # <= 1 exactly when the restart converged (both errors within tolerance).
    score = jnp.maximum(res.pos_err_m / ik.POS_TOL_M, jnp.where(orient, res.ang_err_rad / ik.ANG_TOL_RAD, 0.0))
    best = jnp.argmin(score, axis=1)
    take = lambda x: jnp.take_along_axis(x, best.reshape((-1, 1) + (1,) * (x.ndim - 2)), axis=1)[:, 0]  # noqa: E731
    return jax.tree.map(take, res)


def reachability(
    wc: Workcell,
    points_per_axis=(7, 7, 6),
    approach=(0.0, 1.0, 0.0),
    restarts: int = DEFAULT_RESTARTS,
    iterations: int = DEFAULT_ITERATIONS,
    seed: int = 0,
    weights: ik.IKWeights | None = None,
    tool: str | None = None,
) -> dict:
    """Which grid points of the workspace box (Sec. 2.3) the tip reaches, with and without the axis.

    Returns numpy values: `points` (P, 3) m, `grid_shape`, `reachable` (P,) bool (tip within
    1 mm and tool axis within 0.5 deg of `approach`), `fraction`, and the same for position
    only (`reachable_position`, `fraction_position`), plus the best restart's `q` (P, 6),
    `pos_err_m` and `ang_err_rad` of the full problem.
    """
    points = grid_points(wc, points_per_axis)
    seeds = restart_seeds(wc, restarts, seed)
    approach = np.asarray(approach, np.float32)
    if approach.shape != (3,):
        raise ValueError(f"approach must be a 3-vector, got shape {approach.shape}")
    # C ~ 0: a restart's q_ref is its random seed, which should not pull on the answer.
    weights = ik.default_weights(c_rad=1e3) if weights is None else weights
    full = _solve_grid(wc, seeds, points, approach, weights, iterations, tool)
    pos = _solve_grid(wc, seeds, points, approach, weights.replace(w2=jnp.zeros_like(weights.w2)), iterations, tool)
    reachable = np.asarray(full.converged)
    reachable_pos = np.asarray(pos.converged)
    return {
        "points": points,
        "grid_shape": tuple(int(n) for n in points_per_axis),
        "approach": approach,
        "reachable": reachable,
        "fraction": float(reachable.mean()),
        "reachable_position": reachable_pos,
        "fraction_position": float(reachable_pos.mean()),
        "q": np.asarray(full.q),
        "pos_err_m": np.asarray(full.pos_err_m),
        "ang_err_rad": np.asarray(full.ang_err_rad),
        "restarts": int(restarts),
    }
