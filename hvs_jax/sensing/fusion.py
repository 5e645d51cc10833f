"""EtoH fusion of the four Kinects' estimates (paper Sec. 2.2).

"A 3D target position is estimated for each active EtoH sensor and then averaged to get a
more precise location of the target (because of errors in the global registration of the
four Kinect sensors). Normally the fusion uses only the 3D positions from the two Kinects
that are closest to the target and have it in their field of view. The data from all four
Kinects is used if target detection fails." (Sec. 2.2)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hvs_jax.sensing.detection import Detection

METHODS = ("closest2", "all", "inverse_variance", "kalman_all")


def closest_ranks(range_m, candidate) -> jax.Array:
    """Rank of each camera by range among the candidates (0 = closest); ties by index."""
    r = jnp.where(candidate, range_m, jnp.inf)
    idx = jnp.arange(r.shape[-1])
    closer = (r[None, :] < r[:, None]) | ((r[None, :] == r[:, None]) & (idx[None, :] < idx[:, None]))
    return jnp.sum(closer & candidate[None, :], axis=1)


def closest2_selection(dets: Detection) -> jax.Array:
    """The Kinects Sec. 2.2's rule averages, (4,) bool.

    The two closest to the target among those that have it in their field of view
    (`in_view`, occluded or not; ranked by `view_range_m`); if either of them fails to
    detect it ("if target detection fails"), every Kinect that detects it -- the data of
    all four, of which only detections carry a position.
    """
    pick = dets.in_view & (closest_ranks(dets.view_range_m, dets.in_view) < 2)
    both_detect = (jnp.sum(pick) == 2) & jnp.all(jnp.where(pick, dets.detected, True))
    return jnp.where(both_detect, pick, dets.detected)


def fusion_weights(dets: Detection, method: str = "closest2") -> jax.Array:
    """Per-camera weights (4,) summing to 1 over the cameras used, 0 if none detects.

    closest2: the mean of `closest2_selection` (Sec. 2.2). all: every detecting Kinect.
    inverse_variance: weights 1 / sigma_m^2 over the detecting Kinects (each detection's
    expected frame-to-frame error, `Detection.sigma_m`); kalman_all (master.fusion: every sensor
    into one Kalman filter, loop.py): the same, the Kalman update of one frame's four detections.
    """
    det = dets.detected
    if method == "closest2":
        w = closest2_selection(dets).astype(jnp.float32)
    elif method == "all":
        w = det.astype(jnp.float32)
    elif method in ("inverse_variance", "kalman_all"):
        w = jnp.where(det, 1.0 / jnp.maximum(dets.sigma_m, 1e-4) ** 2, 0.0)
    else:
        raise ValueError(f"unknown fusion method {method!r} (known: {', '.join(METHODS)})")
    return w / jnp.maximum(jnp.sum(w), 1e-12)


def fuse_with_sigma(dets: Detection, method: str = "closest2") -> tuple[jax.Array, jax.Array, jax.Array]:
    """The fused EtoH estimate (3,) world [m], whether any Kinect detected the target (Sec. 2.2), and the
    estimate's frame-to-frame error per axis, sqrt(sum_i w_i^2 sigma_i^2) [m] (independent detections;
    1 / sqrt(sum_i 1 / sigma_i^2) for the inverse-variance weights; 1 m if none detects), from one set
    of weights.

    dets: the four Kinects' detections (fields (4, ...): position_m (4, 3) world, detected,
    in_view (4,), view_range_m, sigma_m (4,) [m]); method: one of METHODS.
    """
    w = fusion_weights(dets, method)
    ok = jnp.any(dets.detected)
    var = jnp.sum(jnp.square(w * dets.sigma_m))
    sigma = jnp.where(ok, jnp.sqrt(jnp.maximum(var, 1e-12)), 1.0)
    return jnp.sum(w[:, None] * dets.position_m, axis=0), ok, sigma


def fuse(dets: Detection, method: str = "closest2") -> tuple[jax.Array, jax.Array]:
    """The fused EtoH estimate (3,) world [m] and whether any Kinect detected the target (Sec. 2.2);
    `fuse_with_sigma` without the error."""
    return fuse_with_sigma(dets, method)[:2]
