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


def test_kinects_cast_only_when_they_fire(wc):
    """Between firings the sense stage skips the Kinects' rays: the tick's own detection is blank
    (nothing detected, no rays, the failed range), the delay line holds the last fused estimate,
    and a firing tick's detection is sense_kinects' own for the same key."""
    s = sense.sensing_setup(wc, "ball")
    kp = kinect.KinectParams.from_config(wc.config)
    sp = stereo.StereoParams.from_config(wc.config)
    zeros = jnp.zeros((4, 3))
    reg, he = kinect.registration(kp, zeros, zeros), stereo.hand_eye(sp, jnp.zeros(3), jnp.zeros(3))
    q = jnp.asarray(wc.home_q)
    tip, rot = kinematics.tip_pose(wc, q)
    mocap = jnp.asarray(wc.mocap_pos0).at[:, 2].set(PARK_Z_M).at[s.target.mocap].set(tip + GAP_M * rot[:, 2])
    schedule = sense.Schedule(kinect_every=2, stereo_every=1, kinect_delay=1, stereo_delay=1)
    d = sense.scene_kinematics(wc, q, mocap)
    key = jax.random.PRNGKey(3)
    run = jax.jit(lambda st, tick: sense.sense(s, schedule, kp, sp, reg, he, st, d, tick, key))
    st0 = sense.SenseState.init(schedule)
    st1, fired = run(st0, 0)
    st2, held = run(st1, 1)
    direct = jax.jit(lambda: sense.sense_kinects(s, kp, reg, d, jax.random.split(key)[0]))()
    assert bool(fired.kinect_fresh) and not bool(held.kinect_fresh)
    assert bool(np.all(fired.kinects.detected))
    np.testing.assert_array_equal(fired.kinects.position_m, direct.position_m)
    assert not bool(np.any(held.kinects.detected)) and not bool(np.any(held.kinects.rays))
    np.testing.assert_array_equal(held.kinects.range_m, np.full(4, sense.detection.NOT_SEEN_RANGE_M, np.float32))
    # The held tick pushes the last entry again: the line's newest two rows are the fired estimate.
    np.testing.assert_array_equal(st2.kinect_buf[-1], st1.kinect_buf[-1])
    assert float(st1.kinect_buf[-1, 3]) == 1.0
