"""The scene's closed-form poses (hvs_jax.scene) against MuJoCo C and MJX.

References: MuJoCo C's mj_kinematics + mj_camlight (float64) and mjx.kinematics +
mjx.camlight (float32, the whole model), on random arm joints, mocap positions and mocap
orientations, for every body, geom, site and camera of the default workcell and of one with
another mount height.
"""

import copy

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import hvs_jax  # noqa: F401  (must precede any jax import)
from hvs_jax import config as config_lib
from hvs_jax import scene, workcell
from hvs_jax.planner import chain as chain_lib

POS_TOL_M = 1e-5  # float32 rounding over a 2 m cell is ~1e-7 m; 1e-5 leaves room, catches any wrong frame
ROT_TOL = 1e-5
N_CONFIGS = 16
FIELDS = ("xpos", "xmat", "geom_xpos", "geom_xmat", "site_xpos", "site_xmat", "cam_xpos", "cam_xmat")


def _random_states(m: mujoco.MjModel, mocap_pos0, seed: int):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (N_CONFIGS, 6)).astype(np.float32)
    mocap_pos = (mocap_pos0 + rng.normal(0.0, 0.3, (N_CONFIGS, m.nmocap, 3))).astype(np.float32)
    quat = rng.normal(size=(N_CONFIGS, m.nmocap, 4)).astype(np.float32)
    return q, mocap_pos, quat / np.linalg.norm(quat, axis=-1, keepdims=True)


def _mujoco_c(m, q, mocap_pos, mocap_quat):
    out = {f: [] for f in FIELDS}
    d = mujoco.MjData(m)
    for qi, pi, ri in zip(q, mocap_pos, mocap_quat, strict=True):
        d.qpos[:6], d.mocap_pos[:], d.mocap_quat[:] = qi, pi, ri
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        for f in FIELDS:
            out[f].append(np.array(getattr(d, f)))
    return out


def _mjx(wc, q, mocap_pos, mocap_quat):
    def one(qi, pi, ri):
        d = mjx.make_data(wc.mjx_model)
        d = d.replace(qpos=d.qpos.at[:6].set(qi), mocap_pos=pi, mocap_quat=ri)
        d = mjx.camlight(wc.mjx_model, mjx.kinematics(wc.mjx_model, d))
        return {f: getattr(d, f) for f in FIELDS}

    return jax.jit(jax.vmap(one))(q, mocap_pos, mocap_quat)


@pytest.fixture(scope="module")
def wc_moved():
    """Another mount height: the arm's base and with it every arm anchor move."""
    cfg = config_lib.replace(config_lib.Config(), {"workcell.mount_height_m": 1.5})
    return workcell.load(cfg)


@pytest.mark.parametrize("which", ["default", "mount_1.5m"])
def test_matches_mujoco_c_and_mjx(wc, wc_moved, which):
    """Every body, geom, site and camera pose within 1e-5 (m, rotation entries) of C and MJX."""
    w = wc if which == "default" else wc_moved
    m = w.mj_model
    q, mocap_pos, mocap_quat = _random_states(m, w.mocap_pos0, seed=3 if which == "default" else 4)
    r = scene.rig(w)
    got = jax.jit(jax.vmap(lambda a, b, c: scene.pose(r, a, b, c)))(q, mocap_pos, mocap_quat)
    refs = {"mujoco C": _mujoco_c(m, q, mocap_pos, mocap_quat), "mjx": _mjx(w, q, mocap_pos, mocap_quat)}
    for ref_name, ref in refs.items():
        for f in FIELDS:
            g = np.asarray(getattr(got, f), np.float64)
            want = np.asarray(ref[f], np.float64).reshape(g.shape)
            tol = ROT_TOL if f.endswith("xmat") else POS_TOL_M
            np.testing.assert_allclose(g, want, atol=tol, rtol=0, err_msg=f"{f} vs {ref_name} ({which})")


def test_mocap_orientations_are_normalised_and_default_to_the_models(wc):
    """A mocap quaternion scaled by 3 gives the unit one's pose (MuJoCo normalises); none: the model's."""
    r = scene.rig(wc)
    q, mocap_pos, mocap_quat = _random_states(wc.mj_model, wc.mocap_pos0, seed=5)
    f = jax.jit(lambda a, b, c: scene.pose(r, a, b, c))
    unit, scaled = f(q[0], mocap_pos[0], mocap_quat[0]), f(q[0], mocap_pos[0], 3.0 * mocap_quat[0])
    np.testing.assert_allclose(np.asarray(scaled.xmat), np.asarray(unit.xmat), atol=ROT_TOL, rtol=0)
    default = scene.pose(r, q[0], mocap_pos[0])
    model = f(q[0], mocap_pos[0], wc.mj_model.body_quat[wc.mj_model.body_mocapid >= 0].astype(np.float32))
    np.testing.assert_allclose(np.asarray(default.geom_xmat), np.asarray(model.geom_xmat), atol=ROT_TOL, rtol=0)


def test_a_moving_camera_or_another_joint_is_refused(wc):
    """The closed form holds only for fixed cameras and the arm's own joints: anything else is an error."""
    ch = scene.rig(wc).chain
    m = copy.copy(wc.mj_model)
    m.cam_mode[0] = mujoco.mjtCamLight.mjCAMLIGHT_TRACK
    with pytest.raises(ValueError, match="fixed"):
        scene.rig_from_model(m, ch)
    two = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody>"
        "<body name='a'><joint name='h' type='hinge'/><geom size='0.1'/><site name='s'/></body>"
        "<body name='b' pos='1 0 0'><joint name='slide' type='slide'/><geom size='0.1'/></body>"
        "</worldbody></mujoco>"
    )
    one_hinge = chain_lib.chain_from_model(two, [0], [0])
    with pytest.raises(ValueError, match="joints"):
        scene.rig_from_model(two, one_hinge)
