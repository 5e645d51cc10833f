"""The IK's serial-chain FK (hvs_jax.planner.chain) against MJX and MuJoCo C.

References: hvs_jax.kinematics.pose_and_jacobian (mjx.kinematics + mjx.jac, float32, the
whole model) and MuJoCo C (mj_kinematics + mj_jacSite, float64, same model), on 64 random
joint vectors, at the flange and every tool tip, for the default workcell and one with
another mount height; and MuJoCo C on a model whose hinges were given a tilted axis, an
off-origin anchor and a nonzero qpos0, for the general branches the UR10 does not use.
"""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import oracles
import pytest

import hvs_jax  # noqa: F401  (must precede any jax import)
from hvs_jax import config as config_lib
from hvs_jax import kinematics as kin
from hvs_jax import workcell
from hvs_jax.planner import chain as chain_lib
from hvs_jax.planner import ik

POS_TOL_M = 1e-5
ROT_TOL = 1e-5
JAC_TOL = 1e-4
N_CONFIGS = 64


def _sites(wc):
    return {"flange": wc.ids.flange_site, **{f"tip_{t}": s for t, s in wc.ids.tip_sites.items()}}


def _qs(seed=0):
    return np.random.default_rng(seed).uniform(-np.pi, np.pi, (N_CONFIGS, 6)).astype(np.float32)


_mujoco_c = oracles.mujoco_site_pose_jacobian  # float64 MuJoCo C pose and mj_jacSite


def _chain_fn(ch, site):
    return jax.jit(jax.vmap(lambda q: chain_lib.fk_and_jacobian(ch, q, site)))


@pytest.fixture(scope="module")
def wc_high():
    return workcell.load(config_lib.replace(config_lib.Config(), {"workcell.mount_height_m": 1.5}))


@pytest.mark.parametrize("which", ["default", "mount_1.5m"])
def test_matches_mjx_and_mujoco_c(wc, wc_high, which):
    """pos 1e-5 m, rot 1e-5, Jacobian 1e-4 at the flange and every tip, against MJX and C."""
    w = wc if which == "default" else wc_high
    ch = chain_lib.chain_from_workcell(w)
    qs = _qs(1 if which == "default" else 2)
    sites = _sites(w)
    # every site's MJX reference in one jitted program (eager, its ops dispatch one by one: ~20 s)
    mjx_refs = jax.jit(lambda q: {name: kin.pose_and_jacobian(w, q, site) for name, site in sites.items()})(qs)
    for name, site in sites.items():
        pos, rot, jac = (np.asarray(x, np.float64) for x in _chain_fn(ch, site)(qs))
        assert pos.shape == (N_CONFIGS, 3) and rot.shape == (N_CONFIGS, 3, 3)
        assert jac.shape == (N_CONFIGS, 6, 6)
        refs = (("mjx", mjx_refs[name]), ("mujoco C", _mujoco_c(w.mj_model, qs, site)))
        for ref_name, ref in refs:
            rp, rr, rj = (np.asarray(x, np.float64) for x in ref)
            err = f"{name} vs {ref_name} ({which})"
            np.testing.assert_allclose(pos, rp, atol=POS_TOL_M, rtol=0, err_msg=err)
            np.testing.assert_allclose(rot, rr, atol=ROT_TOL, rtol=0, err_msg=err)
            np.testing.assert_allclose(jac, rj, atol=JAC_TOL, rtol=0, err_msg=err)


def test_mount_height_moves_the_root_only(wc, wc_high):
    """The chain root is read from the compiled model: 0.1 m lower mount, same links."""
    a, b = chain_lib.chain_from_workcell(wc), chain_lib.chain_from_workcell(wc_high)
    dz = wc.config.workcell.mount_height_m - 1.5
    np.testing.assert_allclose(a.root_pos - b.root_pos, [0.0, 0.0, dz], atol=1e-12)
    np.testing.assert_array_equal(a.link_pos, b.link_pos)
    np.testing.assert_array_equal(a.link_rot, b.link_rot)
    assert a.body_names == (
        "shoulder_link",
        "upper_arm_link",
        "forearm_link",
        "wrist_1_link",
        "wrist_2_link",
        "wrist_3_link",
    )
    assert a.q_index.tolist() == list(range(6))


def test_fk_is_fk_and_jacobian(wc):
    ch = chain_lib.chain_from_workcell(wc)
    qs = _qs(3)[:8]
    site = wc.ids.tip_site
    p1, r1 = jax.vmap(lambda q: chain_lib.fk(ch, q, site))(qs)
    p2, r2, _ = jax.vmap(lambda q: chain_lib.fk_and_jacobian(ch, q, site))(qs)
    np.testing.assert_array_equal(np.asarray(p1), np.asarray(p2))
    np.testing.assert_array_equal(np.asarray(r1), np.asarray(r2))
    assert p1.dtype == jnp.float32 and r1.dtype == jnp.float32


def test_general_hinges_match_mujoco_c(wc):
    """Tilted axes, anchors off the body origin and nonzero qpos0 (Rodrigues branch)."""
    m = copy.copy(wc.mj_model)
    rng = np.random.default_rng(5)
    for j in range(6):
        axis = rng.normal(size=3)
        m.jnt_axis[j] = axis / np.linalg.norm(axis)
        m.jnt_pos[j] = rng.uniform(-0.05, 0.05, 3)
        m.qpos0[j] = rng.uniform(-1.0, 1.0)
    m.jnt_axis[2] = [0.0, -1.0, 0.0]  # a negative unit axis takes the two-column branch
    sites = list(_sites(wc).values())
    ch = chain_lib.chain_from_model(m, wc.ids.arm_qpos, sites)
    qs = _qs(4)
    for site in sites:
        pos, rot, jac = (np.asarray(x, np.float64) for x in _chain_fn(ch, site)(qs))
        rp, rr, rj = _mujoco_c(m, qs, site)
        np.testing.assert_allclose(pos, rp, atol=POS_TOL_M, rtol=0)
        np.testing.assert_allclose(rot, rr, atol=ROT_TOL, rtol=0)
        np.testing.assert_allclose(jac, rj, atol=JAC_TOL, rtol=0)


def test_site_off_the_chain_is_an_error(wc):
    ch = chain_lib.chain_from_workcell(wc)
    other = next(s for s in range(wc.mj_model.nsite) if s not in ch.site_pos)
    with pytest.raises(ValueError, match="not on this chain"):
        chain_lib.fk(ch, jnp.zeros(6), other)
    with pytest.raises(ValueError, match="shape"):
        chain_lib.fk(ch, jnp.zeros(5), wc.ids.flange_site)
    with pytest.raises(ValueError, match="below the chain"):
        chain_lib.chain_from_model(wc.mj_model, wc.ids.arm_qpos, [wc.ids.flange_site, other])


def test_ik_builds_the_chain_once_per_workcell(wc, wc_high):
    assert ik.arm_chain(wc) is ik.arm_chain(wc)
    assert ik.arm_chain(wc) is not ik.arm_chain(wc_high)
    np.testing.assert_allclose(ik.arm_chain(wc_high).root_pos[2], 1.5)
