"""The workcell model: the interface contract's names, the config applied, the cameras' view."""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from hvs_jax import config as C
from hvs_jax import workcell

QUAT_TOL = 1e-6  # the XML's written camera quaternions carry 6 decimals


def test_interface_contract(wc):
    m = wc.mj_model
    assert isinstance(m, mujoco.MjModel) and isinstance(wc.mjx_model, mjx.Model)
    assert m.site("flange").id == wc.ids.flange_site
    for i, name in enumerate(workcell.ARM_JOINTS):
        assert m.joint(name).qposadr[0] == i
    assert m.nq == 6  # the arm is the only jointed thing; targets and operator are mocap


def test_shipped_xml_is_the_default_workcell(wc):
    raw = mujoco.MjModel.from_xml_path(str(workcell.xml_path()))
    m = wc.mj_model
    np.testing.assert_allclose(raw.body_pos, m.body_pos)
    np.testing.assert_allclose(raw.cam_pos, m.cam_pos)
    np.testing.assert_allclose(raw.geom_pos, m.geom_pos, atol=1e-6)
    np.testing.assert_allclose(np.abs(np.sum(raw.geom_quat * m.geom_quat, axis=1)), 1.0, atol=QUAT_TOL)
    np.testing.assert_allclose(np.abs(np.sum(raw.cam_quat * m.cam_quat, axis=1)), 1.0, atol=QUAT_TOL)
    np.testing.assert_allclose(raw.actuator_gainprm, m.actuator_gainprm)
    np.testing.assert_allclose(raw.actuator_biasprm, m.actuator_biasprm)
    np.testing.assert_allclose(raw.jnt_range, m.jnt_range, atol=1e-6)
    assert raw.opt.timestep == m.opt.timestep and raw.opt.integrator == m.opt.integrator


def test_config_moves_the_mount():
    cfg = C.replace(C.Config(), {"workcell.mount_height_m": 1.5})
    lo, hi = workcell.load(), workcell.load(cfg)
    d_lo, d_hi = mujoco.MjData(lo.mj_model), mujoco.MjData(hi.mj_model)
    for m, d in ((lo.mj_model, d_lo), (hi.mj_model, d_hi)):
        mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(d_lo.site("flange").xpos - d_hi.site("flange").xpos, [0, 0, 0.1], atol=1e-9)


def test_kinects_look_at_the_workspace_centre(wc):
    m, d = wc.mj_model, mujoco.MjData(wc.mj_model)
    mujoco.mj_forward(m, d)  # camera poses are set in mj_camlight, not mj_kinematics
    centre = np.asarray(wc.config.workcell.kinect_look_at_m)
    for cam in wc.ids.kinect_cams:
        forward = -d.cam_xmat[cam].reshape(3, 3)[:, 2]
        to_centre = centre - d.cam_xpos[cam]
        np.testing.assert_allclose(forward, to_centre / np.linalg.norm(to_centre), atol=1e-6)
        assert m.cam_resolution[cam].tolist() == [512, 424]


def test_kinect_housings_follow_the_cameras():
    cfg = C.replace(
        C.Config(),
        {"workcell.kinect_positions_m": [[1.0, 1.3, 2.0], [-1.2, 1.2, 1.8], [-1.2, -1.2, 1.8], [1.2, -1.2, 1.8]]},
    )
    m = workcell.load(cfg).mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cam_z = d.cam_xmat[0].reshape(3, 3)[:, 2]  # points backwards, away from the scene
    np.testing.assert_allclose(
        d.geom("kinect_0_body").xpos, d.cam_xpos[0] + workcell.KINECT_HOUSING_BEHIND_M * cam_z, atol=1e-6
    )


def test_look_at_quat_is_a_rotation():
    q = workcell.look_at_quat((1, 2, 3), (0, 0, 0))
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q)
    R = R.reshape(3, 3)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(-R[:, 2], -np.array([1, 2, 3]) / np.sqrt(14), atol=1e-12)


def test_no_cylinders_and_a_material(wc):
    """mjx.ray skips cylinders and needs a material (docs/design.md, "Measured facts")."""
    m = wc.mj_model
    assert mujoco.mjtGeom.mjGEOM_CYLINDER not in set(m.geom_type)
    assert m.nmat >= 1 and np.all(m.geom_rgba[:, 3] > 0)


def test_mjx_ray_sees_the_ball(wc):
    m = wc.mjx_model
    d = jax.jit(lambda: mjx.camlight(m, mjx.kinematics(m, mjx.make_data(m))))()  # jitted: one compile, not eager ops
    ball = np.asarray(d.xpos[wc.mj_model.body("target_ball").id])
    cam = np.asarray(d.cam_xpos[wc.ids.kinect_cams[0]])
    vec = (ball - cam) / np.linalg.norm(ball - cam)
    dist, geom = jax.jit(lambda d, cam, vec: mjx.ray(m, d, cam, vec, geomgroup=(1, 0, 0, 0, 1, 0)))(d, cam, vec)
    assert int(geom) == wc.mj_model.geom("ball").id
    assert float(dist) == pytest.approx(np.linalg.norm(ball - cam) - 0.035, abs=1e-4)


def test_targets_and_tools(wc):
    assert set(wc.ids.target_mocap) == set(workcell.TARGETS)
    assert len(set(wc.ids.target_mocap.values())) == 4
    groups = {g: set(wc.mj_model.geom_group[wc.mj_model.geom_bodyid == wc.ids.tool_body]) for g in [0]}
    assert {1, 2, 3} <= groups[0]


def test_gravity_is_off_only_because_every_jointed_body_is_compensated(wc):
    """workcell.xml disables gravity (docs/physics_step.md): exact only while gravity compensation
    cancels it on every jointed body; a body that is not fully compensated is refused."""
    m = wc.mj_model
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY
    jointed = [b for b in range(1, m.nbody) if m.body_weldid[b] != 0 and m.body_mocapid[b] < 0]
    assert len(jointed) == 7 and np.all(m.body_gravcomp[jointed] == 1.0)
    bad = m.__copy__()
    bad.body_gravcomp[jointed[2]] = 0.5
    with pytest.raises(ValueError, match="forearm_link"):
        workcell._check_gravity(bad)
    workcell._check_gravity(m)
