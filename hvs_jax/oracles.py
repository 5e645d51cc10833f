"""Independent references for the arm's kinematics, for the tests and `hvs bench`.

Two oracles, neither of which shares code with MJX:

- `ur10_dh_fk` / `dh_flange_world`: the published UR10 standard Denavit-Hartenberg model
  (Universal Robots' "DH parameters for calculations of kinematics and dynamics"), in
  numpy float64. It knows nothing of the MJCF but the world pose of body `ur10_base`
  (DH frame 0), so it checks the model's link numbers, its zero pose and its joint signs
  against the UR controller's convention.
- `pk_chain` / `pk_fk_and_jacobian`: pytorch-kinematics evaluating a URDF written from the
  compiled MjModel (body poses relative to their parents, joint axes, the flange site as a
  fixed child link). The numbers are the model's, the FK and Jacobian engine is not.

torch and pytorch_kinematics are imported inside the functions that need them, so this
module imports without them (they are the `[test]` extra).
"""

from __future__ import annotations

import os
import time

import mujoco
import numpy as np

# UR10 (CB3) standard DH, m and rad (Universal Robots' published table).
UR10_DH_D = (0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922)
UR10_DH_A = (0.0, -0.612, -0.5723, 0.0, 0.0, 0.0)
UR10_DH_ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)

_PK_MISSING = (
    "pytorch_kinematics (and torch) are needed for this oracle: install the test extra, "
    "`pip install torch==2.13.0` then `pip install -e .[test]`"
)


# --------------------------------------------------------------------------- DH oracle


def ur10_dh_fk(q) -> np.ndarray:
    """4x4 pose(s) of DH frame 6 (the tool flange) in DH frame 0, for joints q (..., 6).

    Standard DH: A_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i), theta_i = q_i (UR controller
    angles, no offsets). Returns (..., 4, 4) float64.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.ndim < 1 or q.shape[-1] != 6:
        raise ValueError(f"joint vectors must have shape (..., 6), got {q.shape}")
    T = np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4)).copy()
    for i in range(6):
        ct, st = np.cos(q[..., i]), np.sin(q[..., i])
        ca, sa = np.cos(UR10_DH_ALPHA[i]), np.sin(UR10_DH_ALPHA[i])
        a, d = UR10_DH_A[i], UR10_DH_D[i]
        zero, one = np.zeros_like(ct), np.ones_like(ct)
        A = np.stack(
            [
                np.stack([ct, -st * ca, st * sa, a * ct], -1),
                np.stack([st, ct * ca, -ct * sa, a * st], -1),
                np.stack([zero, zero + sa, zero + ca, zero + d], -1),
                np.stack([zero, zero, zero, one], -1),
            ],
            -2,
        )
        T = T @ A
    return T


def body_world_pose(wc, body: str) -> np.ndarray:
    """4x4 world pose of a body at the model's qpos0 (via mujoco.mj_kinematics, float64)."""
    m = wc.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    b = m.body(body).id
    T = np.eye(4)
    T[:3, :3] = d.xmat[b].reshape(3, 3)
    T[:3, 3] = d.xpos[b]
    return T


def dh_flange_world(wc, q) -> tuple[np.ndarray, np.ndarray]:
    """World pose (pos (..., 3), rot (..., 3, 3)) of DH frame 6, the DH model composed with
    the world pose of body `ur10_base` (DH frame 0; it sits above every arm joint)."""
    T = body_world_pose(wc, "ur10_base") @ ur10_dh_fk(q)
    return T[..., :3, 3], T[..., :3, :3]


# ------------------------------------------------------------------- URDF from MjModel


def _quat_to_mat(quat) -> np.ndarray:
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, dtype=np.float64))
    return R.reshape(3, 3)


def _axis_angle_to_mat(axis, angle) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, np.float64), float(angle))
    return _quat_to_mat(quat)


def _mat_to_rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll)), robust at pitch = +-pi/2."""
    pitch = np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0]))
    if np.hypot(R[0, 0], R[1, 0]) > 1e-9:
        roll = np.arctan2(R[2, 1], R[2, 2])
        yaw = np.arctan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: only roll -/+ yaw is defined; take roll = 0
        roll = 0.0
        yaw = np.arctan2(-R[0, 1], R[1, 1])
    # the UR chain has several exact pi/2 pitches: make sure the conversion held
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    back = np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])
    assert np.abs(back - R).max() < 1e-9, "rpy conversion lost precision"
    return float(roll), float(pitch), float(yaw)


def _origin(T: np.ndarray) -> str:
    xyz = " ".join(repr(float(v)) for v in T[:3, 3])
    rpy = " ".join(repr(v) for v in _mat_to_rpy(T[:3, :3]))
    return f'<origin xyz="{xyz}" rpy="{rpy}"/>'


def _transform(pos, R) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = pos
    return T


def arm_urdf(wc, end: str = "flange") -> tuple[str, str]:
    """A URDF of the kinematic path from the world to `end` (a site or body name), written
    from the compiled MjModel. Returns (urdf, end_link_name).

    Each body on the path is a link whose frame equals the MuJoCo body frame for every
    joint value: MuJoCo rotates a hinge by (qpos - qpos0) about its axis through jnt_pos,
    so the revolute joint's origin is body_pos/quat * T(jnt_pos) * R(axis, -qpos0) (and a
    fixed link T(-jnt_pos) when the joint is off the body origin); then the URDF joint
    value is qpos itself. Bodies without joints become fixed joints. A site at the end
    becomes a fixed child link named after it.
    """
    m = wc.mj_model
    site_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, end)
    if site_id >= 0:
        end_body = int(m.site_bodyid[site_id])
    else:
        end_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, end)
        if end_body < 0:
            raise ValueError(f"workcell model has no site or body named {end!r}")
    path = []
    b = end_body
    while b != 0:
        path.append(b)
        b = int(m.body_parentid[b])
    path.reverse()

    def name(b):
        return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b)

    links = ["world"]
    joints = []
    for b in path:
        parent = "world" if m.body_parentid[b] == 0 else name(m.body_parentid[b])
        T_pb = _transform(m.body_pos[b], _quat_to_mat(m.body_quat[b]))
        nj = int(m.body_jntnum[b])
        if nj == 0:
            joints.append(f'<joint name="{name(b)}_fixed" type="fixed"><parent link="{parent}"/>'
                          f'<child link="{name(b)}"/>{_origin(T_pb)}</joint>')
            links.append(name(b))
            continue
        if nj > 1 or m.jnt_type[m.body_jntadr[b]] != mujoco.mjtJoint.mjJNT_HINGE:
            raise NotImplementedError(f"body {name(b)!r}: only one hinge joint per body is supported")
        j = int(m.body_jntadr[b])
        jname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
        axis, jpos = m.jnt_axis[j].astype(np.float64), m.jnt_pos[j].astype(np.float64)
        q0 = float(m.qpos0[m.jnt_qposadr[j]])
        T_j = T_pb @ _transform(jpos, _axis_angle_to_mat(axis, -q0))
        child = name(b) if not jpos.any() else f"{name(b)}__joint"
        lo, hi = (float(v) for v in m.jnt_range[j])
        joints.append(
            f'<joint name="{jname}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
            f'{_origin(T_j)}<axis xyz="{" ".join(repr(float(v)) for v in axis)}"/>'
            f'<limit lower="{lo!r}" upper="{hi!r}" effort="0" velocity="0"/></joint>')
        links.append(child)
        if child != name(b):
            joints.append(f'<joint name="{name(b)}_from_joint" type="fixed"><parent link="{child}"/>'
                          f'<child link="{name(b)}"/>{_origin(_transform(-jpos, np.eye(3)))}</joint>')
            links.append(name(b))
    end_link = name(end_body)
    if site_id >= 0:
        T_s = _transform(m.site_pos[site_id], _quat_to_mat(m.site_quat[site_id]))
        joints.append(f'<joint name="{end}_fixed" type="fixed"><parent link="{end_link}"/>'
                      f'<child link="{end}"/>{_origin(T_s)}</joint>')
        links.append(end)
        end_link = end
    body = "\n  ".join([f'<link name="{ln}"/>' for ln in links] + joints)
    return f'<?xml version="1.0"?>\n<robot name="hvs_ur10">\n  {body}\n</robot>\n', end_link


# ---------------------------------------------------------------- pytorch-kinematics


def _import_pk():
    try:
        import pytorch_kinematics as pk
        import torch
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(_PK_MISSING) from e
    return pk, torch


def pk_chain(wc, end: str = "flange", dtype=None):
    """pytorch_kinematics SerialChain from the world frame to `end` (default: site flange).

    Built from `arm_urdf` (the compiled model's numbers); its root is the world, so
    forward_kinematics(q).get_matrix() is the world pose of `end` and its Jacobian is in the
    world frame. Joint values are qpos[0:6] in ARM_JOINTS order. dtype: torch dtype
    (default float64). Note pytorch-kinematics' URDF loader rounds each joint origin's
    rotation to float32 (~1e-7), far below the tests' tolerances.
    """
    pk, torch = _import_pk()
    from hvs_jax.workcell import ARM_JOINTS

    urdf, end_link = arm_urdf(wc, end)
    chain = pk.SerialChain(pk.build_chain_from_urdf(urdf), end_link, "world")
    chain = chain.to(dtype=torch.float64 if dtype is None else dtype)
    names = tuple(chain.get_joint_parameter_names())
    if names != ARM_JOINTS:
        raise ValueError(f"pk chain joints {names} are not the arm joints {ARM_JOINTS}")
    return chain


def pk_fk_and_jacobian(chain, q, base_world=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-frame (pos (..., 3), rot (..., 3, 3), jac (..., 6, 6)) of the chain's end, float64.

    jac rows are [v; w] (as mj_jacSite). pytorch-kinematics gives pose and Jacobian in the
    chain's base (root) frame; `base_world` is that frame's 4x4 world pose, used to carry
    both into the world (the Jacobian's blocks rotated by its rotation). Default: the
    identity, right for `pk_chain`'s chains, which are rooted at the world.
    """
    _, torch = _import_pk()
    q = np.asarray(q, dtype=np.float64)
    if q.ndim < 1 or q.shape[-1] != 6:
        raise ValueError(f"joint vectors must have shape (..., 6), got {q.shape}")
    batch = q.shape[:-1]
    th = torch.as_tensor(q.reshape(-1, 6), dtype=chain.dtype)
    with torch.no_grad():
        J, T = chain.jacobian(th, ret_eef_pose=True)
    J, T = J.cpu().numpy().astype(np.float64), T.cpu().numpy().astype(np.float64)
    T_base = np.eye(4) if base_world is None else np.asarray(base_world, np.float64)
    R0 = T_base[:3, :3]
    T = T_base @ T
    J = np.concatenate([R0 @ J[:, :3], R0 @ J[:, 3:]], axis=1)
    return (T[:, :3, 3].reshape(batch + (3,)), T[:, :3, :3].reshape(batch + (3, 3)),
            J.reshape(batch + (6, 6)))


def pk_throughput(wc, batch: int = 4096, repeats: int = 10, seed: int = 0, end: str = "flange") -> float:
    """Configurations per second of pytorch-kinematics FK + Jacobian of `end` on CPU.

    torch float32, all the cores this process may use (torch.set_num_threads, restored
    afterwards), one `jacobian(th, ret_eef_pose=True)` call per batch (pose and Jacobian
    from one FK pass, as MJX's pose_and_jacobian), after one warm-up call; the rate of the
    fastest of `repeats` calls (timeit's advice: the others measure background load). Raises
    ImportError if pytorch_kinematics (or torch) is missing.
    """
    pk, torch = _import_pk()
    if batch < 1 or repeats < 1:
        raise ValueError("batch and repeats must be at least 1")
    chain = pk_chain(wc, end, dtype=torch.float32)
    lo, hi = wc.joint_limits
    q = np.random.default_rng(seed).uniform(lo, hi, size=(batch, 6)).astype(np.float32)
    th = torch.as_tensor(q)
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    old_threads = torch.get_num_threads()
    torch.set_num_threads(cores)
    try:
        with torch.no_grad():
            chain.jacobian(th, ret_eef_pose=True)  # warm-up
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                chain.jacobian(th, ret_eef_pose=True)
                times.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(old_threads)
    return batch / min(times)
