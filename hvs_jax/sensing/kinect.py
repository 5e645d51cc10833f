"""Kinect v2 (EtoH) model: ray-cast visible surface, ToF noise, over-smoothing, registration.

Per camera and detection (paper Sec. 2.2, 3.1; Conclusions 1): rays from the camera sample
the target's visible surface, so occlusion and the centroid's bias toward the camera come
out of the geometry; each kept point gets axial ToF noise (Fankhauser et al. 2015), points
at the silhouette are smeared backwards (depth over-smoothing, Sec. 3.3); the centroid is
then moved by the camera's registration error, a rigid transform about the calibration
centre, drawn once per rollout, whose effect grows away from that centre (~3 cm mean,
up to ~5 cm in the far corners, Sec. 2.1 and 4).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax.tree_util import register_dataclass

from hvs_jax.config import Config
from hvs_jax.sensing import camera, detection

N_KINECTS = 4


@register_dataclass
@dataclass(frozen=True)
class KinectParams:
    """Traced Kinect parameters (jax arrays, so sweeps can vmap over them)."""

    tan_half_h: jax.Array
    tan_half_v: jax.Array
    range_min_m: jax.Array
    range_max_m: jax.Array
    pixel_sr: jax.Array
    min_pixels: jax.Array
    depth_noise_mm: jax.Array  # (3,) a0, a1, a2
    edge_smear_m: jax.Array
    registration_trans_m: jax.Array
    registration_rot_rad: jax.Array
    calibration_centre_m: jax.Array  # (3,)

    @classmethod
    def from_config(cls, cfg: Config) -> KinectParams:
        k = cfg.kinect
        fh, fv = np.radians(k.fov_h_deg), np.radians(k.fov_v_deg)
        f = lambda x: jnp.asarray(x, jnp.float32)
        return cls(
            tan_half_h=f(np.tan(fh / 2)),
            tan_half_v=f(np.tan(fv / 2)),
            range_min_m=f(k.range_min_m),
            range_max_m=f(k.range_max_m),
            pixel_sr=f(camera.pixel_solid_angle(fh, fv, k.width_px, k.height_px)),
            min_pixels=f(k.min_pixels),
            depth_noise_mm=f(k.depth_noise_mm),
            edge_smear_m=f(k.edge_smear_m),
            registration_trans_m=f(k.registration_trans_m),
            registration_rot_rad=f(np.radians(k.registration_rot_deg)),
            calibration_centre_m=f(k.calibration_centre_m),
        )


@register_dataclass
@dataclass(frozen=True)
class Registration:
    """Per-camera rigid registration error: p_reported = c + R (p - c) + t."""

    R: jax.Array  # (4, 3, 3)
    t_m: jax.Array  # (4, 3)


def registration_noise(key) -> tuple[jax.Array, jax.Array]:
    """Standard-normal draws (4, 3) for rotation and translation: common random numbers."""
    k1, k2 = jax.random.split(key)
    return jax.random.normal(k1, (N_KINECTS, 3)), jax.random.normal(k2, (N_KINECTS, 3))


def registration(p: KinectParams, eps_rot, eps_trans) -> Registration:
    """Scale the standard draws by the registration sigmas (reparameterised, differentiable)."""
    R = jax.vmap(camera.small_rotation)(p.registration_rot_rad * eps_rot)
    return Registration(R=R, t_m=p.registration_trans_m * eps_trans)


def apply_registration(reg_R, reg_t, centre, point):
    """The registered (erroneous) world position of a true world point (one camera)."""
    return centre + reg_R @ (point - centre) + reg_t


def depth_sigma_m(p: KinectParams, depth_m):
    """Axial ToF noise sigma_z(z) = a0 + a1 z + a2 z^2 [mm] -> m (Fankhauser et al. 2015)."""
    a0, a1, a2 = p.depth_noise_mm
    return jnp.maximum(a0 + a1 * depth_m + a2 * depth_m**2, 0.1) * 1e-3


def detect(
    p: KinectParams,
    cam_pos,
    R_world_cam,
    dirs,
    dist_m,
    hit_geom,
    target_geoms,
    edge_mask,
    bundle_radius_m,
    bundle_range_m,
    reg_R,
    reg_t,
    key,
) -> detection.Detection:
    """One Kinect's detection from its ray bundle (dirs (R, 3), first hits dist/geom (R,))."""
    k_noise, k_smear = jax.random.split(key)
    points, p_cam, keep, depth = detection.visible_points(
        dist_m,
        hit_geom,
        target_geoms,
        dirs,
        cam_pos,
        R_world_cam,
        p.tan_half_h,
        p.tan_half_v,
        p.range_min_m,
        p.range_max_m,
    )
    # Axial noise along each ray, and silhouette pixels smeared towards the background.
    along = depth_sigma_m(p, depth) * jax.random.normal(k_noise, depth.shape)
    along = along + edge_mask * p.edge_smear_m * jax.random.uniform(k_smear, depth.shape)
    points = points + along[:, None] * dirs
    centroid, n = detection.masked_mean(points, keep)
    pixels = detection.pixel_count(n, dirs.shape[0], bundle_radius_m, bundle_range_m, p.pixel_sr)
    reported = apply_registration(reg_R, reg_t, p.calibration_centre_m, centroid)
    detected = (pixels >= p.min_pixels) & (n > 0)
    return detection.Detection(
        position_m=jnp.where(detected, reported, 0.0),
        detected=detected,
        pixels=pixels,
        range_m=jnp.where(detected, jnp.linalg.norm(reported - cam_pos), detection.NOT_SEEN_RANGE_M),
        rays=n.astype(jnp.int32),
    )
