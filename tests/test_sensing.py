"""The camera models on the workcell: detections from ray geometry, no NaN when nothing is seen."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hvs_jax import kinematics
from hvs_jax.sensing import fusion, kinect, sense, stereo
from hvs_jax.workcell import PARK_Z_M

# Registration draws and the frame noises (Kinect temporal, stereo disparity) are set to
# zero here, so the remaining errors come from the geometry, ToF noise, smear and
# quantisation: a few cm at most for the Kinects (the centroid sits toward each camera by up
# to 2/3 of the ball radius, plus up to 2 cm of silhouette smear), and for the stereo the
# same front-surface bias (2/3 r = 2.3 cm: pixels sample the sphere uniformly in image area)
# plus about one depth plane (0.69 cm) and the point noise.
KINECT_NO_REG_TOL_M = 0.04
STEREO_NO_HANDEYE_TOL_M = 0.035
GAP_M = 0.08  # ball centre ahead of the touch tip, inside the stereo's frustum


@pytest.fixture(scope="module")
def sensed(wc):
    s = sense.sensing_setup(wc, "ball")
    kp = kinect.KinectParams.from_config(wc.config)
    kp = dataclasses.replace(kp, temporal_noise_m=jnp.zeros_like(kp.temporal_noise_m))
    sp = stereo.StereoParams.from_config(wc.config)
    sp = dataclasses.replace(sp, depth_noise_m=jnp.zeros_like(sp.depth_noise_m))
    zeros = jnp.zeros((4, 3))
    reg = kinect.registration(kp, zeros, zeros)
    he = stereo.hand_eye(sp, jnp.zeros(3), jnp.zeros(3))
    q = jnp.asarray(wc.home_q)
    tip, rot = kinematics.tip_pose(wc, q)
    ball = tip + GAP_M * rot[:, 2]
    mocap = jnp.asarray(wc.mocap_pos0).at[:, 2].set(PARK_Z_M)
    seen = mocap.at[s.target.mocap].set(ball)

    @jax.jit
    def run(mocap, key):
        d = sense.scene_kinematics(wc, q, mocap)
        k1, k2 = jax.random.split(key)
        dets = sense.sense_kinects(s, kp, reg, d, k1)
        return dets, fusion.fuse(dets), sense.sense_stereo(s, sp, he, d, k2), sense.einh_margin_m(sp, d, s, ball)

    return ball, run(seen, jax.random.PRNGKey(0)), run(mocap, jax.random.PRNGKey(1))


def test_visible_ball_is_detected_by_every_camera(sensed):
    ball, (dets, (fused, ok), st, margin), _ = sensed
    assert bool(jnp.all(dets.detected)) and bool(ok)
    assert float(jnp.max(jnp.linalg.norm(dets.position_m - ball, axis=1))) < KINECT_NO_REG_TOL_M
    assert float(jnp.linalg.norm(fused - ball)) < KINECT_NO_REG_TOL_M
    assert float(margin) > 0 and bool(st.detected)
    assert float(jnp.linalg.norm(st.position_m - ball)) < STEREO_NO_HANDEYE_TOL_M


def test_kinect_centroid_is_biased_toward_the_camera(sensed, wc):
    """Only the front surface is seen: each Kinect's centroid lies nearer to it than the centre."""
    ball, (dets, *_), _ = sensed
    import mujoco

    d = mujoco.MjData(wc.mj_model)
    mujoco.mj_forward(wc.mj_model, d)
    for i, cam in enumerate(wc.ids.kinect_cams):
        to_cam = d.cam_xpos[cam] - np.asarray(ball)
        to_cam /= np.linalg.norm(to_cam)
        assert float((dets.position_m[i] - ball) @ to_cam) > 0.005


def test_nothing_seen_is_a_value_not_nan(sensed):
    _, _, (dets, (fused, ok), st, _) = sensed
    assert not bool(jnp.any(dets.detected)) and not bool(ok) and not bool(st.detected)
    for leaf in jax.tree.leaves((dets, fused, st)):
        assert bool(jnp.all(jnp.isfinite(leaf)))
