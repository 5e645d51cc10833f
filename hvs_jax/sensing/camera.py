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


def symmetric_sunflower(n: int) -> np.ndarray:
    """n points over the unit disk in centrally symmetric pairs, (n, 2); static: the sunflower of
    n // 2 points and their reflections through the centre (odd n: the centre too).

    A bundle through a region symmetric about its aim (a ball, a disc seen at any angle) then
    samples the region's centroid exactly, whatever the bundle's turn (antithetic sampling);
    a plain sunflower of 16 scatters ~1 mm on the ball and ~8 mm on the disc
    (benchmarks/centroid_scatter.py, docs/fidelity.md F-2.2-point-cloud)."""
    half = sunflower(n // 2)
    centre = np.zeros((n % 2, 2), np.float32)
    return np.concatenate([centre, half, -half]).astype(np.float32)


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


def frustum_plane_margins_m(p_cam, tan_half_h, tan_half_v, near_m, far_m):
    """Signed distances [m] from a camera-frame point to the frustum's planes (> 0 inside).

    Returns (near, far, side_h, side_v): depth - near, far - depth, and the distance to the
    nearer of the two left/right and of the two top/bottom planes, each measured
    perpendicular to its plane. Depth is along the optical axis (-z).
    """
    depth = -p_cam[..., 2]
    cos_h = 1.0 / jnp.sqrt(1.0 + tan_half_h**2)
    cos_v = 1.0 / jnp.sqrt(1.0 + tan_half_v**2)
    side_h = (depth * tan_half_h - jnp.abs(p_cam[..., 0])) * cos_h
    side_v = (depth * tan_half_v - jnp.abs(p_cam[..., 1])) * cos_v
    return depth - near_m, far_m - depth, side_h, side_v


def frustum_margin_m(p_cam, tan_half_h, tan_half_v, near_m, far_m):
    """Signed distance [m] from a camera-frame point to the frustum boundary (> 0 inside).

    The minimum over the six planes: near, far and the four side planes, each side distance
    measured perpendicular to its plane. Used with the hysteresis of paper Sec. 2.1.
    """
    near, far, side_h, side_v = frustum_plane_margins_m(p_cam, tan_half_h, tan_half_v, near_m, far_m)
    return jnp.minimum(jnp.minimum(near, far), jnp.minimum(side_h, side_v))


# master.hysteresis_on: which planes the 5 cm EtoH -> EinH hysteresis of Sec. 2.1 applies to.
HYSTERESIS_ON = ("depth", "frustum")


def entry_margins_m(p_cam, tan_half_h, tan_half_v, near_m, far_m, hysteresis_on: str):
    """The two margins [m] the Master's EtoH -> EinH rule tests, (..., 2): [inside, range].

    Paper Sec. 2.1: "There is a 5 cm hysteresis difference threshold when switching from
    EtoH to EinH to limit oscillation at the switching boundary." The Master enters EinH
    when inside >= 0 and range >= the hysteresis (`master.entry_slack_m`). `hysteresis_on`
    (static) reads which boundary the threshold is on:

    "depth": the abstract's "depending on the distance between the robot and target" and
      "Once the robot is close enough, the Master switches to the EinH stereo sensor": the
      threshold is a distance, on the far depth bound; inside = the margin to the near and
      the four side planes (no hysteresis there, assumed), range = far - depth. The robot
      enters EinH once it has come 5 cm closer than where the target enters the range
      (depth <= 0.40 - 0.05 m) with the target anywhere in the 45 deg view.
    "frustum": the threshold on all six planes: inside = range = `frustum_margin_m`.

    "depth" is the default: it is the reading of "depending on the distance" and "close
    enough", and of a "difference threshold" as a difference of distances (in at 35 cm, out
    at 40 cm); "mainly, on whether the target is in the view-frustum" holds for both. Under
    "frustum" the 45 deg x 31 deg view loses most of its cross-section to the threshold: at
    30 cm depth the rule fires only within |x| <= 7.0 cm, |y| <= 3.1 cm (21% of the view;
    "depth": the whole |x| < 12.4, |y| < 8.3 cm), and the disc under a tip resting on the
    bulls-eye is 4.7 cm inside the bottom plane, short of 5 cm, so after one missed stereo
    frame there the Master cannot come back to EinH (tests/test_master_margin.py).
    """
    near, far, side_h, side_v = frustum_plane_margins_m(p_cam, tan_half_h, tan_half_v, near_m, far_m)
    if hysteresis_on == "frustum":
        m = jnp.minimum(jnp.minimum(near, far), jnp.minimum(side_h, side_v))
        return jnp.stack([m, m], axis=-1)
    if hysteresis_on == "depth":
        return jnp.stack([jnp.minimum(near, jnp.minimum(side_h, side_v)), far], axis=-1)
    raise ValueError(f"hysteresis_on {hysteresis_on!r} is not one of {', '.join(HYSTERESIS_ON)}")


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
