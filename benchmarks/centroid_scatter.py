"""Noise-free per-frame scatter of each target's segmented centroid, per sensor and ray count.

    python -m benchmarks.centroid_scatter [--rays 16,32,64,128] [--frames 256] [--set SECTION.KEY=VALUE ...]

Paper Sec. 2.2: "Color segmentation finds the target's image region which gives an
associated set of 3D points, whose center of mass estimates the target 3D position." The
model samples that region with a ray bundle (`sense.sensing_setup`, `sim.kinect_rays`,
`sim.stereo_rays`; a centrally symmetric sunflower) turned at random each frame, so the
centroid can move from frame to frame even with every noise off. This script measures that
sampling scatter alone: a still target (ball, disc, mouth, glove / palm circle) at 0.30 m
from the stereo and seen by the four Kinects, every sensor noise off (Kinect ToF noise,
smear, temporal noise, registration; stereo frame and point noise, hand-eye, per-pose error,
glossy bias, depth planes), `--frames` detections
with independent bundle angles. Printed per target and ray count: the RMS distance [mm] of
each frame's centroid from their mean, for the stereo and for each Kinect that detects it
(the largest of them in `kinect_max_mm`). One JSON line per (target, rays).
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np

from hvs_jax import config as C
from hvs_jax import workcell
from hvs_jax.sensing import kinect, sense, stereo

TARGET_M = np.array([0.3, 0.45, 0.6], np.float32)  # the target body's origin, world (assumed)
STEREO_RANGE_M = 0.30  # the stereo camera's distance to the segmented region's centre
TARGETS = ("ball", "bullseye", "face", "hand")


def quiet_kinect(kp: kinect.KinectParams) -> kinect.KinectParams:
    """Every Kinect noise off: ToF noise, smear, temporal noise (registration: identity below)."""
    z = jnp.zeros_like
    return dataclasses.replace(
        kp,
        depth_noise_mm=z(kp.depth_noise_mm),
        edge_smear_m=z(kp.edge_smear_m),
        temporal_noise_m=z(kp.temporal_noise_m),
    )


def quiet_stereo(sp: stereo.StereoParams) -> stereo.StereoParams:
    """Every stereo noise off: frame and point noise, the glossy bias, and depth planes too fine to round."""
    z = jnp.zeros_like
    return dataclasses.replace(
        sp,
        depth_noise_m=z(sp.depth_noise_m),
        point_noise_m=z(sp.point_noise_m),
        glossy_probability=z(sp.glossy_probability),
        depth_planes=jnp.full_like(sp.depth_planes, 1e6),
    )


def stereo_pose(target: str, aim_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The stereo's (position, R_world_cam) STEREO_RANGE_M from the aim point, facing the target:
    from above for the palm (Sec. 3.5, "EinH camera faces down"), from -y for the others."""
    if target == "hand":
        return aim_m + np.array([0, 0, STEREO_RANGE_M], np.float32), np.eye(3, dtype=np.float32)
    # Looking along +y: camera x = world x, camera y = world z, camera -z = world +y.
    R = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float32)
    return aim_m - np.array([0, STEREO_RANGE_M, 0], np.float32), R


def scatter_mm(pos_m, ok) -> float:
    """RMS distance [mm] of the detected frames' positions (F, 3) from their mean; NaN if < 2 detect."""
    pos, ok = np.asarray(pos_m), np.asarray(ok)
    if ok.sum() < 2:
        return float("nan")
    p = pos[ok]
    return float(np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1))) * 1e3)


def measure(wc, target: str, rays: int, frames: int, seed: int = 0) -> dict:
    """The scatters [mm] of one target at one ray count (module docstring)."""
    s = sense.sensing_setup(wc, target, rays_per_camera=rays)
    mocap = jnp.asarray(wc.mocap_pos0).at[:, 2].set(workcell.PARK_Z_M).at[s.target.mocap].set(TARGET_M)
    d = sense.scene_kinematics(wc, jnp.asarray(wc.home_q), mocap)
    aim = np.asarray(d.xpos[s.target.body] + d.xmat[s.target.body] @ jnp.asarray(s.target.einh_centre_body_m))
    cam, R = stereo_pose(target, aim)
    d = dataclasses.replace(
        d,
        cam_xpos=d.cam_xpos.at[s.einh_cam].set(jnp.asarray(cam)),
        cam_xmat=d.cam_xmat.at[s.einh_cam].set(jnp.asarray(R).reshape(d.cam_xmat.shape[1:])),
    )
    kp = quiet_kinect(kinect.KinectParams.from_config(wc.config))
    sp = quiet_stereo(stereo.StereoParams.from_config(wc.config))
    reg = kinect.registration(kp, jnp.zeros((4, 3)), jnp.zeros((4, 3)))
    he = stereo.hand_eye(sp, jnp.zeros(3), jnp.zeros(3))
    keys = jax.random.split(jax.random.PRNGKey(seed), frames)
    kin = jax.jit(jax.vmap(lambda k: sense.sense_kinects(s, kp, reg, d, k)))(keys)
    st = jax.jit(jax.vmap(lambda k: sense.sense_stereo(s, sp, he, d, k)))(keys)
    per_kinect = [scatter_mm(kin.position_m[:, i], kin.detected[:, i]) for i in range(kin.position_m.shape[1])]
    seen = [x for x in per_kinect if np.isfinite(x)]
    return {
        "target": target,
        "rays": rays,
        "stereo_mm": round(scatter_mm(st.position_m, st.detected), 2),
        "stereo_detected": int(np.asarray(st.detected).sum()),
        "kinect_mm": [round(x, 2) for x in per_kinect],
        "kinect_max_mm": round(max(seen), 2) if seen else None,
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rays", default="16,32,64,128")
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--targets", default=",".join(TARGETS))
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args(argv)
    wc = workcell.load(C.with_sets(C.Config(), args.set))
    for target in args.targets.split(","):
        for rays in (int(r) for r in args.rays.split(",")):
            print(json.dumps(measure(wc, target, rays, args.frames)), flush=True)


if __name__ == "__main__":
    main()
