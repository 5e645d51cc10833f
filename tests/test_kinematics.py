"""MJX kinematics of the arm against independent references.

References: MuJoCo C (mj_kinematics / mj_jacSite, float64, same model), the published
UR10 DH model (tests/oracles.py, numpy float64; checks zero pose and joint signs against
the UR controller), pytorch-kinematics on a URDF written from the compiled model (float64,
an independent FK/Jacobian engine), and finite differences of flange_pose itself.

MJX runs in float32, so the tolerances are float32-sized: positions are ~2 m from the
world origin, where one float32 ulp is 2.4e-7 m, and a dozen chained transforms
accumulate a few ulps.
"""

import jax
import numpy as np
import oracles
import pytest

import hvs_jax  # noqa: F401  (must precede any jax import)
from hvs_jax import kinematics as kin

POS_TOL_M = 1e-5  # MJX float32 vs a float64 reference, position
ROT_TOL = 1e-5  # max |element| difference of rotation matrices (~rad for small errors)
JAC_TOL = 1e-4  # max |element| difference of 6x6 Jacobians (m/rad and rad/rad)
# Central differences of float32 FK (see test_jacobian_matches_finite_differences).
FD_STEP_RAD = 1e-2
FD_TOL = 2e-4
N_CONFIGS = 64
TIP_TOUCH_M = 0.30  # tip_touch along the flange z axis (workcell.xml)
# The EinH camera is tilted about the flange x axis to look at the tool axis 0.30 m ahead of
# it: from (0, -0.1, 0.066) towards (0, 0, 0.366), i.e. along (0, 0.1, 0.3) / |.|.
EINH_VIEW_FLANGE = np.array([0.0, 0.1, 0.3]) / np.linalg.norm([0.0, 0.1, 0.3])


# ------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def fns(wc):
    """Jitted kinematics with the workcell closed over: each compiles once per shape."""
    return {
        "flange": jax.jit(lambda q: kin.flange_pose(wc, q)),
        "jac": jax.jit(lambda q: kin.site_jacobian(wc, q)),
        "tools": jax.jit(
            lambda q: (
                kin.flange_pose(wc, q),
                kin.camera_pose(wc, q),
                {t: kin.tip_pose(wc, q, t) for t in ("touch", "straw", "gripper")},
            )
        ),
    }


@pytest.fixture(scope="module")
def qs(wc):
    """N_CONFIGS joint vectors: the zero pose, home, and uniform draws in the joint limits.

    float32, so that the float64 references see exactly the q that MJX sees.
    """
    lo, hi = wc.joint_limits
    rng = np.random.default_rng(20181001)
    q = rng.uniform(lo, hi, size=(N_CONFIGS, 6)).astype(np.float32)
    q[0] = 0.0
    q[1] = wc.home_q
    return q


@pytest.fixture(scope="module")
def mjx_flange(fns, qs):
    pos, rot = fns["flange"](qs)
    return np.asarray(pos, np.float64), np.asarray(rot, np.float64)


@pytest.fixture(scope="module")
def mjx_jac(fns, qs):
    return np.asarray(fns["jac"](qs), np.float64)


def mujoco_c_site(wc, qs, site):
    """float64 MuJoCo C reference: site pos (N, 3), rot (N, 3, 3), [jacp; jacr] (N, 6, 6)."""
    return oracles.mujoco_site_pose_jacobian(wc.mj_model, qs, site, wc.ids.arm_qpos)


def rot_log(R):
    """Rotation vectors (..., 3) of rotation matrices (..., 3, 3) with angles well below pi."""
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1) / 2
    s = np.linalg.norm(w, axis=-1, keepdims=True)  # sin(angle)
    c = (np.trace(R, axis1=-2, axis2=-1)[..., None] - 1) / 2  # cos(angle)
    angle = np.arctan2(s, c)
    return w * np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 1.0)


def max_err(a, b):
    return float(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).max())


# ------------------------------------------------------------------ MJX vs MuJoCo C


def test_flange_pose_matches_mujoco_c(wc, qs, mjx_flange):
    pos_c, rot_c, _ = mujoco_c_site(wc, qs, wc.ids.flange_site)
    pos, rot = mjx_flange
    assert pos.shape == (N_CONFIGS, 3) and rot.shape == (N_CONFIGS, 3, 3)
    assert max_err(pos, pos_c) < POS_TOL_M
    assert max_err(rot, rot_c) < ROT_TOL


def test_site_jacobian_matches_mj_jac_site(wc, qs, mjx_jac):
    _, _, jac_c = mujoco_c_site(wc, qs, wc.ids.flange_site)
    assert mjx_jac.shape == (N_CONFIGS, 6, 6)
    assert max_err(mjx_jac, jac_c) < JAC_TOL


# ------------------------------------------------------------ pytorch-kinematics


def test_fk_and_jacobian_match_pytorch_kinematics(wc, qs, mjx_flange, mjx_jac):
    pytest.importorskip("pytorch_kinematics")
    chain = oracles.pk_chain(wc, "flange")
    pos_pk, rot_pk, jac_pk = oracles.pk_fk_and_jacobian(chain, qs)
    pos, rot = mjx_flange
    assert max_err(pos, pos_pk) < POS_TOL_M
    assert max_err(rot, rot_pk) < ROT_TOL
    assert max_err(mjx_jac, jac_pk) < JAC_TOL


# -------------------------------------------------------------- finite differences


def test_jacobian_matches_finite_differences(fns, qs, mjx_jac):
    """Central differences of flange_pose, 8 configurations x 6 joints x +-h.

    FK runs in float32: each evaluation carries a rounding error e ~ 2e-7 (about an ulp of
    2-m coordinates and of unit rotation entries), so the central difference is off by
    ~ e/h from rounding plus ~ h^2 |f'''|/6 from truncation (|f'''|/6 ~ 0.2 m measured for
    the linear part; the angular part has no truncation error: moving one joint turns the
    flange about a fixed world axis, so R(q+h e_i) R(q-h e_i)^T is exactly a rotation by
    2h about it). h = 1e-2 rad balances the two at ~2e-5 each (measured: max error 2e-5
    linear, 1.7e-5 angular); FD_TOL = 2e-4 leaves a 5x margin, while a wrong sign, axis or
    column of the Jacobian (errors ~0.1-1) still fails by orders of magnitude.
    """
    q = qs[:8].astype(np.float64)
    h = FD_STEP_RAD
    steps = np.eye(6) * h  # (6, 6): joint i displaced by h
    plus = (q[:, None, :] + steps).astype(np.float32)  # (8, 6, 6)
    minus = (q[:, None, :] - steps).astype(np.float32)
    # the actual float32 steps, so that rounding of q +- h does not enter the difference
    dq = (plus.astype(np.float64) - minus.astype(np.float64))[..., np.arange(6), np.arange(6)]  # (8, 6)
    p_plus, r_plus = (np.asarray(x, np.float64) for x in fns["flange"](plus.reshape(-1, 6)))
    p_minus, r_minus = (np.asarray(x, np.float64) for x in fns["flange"](minus.reshape(-1, 6)))
    lin = (p_plus - p_minus).reshape(8, 6, 3) / dq[..., None]
    # R(q+h e_i) R(q-h e_i)^T = exp([w]x dq_i) to second order, w in the world frame
    ang = rot_log(r_plus @ np.swapaxes(r_minus, -1, -2)).reshape(8, 6, 3) / dq[..., None]
    jac_fd = np.concatenate([np.swapaxes(lin, 1, 2), np.swapaxes(ang, 1, 2)], axis=1)  # (8, 6, 6)
    assert max_err(mjx_jac[:8], jac_fd) < FD_TOL


# ------------------------------------------------------------ tips and EinH camera


def test_tip_and_camera_poses(wc, fns, qs):
    q = qs[:8]
    (f_pos, f_rot), (c_pos, c_rot), tips = (
        jax.tree.map(lambda x: np.asarray(x, np.float64), o) for o in fns["tools"](q)
    )
    z = f_rot[..., :, 2]  # flange z axis in the world
    # A MuJoCo camera looks along its -z: the EinH camera looks out of the flange, towards the tool axis.
    assert max_err(-c_rot[..., :, 2], np.einsum("nij,j->ni", f_rot, EINH_VIEW_FLANGE)) < ROT_TOL
    # ... mounted 0.1 m off the tool axis (flange -y), 0.066 m out (workcell.xml).
    c_local = np.einsum("nji,nj->ni", f_rot, c_pos - f_pos)
    assert max_err(c_local, np.broadcast_to([0.0, -0.1, 0.066], c_local.shape)) < POS_TOL_M
    t_pos, t_rot = tips["touch"]
    assert max_err(t_pos, f_pos + TIP_TOUCH_M * z) < POS_TOL_M
    assert max_err(t_rot, f_rot) < ROT_TOL
    for tool, length in (("straw", 0.30), ("gripper", 0.18)):
        assert max_err(tips[tool][0], f_pos + length * z) < POS_TOL_M, tool
    # the configured tool (default config: touch) is what tip_pose gives without a tool
    assert wc.config.workcell.tool in tips


# -------------------------------------------------------------------- batch shapes


@pytest.mark.parametrize("batch", [(), (1,), (3, 2)])
def test_flange_pose_batch_shapes(wc, fns, qs, mjx_flange, batch):
    n = int(np.prod(batch, dtype=int))
    q = qs[2 : 2 + n].reshape(batch + (6,))
    pos, rot = fns["flange"](q)
    assert pos.shape == batch + (3,) and rot.shape == batch + (3, 3)
    assert pos.dtype == np.float32
    # same values as the flat batch of 64 (a different compile, so not bit-identical)
    assert max_err(np.reshape(pos, (n, 3)), mjx_flange[0][2 : 2 + n]) < POS_TOL_M
    assert max_err(np.reshape(rot, (n, 3, 3)), mjx_flange[1][2 : 2 + n]) < ROT_TOL


@pytest.mark.parametrize("shape", [(5,), (2, 7), ()])
def test_flange_pose_rejects_bad_shapes(wc, shape):
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        kin.flange_pose(wc, np.zeros(shape, np.float32))


# ------------------------------------------------------------------------ DH oracle


def test_ur10_dh_zero_pose():
    """The DH oracle itself, at q = 0: the arm stretched out along DH -x (UR10 manual)."""
    T = oracles.ur10_dh_fk(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [-0.612 - 0.5723, -0.163941 - 0.0922, 0.1273 - 0.1157], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)


def test_flange_matches_ur10_dh(wc, qs, mjx_flange):
    """Flange == DH frame 6 on every configuration, the zero pose (qs[0]) included: the
    model follows the UR controller's zero pose and joint signs."""
    pos_dh, rot_dh = oracles.dh_flange_world(wc, qs.astype(np.float64))
    pos, rot = mjx_flange
    err_zero = max_err(pos[0], pos_dh[0])
    qpos0 = wc.mj_model.qpos0[:6]
    hint = (
        (
            f" (mj_model.qpos0[:6] = {np.round(qpos0, 3).tolist()}: MuJoCo turns a hinge by "
            "qpos - qpos0, so a nonzero qpos0 moves the joint zero)"
        )
        if np.any(qpos0 != 0)
        else ""
    )
    assert err_zero < POS_TOL_M, f"zero pose: flange {err_zero:.3g} m from DH frame 6{hint}"
    assert max_err(pos, pos_dh) < POS_TOL_M, hint
    assert max_err(rot, rot_dh) < ROT_TOL, hint
