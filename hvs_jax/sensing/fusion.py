"""EtoH fusion of the four Kinects' estimates (paper Sec. 2.2)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hvs_jax.sensing.detection import Detection

METHODS = ("closest2", "all", "inverse_variance")


def closest_ranks(range_m, detected) -> jax.Array:
    """Rank of each camera by range among those that detect (0 = closest); ties by index."""
    r = jnp.where(detected, range_m, jnp.inf)
    idx = jnp.arange(r.shape[-1])
    closer = (r[None, :] < r[:, None]) | ((r[None, :] == r[:, None]) & (idx[None, :] < idx[:, None]))
    return jnp.sum(closer & detected[None, :], axis=1)


def fusion_weights(dets: Detection, method: str = "closest2", sigma_m=None) -> jax.Array:
    """Per-camera weights (4,) summing to 1 over the cameras used, 0 if none detects.

    closest2: the mean of the two Kinects closest to the target that see it; if fewer than
    two see it, every Kinect that does ("all four if that fails", Sec. 2.2). all: every
    detecting Kinect. inverse_variance: weights 1 / sigma_m^2 over detecting Kinects.
    """
    det = dets.detected
    n = jnp.sum(det)
    if method == "closest2":
        use = jnp.where(n >= 2, det & (closest_ranks(dets.range_m, det) < 2), det)
        w = use.astype(jnp.float32)
    elif method == "all":
        w = det.astype(jnp.float32)
    elif method == "inverse_variance":
        if sigma_m is None:
            raise ValueError("inverse_variance fusion needs sigma_m")
        w = jnp.where(det, 1.0 / jnp.maximum(sigma_m, 1e-4) ** 2, 0.0)
    else:
        raise ValueError(f"unknown fusion method {method!r} (known: {', '.join(METHODS)})")
    return w / jnp.maximum(jnp.sum(w), 1e-12)


def fuse(dets: Detection, method: str = "closest2", sigma_m=None) -> tuple[jax.Array, jax.Array]:
    """The fused EtoH estimate (3,) world [m] and whether any Kinect detected the target (Sec. 2.2).

    dets: the four Kinects' detections (fields (4, ...): position_m (4, 3) world, detected (4,),
    range_m (4,)); method: closest2 | all | inverse_variance (which needs sigma_m (4,) [m]).
    """
    w = fusion_weights(dets, method, sigma_m)
    return jnp.sum(w[:, None] * dets.position_m, axis=0), jnp.any(dets.detected)
