"""Segmentation and the centre of mass of the segmented 3D points (paper Sec. 2.2)."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jax.tree_util import register_dataclass

from hvs_jax.sensing import camera

NOT_SEEN_RANGE_M = 1e3  # range of a failed detection: finite, so gradients stay finite


@register_dataclass
@dataclass(frozen=True)
class Detection:
    """One sensor's target estimate. A failed detection is a value, never NaN."""

    position_m: jax.Array  # (..., 3) world frame; the last good value's frame is the caller's
    detected: jax.Array  # (...,) bool: enough segmented pixels
    pixels: jax.Array  # (...,) estimated segmented pixel count
    range_m: jax.Array  # (...,) camera to the estimate
    rays: jax.Array  # (...,) int32: bundle rays kept on the target (the estimate's discrete part)
    in_view: jax.Array  # (...,) bool: the target is in the field of view (occluded or not), Sec. 2.2
    view_range_m: jax.Array  # (...,) camera to the target's centre [m], detected or not (fusion's ranking)
    sigma_m: jax.Array  # (...,) the estimate's expected frame-to-frame error per axis [m] (inverse-variance fusion)


def on_target(dist_m, hit_geom, target_geoms) -> jax.Array:
    """Rays whose first hit is one of the target's segmented geoms (static ids), (R,) bool."""
    ids = jnp.asarray(target_geoms)
    return (dist_m > 0) & jnp.any(hit_geom[:, None] == ids[None, :], axis=1)


def visible_points(dist_m, hit_geom, target_geoms, dirs, cam_pos, R_world_cam, tan_half_h, tan_half_v, near_m, far_m):
    """First hits of a bundle as 3D points: (world (R, 3), camera frame (R, 3), kept (R,), depth (R,)).

    Kept: the ray's first hit is on the target's segmented region and inside the frustum.
    """
    points = cam_pos + dist_m[:, None] * dirs
    p_cam = camera.to_camera(points, cam_pos, R_world_cam)
    inside = camera.frustum_margin_m(p_cam, tan_half_h, tan_half_v, near_m, far_m) > 0
    keep = on_target(dist_m, hit_geom, target_geoms) & inside
    return points, p_cam, keep, -p_cam[:, 2]


def in_view(dirs, R_world_cam, tan_half_h, tan_half_v, range_m, near_m, far_m) -> jax.Array:
    """The target is in the camera's field of view: some ray of its bundle (R, 3) lies inside
    the image's angular extent and the target's range is inside the depth range; occlusion
    does not matter ("have it in their field of view", Sec. 2.2). bool ()."""
    d_cam = dirs @ R_world_cam
    ahead = jnp.maximum(-d_cam[:, 2], 1e-6)
    lateral = (jnp.abs(d_cam[:, 0]) <= tan_half_h * ahead) & (jnp.abs(d_cam[:, 1]) <= tan_half_v * ahead)
    return jnp.any(lateral & (d_cam[:, 2] < 0)) & (range_m >= near_m) & (range_m <= far_m)


def masked_mean(points, mask) -> tuple[jax.Array, jax.Array]:
    """Mean of points (R, 3) where mask (R,); (0, 0, 0) and count 0 when nothing is kept."""
    w = mask.astype(points.dtype)
    n = jnp.sum(w)
    mean = jnp.sum(points * w[:, None], axis=0) / jnp.maximum(n, 1.0)
    return mean, n


def pixel_count(n_kept, n_rays, bundle_radius_m, bundle_range_m, pixel_sr) -> jax.Array:
    """Segmented pixels: the kept fraction of the bundle's disk, in pixels of solid angle pixel_sr."""
    disk_sr = jnp.pi * bundle_radius_m**2 / jnp.maximum(bundle_range_m, 1e-3) ** 2
    return n_kept / n_rays * disk_sr / pixel_sr
