"""All five cameras on one scene state: ray bundles, detections, fusion (paper Sec. 2.2).

`SensingSetup` holds what is static for an experiment (the target, the ray pattern, the
geoms the rays can hit); `sense_kinects` and `sense_stereo` read the geom and camera poses
of an `mjx.Data` on which `mjx.kinematics` and `mjx.camlight` have run.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from hvs_jax.sensing import camera, kinect, raycast, stereo
from hvs_jax.sensing.detection import Detection
from hvs_jax.sensing.targets import TargetSpec, target_spec
from hvs_jax.workcell import OPERATOR_GEOM_GROUP, TARGET_GEOM_GROUP, Workcell

EDGE_RING = 0.8  # pattern radius beyond which a sample counts as a silhouette pixel


@dataclass(frozen=True, eq=False)
class SensingSetup:
    """Static sensing description of one experiment; hashed by identity."""

    target: TargetSpec
    scene: raycast.RayScene
    kinect_cams: tuple
    einh_cam: int
    pattern: np.ndarray  # (R, 2) unit-disk ray pattern
    edge_mask: np.ndarray  # (R,) 1.0 on the silhouette ring
    fusion: str


def sensing_setup(wc: Workcell, target: str, rays_per_camera: int = 16, fusion: str | None = None) -> SensingSetup:
    """The sensing of `target` in workcell `wc` (its configured tool occludes too)."""
    groups = (0, wc.ids.tool_geom_group, TARGET_GEOM_GROUP, OPERATOR_GEOM_GROUP)
    # The Kinect housings sit behind the camera centres: leave them out of the rays.
    housings = [f"kinect_{i}_body" for i in range(4)]
    scene = raycast.ray_scene(wc, groups=groups, exclude_geoms=housings)
    pattern = camera.sunflower(rays_per_camera)
    edge = (np.linalg.norm(pattern, axis=1) > EDGE_RING).astype(np.float32)
    return SensingSetup(
        target=target_spec(wc, target), scene=scene, kinect_cams=wc.ids.kinect_cams, einh_cam=wc.ids.einh_cam,
        pattern=pattern, edge_mask=edge, fusion=fusion or wc.config.master.fusion,
    )


def scene_kinematics(wc: Workcell, qpos, mocap_pos, mocap_quat=None) -> mjx.Data:
    """mjx kinematics + camera poses for arm joints qpos (6,) and mocap poses (nmocap, 3)."""
    m = wc.mjx_model
    d = mjx.make_data(m)
    d = d.replace(qpos=d.qpos.at[:6].set(qpos), mocap_pos=mocap_pos)
    if mocap_quat is not None:
        d = d.replace(mocap_quat=mocap_quat)
    return mjx.camlight(m, mjx.kinematics(m, d))


def _aim(d: mjx.Data, body: int, centre_body_m) -> jax.Array:
    """World centre of a target's bounding sphere."""
    return d.xpos[body] + d.xmat[body] @ jnp.asarray(centre_body_m)


def sense_kinects(s: SensingSetup, p: kinect.KinectParams, reg: kinect.Registration, d: mjx.Data, key) -> Detection:
    """Detections of the four Kinects, each (4, ...)."""
    cams = jnp.asarray(s.kinect_cams)
    cam_pos, cam_rot = d.cam_xpos[cams], d.cam_xmat[cams].reshape(-1, 3, 3)
    aim = _aim(d, s.target.body, s.target.etoh_centre_body_m)
    radius = s.target.etoh_radius_m
    angles = jax.random.uniform(jax.random.fold_in(key, 0), (len(s.kinect_cams),), maxval=2 * jnp.pi)
    dirs = jax.vmap(lambda c, a: camera.bundle_dirs(c, aim, radius, jnp.asarray(s.pattern), a))(cam_pos, angles)
    dist, geom = raycast.cast_many(s.scene, d.geom_xpos, d.geom_xmat, cam_pos, dirs)
    keys = jax.random.split(jax.random.fold_in(key, 1), len(s.kinect_cams))
    ranges = jnp.linalg.norm(aim - cam_pos, axis=1)
    detect = lambda *a: kinect.detect(p, a[0], a[1], a[2], a[3], a[4], s.target.etoh_geoms,
                                      jnp.asarray(s.edge_mask), radius, a[5], a[6], a[7], a[8])
    return jax.vmap(detect)(cam_pos, cam_rot, dirs, dist, geom, ranges, reg.R, reg.t_m, keys)


def sense_stereo(s: SensingSetup, p: stereo.StereoParams, he: stereo.HandEye, d: mjx.Data, key,
                 dither: bool = False) -> Detection:
    """The EinH stereo's detection (camera pose from the arm's joints through FK); `dither`
    (static): the relaxed loop's smooth depth planes (stereo.dither_depth)."""
    cam_pos, cam_rot = d.cam_xpos[s.einh_cam], d.cam_xmat[s.einh_cam].reshape(3, 3)
    aim = _aim(d, s.target.body, s.target.einh_centre_body_m)
    radius = s.target.einh_radius_m
    angle = jax.random.uniform(jax.random.fold_in(key, 0), (), maxval=2 * jnp.pi)
    dirs = camera.bundle_dirs(cam_pos, aim, radius, jnp.asarray(s.pattern), angle)
    dist, geom = raycast.cast(s.scene, d.geom_xpos, d.geom_xmat, cam_pos, dirs)
    return stereo.detect(p, cam_pos, cam_rot, dirs, dist, geom, s.target.einh_geoms, radius,
                         jnp.linalg.norm(aim - cam_pos), s.target.glossy, he, jax.random.fold_in(key, 1), dither)


def einh_margin_m(p: stereo.StereoParams, d: mjx.Data, s: SensingSetup, point_world) -> jax.Array:
    """How far inside the EinH frustum `point_world` lies, for the Master (Sec. 2.1)."""
    cam_pos, cam_rot = d.cam_xpos[s.einh_cam], d.cam_xmat[s.einh_cam].reshape(3, 3)
    return stereo.frustum_margin_m(p, cam_pos, cam_rot, point_world)
