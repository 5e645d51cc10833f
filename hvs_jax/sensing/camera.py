"""Pinhole camera geometry shared by the Kinect and stereo models.

Camera frame as MuJoCo's: x right, y up, the camera looks along -z. Depth is the distance
along the optical axis.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from hvs_jax.vec import safe_normalize


def sunflower(n: int) -> np.ndarray:
    """n points spread evenly over the unit disk (Vogel's spiral), (n, 2); static."""
    k = np.arange(n) + 0.5
    r = np.sqrt(k / n)
    theta = k * np.pi * (3.0 - np.sqrt(5.0))
    return np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1).astype(np.float32)


def bundle_dirs(cam_pos, aim_m, radius_m, pattern, angle_rad):
    """Ray directions from cam_pos through a disk of radius_m at aim_m, facing the camera.

    The disk pattern (R, 2) is rotated by angle_rad about the line of sight, so that the
    samples move from detection to detection. Returns (R, 3) unit vectors.
    """
    view = safe_normalize(aim_m - cam_pos)
    helper = jnp.where(jnp.abs(view[2]) < 0.9, jnp.array([0.0, 0.0, 1.0]), jnp.array([1.0, 0.0, 0.0]))
    e1 = safe_normalize(jnp.cross(view, helper))
    e2 = jnp.cross(view, e1)
    c, s = jnp.cos(angle_rad), jnp.sin(angle_rad)
    uv = pattern @ jnp.array([[c, s], [-s, c]])
    pts = aim_m + radius_m * (uv[:, :1] * e1 + uv[:, 1:] * e2)
    return safe_normalize(pts - cam_pos)


def to_camera(p_world, cam_pos, R_world_cam):
    """World point(s) (..., 3) into the camera frame."""
    return (p_world - cam_pos) @ R_world_cam


def frustum_margin_m(p_cam, tan_half_h, tan_half_v, near_m, far_m):
    """Signed distance [m] from a camera-frame point to the frustum boundary (> 0 inside).

    The minimum over the six planes: near, far and the four side planes, each side distance
    measured perpendicular to its plane. Used with the hysteresis of paper Sec. 2.1.
    """
    depth = -p_cam[..., 2]
    cos_h = 1.0 / jnp.sqrt(1.0 + tan_half_h**2)
    cos_v = 1.0 / jnp.sqrt(1.0 + tan_half_v**2)
    side_h = (depth * tan_half_h - jnp.abs(p_cam[..., 0])) * cos_h
    side_v = (depth * tan_half_v - jnp.abs(p_cam[..., 1])) * cos_v
    return jnp.minimum(jnp.minimum(depth - near_m, far_m - depth), jnp.minimum(side_h, side_v))


def pixel_solid_angle(fov_h_rad, fov_v_rad, width_px, height_px):
    """Solid angle of one pixel near the image centre [sr]."""
    return (2 * jnp.tan(fov_h_rad / 2) / width_px) * (2 * jnp.tan(fov_v_rad / 2) / height_px)


def small_rotation(omega_rad):
    """Rotation matrix of a rotation vector (3,) by Rodrigues' formula, NaN-free at zero."""
    theta2 = jnp.sum(omega_rad**2)
    theta = jnp.sqrt(jnp.where(theta2 > 1e-12, theta2, 1.0))
    small = theta2 <= 1e-12
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / (theta * theta))
    K = jnp.array(
        [[0.0, -omega_rad[2], omega_rad[1]], [omega_rad[2], 0.0, -omega_rad[0]], [-omega_rad[1], omega_rad[0], 0.0]]
    )
    return jnp.eye(3) + a * K + b * (K @ K)
