"""The arm as a serial hinge chain, read once from the compiled MjModel: FK and Jacobian in pure jnp.

The IK (Eq. 2, Sec. 2.3) needs only the tip pose and its geometric Jacobian, but every
mjx.kinematics pass walks the whole workcell (cameras, targets, operator, tools). The arm is
a plain chain of hinges, so `chain_from_workcell` reads, on the host and once, the fixed
parts of that chain out of the compiled model -- the world pose of the body above the first
joint, each joint body's pose in its parent (jointless bodies in between folded in), the
joint anchors and axes in their bodies, and the sites' offsets in the last joint body -- and
`fk` / `fk_and_jacobian` redo MuJoCo's mj_kinematics recursion on just those bodies:

    xpos_b = xpos_parent + xmat_parent @ body_pos,    xmat_b = xmat_parent @ body_rot
    anchor = xpos_b + xmat_b @ jnt_pos,              axis = xmat_b @ jnt_axis
    xmat_b = xmat_b @ rot(jnt_axis, q - qpos0),      xpos_b = anchor - xmat_b @ jnt_pos

so they are the same kinematics as MJX and MuJoCo C (to float32 rounding), and the
Jacobian columns are mj_jacSite's for a hinge: [axis x (p_site - anchor); axis].

Everything in a `Chain` is static numpy; the functions are pure, float32, jit- and
vmap-able, and specialise at trace time on the static structure (unit joint axes turn the
joint rotation into a two-column update, zero and unit entries drop out).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from hvs_jax.workcell import Workcell

_SNAP = 1e-12  # host constants this close to 0 or +-1 are taken as exactly that


@dataclass(frozen=True, eq=False)
class Chain:
    """The fixed geometry of a serial hinge chain; static numpy, hashes by identity.

    n hinges, in order from the root outwards; one body per hinge.
    """

    root_pos: np.ndarray  # (3,) world position of the body above the first hinge body
    root_rot: np.ndarray  # (3, 3) its world rotation (columns: local axes in the world)
    link_pos: np.ndarray  # (n, 3) each hinge body's position in the previous one (root first)
    link_rot: np.ndarray  # (n, 3, 3) its rotation in the previous one
    jnt_pos: np.ndarray  # (n, 3) the hinge anchor in its body
    jnt_axis: np.ndarray  # (n, 3) the unit hinge axis in its body
    jnt_qposadr: np.ndarray  # (n,) int, the hinge's qpos address in the model
    q_index: np.ndarray  # (n,) int, the hinge's index in the arm vector q (6,) = Jacobian column
    qpos0: np.ndarray  # (n,) the reference angle: MuJoCo turns a hinge by qpos - qpos0
    site_link: dict  # site id -> index of the hinge body it is fixed to
    site_pos: dict  # site id -> (3,) position in that body
    site_rot: dict  # site id -> (3, 3) rotation in that body
    body_names: tuple  # names of the hinge bodies, root outwards (for reports)

    @property
    def n(self) -> int:
        return len(self.jnt_qposadr)


# ------------------------------------------------------------------------ host side


def _quat2mat(quat) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, np.float64))
    return mat.reshape(3, 3)


def _snap(x: np.ndarray) -> np.ndarray:
    x = np.array(x, np.float64)
    for v in (0.0, 1.0, -1.0):
        x[np.abs(x - v) < _SNAP] = v
    return x


def _path_to_world(m: mujoco.MjModel, body: int) -> list[int]:
    """Body ids from `body` up to (excluding) the world body."""
    path = []
    while body > 0:
        path.append(body)
        body = int(m.body_parentid[body])
    return path


def _compose(m: mujoco.MjModel, bodies) -> tuple[np.ndarray, np.ndarray]:
    """(pos, rot) of the last of `bodies` in the parent of the first; all must be jointless."""
    pos, rot = np.zeros(3), np.eye(3)
    for b in bodies:
        if m.body_jntnum[b] != 0 or m.body_mocapid[b] >= 0:
            raise ValueError(f"body {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b)!r} is not fixed")
        pos = pos + rot @ m.body_pos[b]
        rot = rot @ _quat2mat(m.body_quat[b])
    return pos, rot


def chain_from_model(m: mujoco.MjModel, arm_qpos, sites) -> Chain:
    """The hinge chain holding `sites` (site ids, all below the same last hinge body).

    `arm_qpos` is the qpos address of each entry of the arm vector q; every hinge on the
    chain must be one of them and every one of them on the chain.
    """
    sites = [int(s) for s in sites]
    if not sites:
        raise ValueError("need at least one site")
    path = _path_to_world(m, int(m.site_bodyid[sites[0]]))[::-1]  # root outwards
    hinge_bodies = [b for b in path if m.body_jntnum[b] > 0]
    if not hinge_bodies:
        raise ValueError("the site's body has no joint above it")
    name = lambda b: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b)  # noqa: E731
    for b in hinge_bodies:
        j = int(m.body_jntadr[b])
        if m.body_jntnum[b] != 1 or m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            raise ValueError(f"body {name(b)!r} must hold exactly one hinge")
        if m.body_mocapid[b] >= 0:
            raise ValueError(f"body {name(b)!r} is a mocap body")
    first = path.index(hinge_bodies[0])
    root_pos, root_rot = _compose(m, path[:first])

    link_pos, link_rot = [], []
    prev = first - 1
    for b in hinge_bodies:
        k = path.index(b)
        pos, rot = _compose(m, path[prev + 1:k])  # jointless bodies in between
        link_pos.append(pos + rot @ m.body_pos[b])
        link_rot.append(rot @ _quat2mat(m.body_quat[b]))
        prev = k
    joints = [int(m.body_jntadr[b]) for b in hinge_bodies]
    qposadr = np.array([m.jnt_qposadr[j] for j in joints], np.int32)
    arm_qpos = [int(a) for a in arm_qpos]
    if sorted(qposadr.tolist()) != sorted(arm_qpos) or len(set(arm_qpos)) != len(arm_qpos):
        raise ValueError(f"the chain's hinges (qpos {qposadr.tolist()}) are not the arm's ({arm_qpos})")
    q_index = np.array([arm_qpos.index(int(a)) for a in qposadr], np.int32)
    axis = np.array([m.jnt_axis[j] for j in joints], np.float64)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)

    last = hinge_bodies[-1]
    site_link, site_pos, site_rot = {}, {}, {}
    for s in sites:
        sub = _path_to_world(m, int(m.site_bodyid[s]))[::-1]
        if last not in sub:
            raise ValueError(f"site {s} is not below the chain's last hinge body {name(last)!r}")
        pos, rot = _compose(m, sub[sub.index(last) + 1:])
        site_link[s] = len(hinge_bodies) - 1
        site_pos[s] = _snap(pos + rot @ m.site_pos[s])
        site_rot[s] = _snap(rot @ _quat2mat(m.site_quat[s]))

    return Chain(
        root_pos=_snap(root_pos), root_rot=_snap(root_rot),
        link_pos=_snap(np.array(link_pos)), link_rot=_snap(np.array(link_rot)),
        jnt_pos=_snap(np.array([m.jnt_pos[j] for j in joints], np.float64)), jnt_axis=_snap(axis),
        jnt_qposadr=qposadr, q_index=q_index,
        qpos0=np.array([m.qpos0[a] for a in qposadr], np.float64),
        site_link=site_link, site_pos=site_pos, site_rot=site_rot,
        body_names=tuple(name(b) for b in hinge_bodies),
    )


def chain_from_workcell(wc: Workcell) -> Chain:
    """The UR10's chain (shoulder_link ... wrist_3_link) with the flange and every tool tip site."""
    sites = [wc.ids.flange_site, *wc.ids.tip_sites.values()]
    return chain_from_model(wc.mj_model, wc.ids.arm_qpos, sites)


# ------------------------------------------------------------------------ traced side
# Unrolled to scalars: a vector is a tuple of 3 entries, a rotation a 3x3 tuple of rows,
# each entry either a Python float (static, from the Chain) or a traced float32 scalar.
# Static zeros and ones drop out at trace time, and under vmap every traced entry is one
# contiguous (batch,) array, so XLA fuses the whole pass into a few elementwise loops
# (matrix-shaped (batch, 3, 3) values with strided slices and stacks cost ~3x more on CPU).


def _static(x) -> bool:
    return isinstance(x, float)


def _mul(a, b):
    if _static(a) and _static(b):
        return a * b
    if _static(b):
        a, b = b, a
    if _static(a):
        if a == 0.0:
            return 0.0
        if a == 1.0:
            return b
        if a == -1.0:
            return -b
        return np.float32(a) * b
    return a * b


def _add(a, b):
    if _static(a) and a == 0.0:
        return b
    if _static(b) and b == 0.0:
        return a
    if _static(a) and _static(b):
        return a + b
    if _static(a):
        a = np.float32(a)
    if _static(b):
        b = np.float32(b)
    return a + b


def _sub(a, b):
    return _add(a, _mul(-1.0, b))


def _dot(u, v):
    out = 0.0
    for a, b in zip(u, v):
        out = _add(out, _mul(a, b))
    return out


def _matvec(R, v):
    return tuple(_dot(row, v) for row in R)


def _matmul(R, M):
    cols = tuple(zip(*M))
    return tuple(tuple(_dot(row, col) for col in cols) for row in R)


def _vadd(u, v):
    return tuple(_add(a, b) for a, b in zip(u, v))


def _vsub(u, v):
    return tuple(_sub(a, b) for a, b in zip(u, v))


def _cross(u, v):
    return (_sub(_mul(u[1], v[2]), _mul(u[2], v[1])),
            _sub(_mul(u[2], v[0]), _mul(u[0], v[2])),
            _sub(_mul(u[0], v[1]), _mul(u[1], v[0])))


def _const_vec(v: np.ndarray):
    return tuple(float(x) for x in v)


def _const_mat(M: np.ndarray):
    return tuple(tuple(float(x) for x in row) for row in M)


def _hinge(R, axis: np.ndarray, c, s):
    """R @ rot(axis, angle) given c, s = cos, sin(angle): a two-column update when axis is
    +-e_k, Rodrigues otherwise."""
    k = int(np.argmax(np.abs(axis)))
    if np.count_nonzero(axis) == 1 and abs(axis[k]) == 1.0:  # a snapped unit axis
        s = s if axis[k] > 0 else -s
        i, j = (k + 1) % 3, (k + 2) % 3  # (i, j, k) cyclic: rot_k maps e_i -> c e_i + s e_j
        out = [list(row) for row in R]
        for r in range(3):
            out[r][i] = _add(_mul(c, R[r][i]), _mul(s, R[r][j]))
            out[r][j] = _sub(_mul(c, R[r][j]), _mul(s, R[r][i]))
        return tuple(tuple(row) for row in out)
    # rot = c I + s [u]x + (1 - c) u u^T
    u = _const_vec(axis)
    skew = ((0.0, -u[2], u[1]), (u[2], 0.0, -u[0]), (-u[1], u[0], 0.0))
    uut = tuple(tuple(a * b for b in u) for a in u)
    omc = 1.0 - c
    rot = tuple(tuple(_add(_add(c if r == col else 0.0, _mul(s, skew[r][col])), _mul(omc, uut[r][col]))
                      for col in range(3)) for r in range(3))
    return _matmul(R, rot)


def _check_site(chain: Chain, site: int) -> int:
    site = int(site)
    if site not in chain.site_pos:
        raise ValueError(f"site {site} is not on this chain (sites {sorted(chain.site_pos)})")
    return site


def _array(entries, shape):
    flat = [jnp.asarray(np.float32(x)) if _static(x) else x for x in entries]
    return jnp.stack(jnp.broadcast_arrays(*flat)).reshape(shape)


def _forward(chain: Chain, q: jax.Array, site: int, with_jac: bool):
    q = jnp.asarray(q, jnp.float32)
    if q.shape != (len(chain.q_index),):
        raise ValueError(f"q must have shape ({len(chain.q_index)},), got {q.shape}")
    site = _check_site(chain, site)
    last = chain.site_link[site]
    pos, R = _const_vec(chain.root_pos), _const_mat(chain.root_rot)
    angles = q[np.asarray(chain.q_index)] - np.asarray(chain.qpos0, np.float32)
    cos, sin = jax.lax.optimization_barrier((jnp.cos(angles), jnp.sin(angles)))
    axes, anchors = [], []
    for i in range(last + 1):
        pos = _vadd(pos, _matvec(R, _const_vec(chain.link_pos[i])))
        R = _matmul(R, _const_mat(chain.link_rot[i]))
        jp = _const_vec(chain.jnt_pos[i])
        anchor = _vadd(pos, _matvec(R, jp))
        axes.append(_matvec(R, _const_vec(chain.jnt_axis[i])))
        anchors.append(anchor)
        R = _hinge(R, chain.jnt_axis[i], cos[i], sin[i])
        if any(x != 0.0 for x in jp):
            pos = _vsub(anchor, _matvec(R, jp))
    p_site = _vadd(pos, _matvec(R, _const_vec(chain.site_pos[site])))
    rot = _matmul(R, _const_mat(chain.site_rot[site]))
    pos_out, rot_out = _array(p_site, (3,)), _array([x for row in rot for x in row], (3, 3))
    if not with_jac:
        return pos_out, rot_out
    n = len(chain.q_index)
    cols = [((0.0,) * 3, (0.0,) * 3)] * n
    for i in range(last + 1):
        cols[int(chain.q_index[i])] = (_cross(axes[i], _vsub(p_site, anchors[i])), axes[i])
    jac = [cols[c][0][r] for r in range(3) for c in range(n)] + [cols[c][1][r] for r in range(3) for c in range(n)]
    return pos_out, rot_out, _array(jac, (6, n))


def fk(chain: Chain, q: jax.Array, site: int):
    """World pose of `site` (a site id of the chain) at arm joints q (6,): pos (3,), rot (3, 3)."""
    return _forward(chain, q, site, with_jac=False)


def fk_and_jacobian(chain: Chain, q: jax.Array, site: int):
    """pos (3,), rot (3, 3) and the geometric Jacobian (6, 6) [v; w] (world frame) of `site`.

    Columns follow the arm vector q, as mj_jacSite's first 6 columns: [v; w] = J @ qdot.
    """
    return _forward(chain, q, site, with_jac=True)
