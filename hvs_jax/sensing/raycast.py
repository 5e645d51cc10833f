"""Analytic ray casting of a camera's ray bundle, equivalent to `mujoco.mjx.ray` but cheaper.

`mjx.ray` maps every ray into every geom's frame and runs each primitive test as a vmapped
scalar function; a camera casts R rays from one centre, so here the origin goes into each
geom frame once and the directions once per (ray, geom), and each primitive type is tested
as one (G_type, R) array expression (~8x faster than mjx.ray on the default workcell's 34
camera-visible geoms; `python -m benchmarks.raycast` from a checkout).

Semantics are mjx.ray's (mujoco-mjx 3.17, `mjx/_src/ray.py`): `dist` is the ray parameter
t >= 0 of the nearest hit, at origin + t * dir (the distance in m when `dir` is a unit
vector); a ray starting inside a sphere, capsule, ellipsoid or box reports where it leaves
it; a plane is seen from its front side only and within its size rectangle (size <= 0:
unbounded); misses give dist -1 and geom id -1; exact ties go to the first geom in mjx's
order (type PLANE, SPHERE, CAPSULE, ELLIPSOID, BOX, then id).

Which geoms take part is fixed on the host by `ray_scene` (geom groups, excluded geoms and
bodies, transparency), as mjx.ray's `geomgroup`/`flg_static`/`bodyexclude` are static too.

Differences from mjx.ray:
- numerics: quadric discriminants are computed as a r^2 - |v x p|^2 rather than b^2 - a c,
  which cancels catastrophically in float32 for a camera metres away from a small or thin
  geom. Against MuJoCo C's float64 `mj_ray` this caster agrees to ~2e-6 m, where mjx.ray
  is off by up to ~4e-4 m on grazing hits (thin ellipsoids) and can miss a grazed ball;
- a zero-length direction misses (mjx.ray reports a far box hit), and so does any ray
  with a NaN in its inputs;
- transparency is read from the host model (mjx.ray reads the traced rgba);
- cylinders, meshes, height fields and SDFs are refused rather than skipped (cylinders,
  height fields) or triangle-tested (meshes).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

MINVAL = mujoco.mjMINVAL  # 1e-15, mjx.ray's threshold on discriminants and directions
GeomT = mujoco.mjtGeom
SUPPORTED = tuple(
    int(t)
    for t in (GeomT.mjGEOM_PLANE, GeomT.mjGEOM_SPHERE, GeomT.mjGEOM_CAPSULE, GeomT.mjGEOM_ELLIPSOID, GeomT.mjGEOM_BOX)
)  # mjx.ray's order
# Groups a camera sees by default (workcell.xml): 0 cell and arm, 1 touch tool, 4 targets,
# 5 operator.
DEFAULT_GROUPS = (0, 1, 4, 5)


@dataclass(frozen=True, eq=False)
class RayScene:
    """The geoms a ray bundle can hit, split by primitive type; static, hashed by identity.

    Per type, `*_ids` are geom ids (ascending) and the size arrays hold what the test needs,
    all numpy; `ids` is every selected geom in mjx.ray's order (the candidate order of
    `cast`, which breaks exact ties).
    """

    ngeom: int  # geoms in the model (rows of geom_xpos)
    groups: tuple  # geom groups included
    plane_ids: np.ndarray  # (Np,)
    plane_half_m: np.ndarray  # (Np, 2) half extents of the rendered rectangle, <= 0 unbounded
    sphere_ids: np.ndarray  # (Ns,)
    sphere_radius_m: np.ndarray  # (Ns,)
    capsule_ids: np.ndarray  # (Nc,)
    capsule_radius_m: np.ndarray  # (Nc,)
    capsule_half_length_m: np.ndarray  # (Nc,) half length of the cylinder part, along local z
    ellipsoid_ids: np.ndarray  # (Ne,)
    ellipsoid_inv_size: np.ndarray  # (Ne, 3) 1 / semi-axes, 1/m
    box_ids: np.ndarray  # (Nb,)
    box_half_m: np.ndarray  # (Nb, 3) half extents

    @property
    def ids(self) -> np.ndarray:
        return np.concatenate(
            [self.plane_ids, self.sphere_ids, self.capsule_ids, self.ellipsoid_ids, self.box_ids]
        ).astype(np.int32)

    @property
    def size(self) -> int:
        return int(self.ids.size)

    @property
    def geomgroup_mask(self) -> tuple:
        """The same group filter as mjx.ray's `geomgroup` argument (a 0/1 mask per group)."""
        return group_mask(self.groups)


def group_mask(groups: Iterable[int]) -> tuple:
    """mjx.ray / mj_ray `geomgroup` mask (one 0/1 entry per group) from a list of group ids."""
    groups = tuple(int(g) for g in groups)
    return tuple(int(g in groups) for g in range(mujoco.mjNGROUP))


def _resolve(m: mujoco.MjModel, kind, items, what: str) -> set:
    if isinstance(items, (str, int, np.integer)):
        items = (items,)
    out = set()
    for it in items:
        if isinstance(it, str):
            i = mujoco.mj_name2id(m, kind, it)
            if i < 0:
                raise ValueError(f"ray_scene: the model has no {what} named {it!r}")
        else:
            i = int(it)
            n = m.ngeom if kind == mujoco.mjtObj.mjOBJ_GEOM else m.nbody
            if not 0 <= i < n:
                raise ValueError(f"ray_scene: {what} id {i} out of range [0, {n})")
        out.add(i)
    return out


def ray_scene(
    wc,
    groups: Iterable[int] = DEFAULT_GROUPS,
    exclude_geoms: Iterable = (),
    exclude_bodies: Iterable = (),
    include_static: bool = True,
) -> RayScene:
    """The geoms of workcell `wc` (or an `mujoco.MjModel`) that `cast` tests, built on the host.

    Same filter as `mjx.ray(m, d, pnt, vec, geomgroup=group_mask(groups),
    flg_static=include_static, bodyexclude=exclude_bodies)`, plus `exclude_geoms` (ids or
    names; bodies too may be named). Transparent geoms (alpha 0) are skipped, as mjx.ray
    does. Raises ValueError if a selected geom is a cylinder, mesh, height field or SDF.
    """
    m = getattr(wc, "mj_model", wc)
    groups = tuple(sorted({int(g) for g in groups}))
    if any(not 0 <= g < mujoco.mjNGROUP for g in groups):
        raise ValueError(f"ray_scene: geom groups must be in [0, {mujoco.mjNGROUP}), got {groups}")
    bad_geoms = _resolve(m, mujoco.mjtObj.mjOBJ_GEOM, exclude_geoms, "geom")
    bad_bodies = _resolve(m, mujoco.mjtObj.mjOBJ_BODY, exclude_bodies, "body")

    keep = np.isin(m.geom_group, groups)
    if not include_static:
        keep &= m.body_weldid[m.geom_bodyid] != 0
    keep &= ~np.isin(m.geom_bodyid, list(bad_bodies))
    keep &= ~np.isin(np.arange(m.ngeom), list(bad_geoms))
    matid = m.geom_matid
    alpha = np.where(matid >= 0, m.mat_rgba[np.maximum(matid, 0), 3] if m.nmat else 1.0, m.geom_rgba[:, 3])
    keep &= alpha != 0

    unsupported = [i for i in np.flatnonzero(keep) if int(m.geom_type[i]) not in SUPPORTED]
    if unsupported:
        desc = ", ".join(
            f"{mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or f'geom {i}'} "
            f"({GeomT(m.geom_type[i]).name[7:].lower()})"
            for i in unsupported
        )
        raise ValueError(
            f"ray_scene: the analytic caster handles spheres, capsules, ellipsoids, boxes and "
            f"planes only; selected geoms of another type: {desc}. Rebuild them from those "
            f"primitives, or leave them out with exclude_geoms or groups."
        )

    def of(t):
        return np.flatnonzero(keep & (m.geom_type == t)).astype(np.int32)

    size = np.asarray(m.geom_size, np.float64)  # cast to the rays' dtype where used
    P, S, C, E, B = (of(t) for t in SUPPORTED)
    return RayScene(
        ngeom=int(m.ngeom),
        groups=groups,
        plane_ids=P,
        plane_half_m=size[P, :2].reshape(-1, 2),
        sphere_ids=S,
        sphere_radius_m=size[S, 0],
        capsule_ids=C,
        capsule_radius_m=size[C, 0],
        capsule_half_length_m=size[C, 1],
        ellipsoid_ids=E,
        ellipsoid_inv_size=(1.0 / size[E, :3]).reshape(-1, 3),
        box_ids=B,
        box_half_m=size[B, :3].reshape(-1, 3),
    )


# ----------------------------------------------------------------------------- the core
# Shapes: R rays, G geoms of one type, laid out (G, R) so that the rays are the minor axis
# that the CPU vectorises over. d: three (1, R) world direction components; v: three (G, R)
# directions in the geom frames; p: three (G, 1) coordinates of the origin in the geom frames.
#
# Every test returns the hit parameter as ONE division num / den (den > 0) at its very end,
# and decides everything before it (which root, which face, inside or out) by signs and
# cross-multiplied comparisons, so that each sqrt and division has a single user. XLA:CPU
# does not fuse a division or sqrt that has several users, and splits the loop there
# instead; written this way each primitive type is one fused, vectorised loop whose (G, R)
# result is materialised once (measured ~4x faster than the textbook form on the workcell).
# Misses are the finite BIG (not inf), so neither values nor gradients pick up NaN.


def _big(dtype):
    return jnp.asarray(jnp.finfo(dtype).max, dtype)


def _hit(valid, num, den):
    """num / den where valid (den > 0 there), else BIG."""
    return jnp.where(valid, num, _big(num.dtype)) / jnp.where(valid, den, 1.0)


def _safe_den(a):
    """mjx's safe_div denominator: a, or mjMINVAL where a == 0."""
    return a + MINVAL * (a == 0)


def _root(b, c, det, far):
    """Numerator (x = num / a) and validity of a root of a x^2 + 2 b x + c = 0, a >= 0.

    `det` = b^2 - a c, passed in because each caller has a better-conditioned form of it.
    The far root x1 where `far`, else the near root x0; valid: real (det >= mjMINVAL, as mjx)
    and x >= 0, decided by signs (a > 0: x0 >= 0 iff b <= 0 and c >= 0; x1 >= 0 iff b <= 0
    or c <= 0), so the sqrt is needed only for the value.
    """
    real = det >= MINVAL
    sq = jnp.sqrt(jnp.where(real, det, 1.0))
    num = jnp.where(far, sq, -sq) - b
    nonneg = jnp.where(far, (b <= 0) | (c <= 0), (b <= 0) & (c >= 0))
    return num, real & nonneg


def _first_root(b, c, det):
    """mjx's choice for spheres and ellipsoids: x0 if x0 >= 0, else x1 (origin inside)."""
    return _root(b, c, det, far=~((b <= 0) & (c >= 0)))


def _cross_sq(v, p):
    """|v x p|^2 for three (G, R) direction and three (G, 1) origin components."""
    return (
        jnp.square(v[1] * p[2] - v[2] * p[1])
        + jnp.square(v[2] * p[0] - v[0] * p[2])
        + jnp.square(v[0] * p[1] - v[1] * p[0])
    )


def _frame(scene_ids, xpos, xmat, origin, d):
    """(p, v): the origin (3 x (G, 1)) and the directions (3 x (G, R)) in each geom frame."""
    M = xmat[scene_ids]  # (G, 3, 3), columns = geom axes in the world
    w = origin - xpos[scene_ids]  # (G, 3)
    p = [(M[:, 0, j] * w[:, 0] + M[:, 1, j] * w[:, 1] + M[:, 2, j] * w[:, 2])[:, None] for j in range(3)]
    v = [M[:, 0, j, None] * d[0] + M[:, 1, j, None] * d[1] + M[:, 2, j, None] * d[2] for j in range(3)]
    return p, v


def _col(x, dtype, k=None):
    """A static per-geom constant as a (G, 1) column."""
    x = np.asarray(x)
    return jnp.asarray(x if k is None else x[:, k], dtype)[:, None]


def _planes(scene, xpos, xmat, origin, d, dd):
    # Front side only (local vz < 0), origin above it (pz >= 0, i.e. x = -pz / vz >= 0), and
    # inside the rectangle: |p_k + x v_k| <= half_k  <=>  |p_k vz - pz v_k| <= half_k |vz|.
    p, v = _frame(scene.plane_ids, xpos, xmat, origin, d)
    valid = (v[2] <= -MINVAL) & (p[2] >= 0)
    for k in range(2):
        half = _col(scene.plane_half_m, dd.dtype, k)
        valid &= (half <= 0) | (jnp.abs(p[k] * v[2] - p[2] * v[k]) <= -half * v[2])
    return _hit(valid, jnp.broadcast_to(p[2], v[2].shape), -v[2])


def _spheres(scene, xpos, xmat, origin, d, dd):
    # Rotation invariant: tested in the world frame, no transform at all. The discriminant
    # b^2 - a c = a r^2 - |d x w|^2 has none of the cancellation of the textbook form (a far
    # camera and a grazing ray lose ~1e-4 m in float32 with it).
    w = origin - xpos[scene.sphere_ids]  # (G, 3)
    wc = [w[:, k, None] for k in range(3)]
    r = _col(scene.sphere_radius_m, dd.dtype)
    b = wc[0] * d[0] + wc[1] * d[1] + wc[2] * d[2]
    c = jnp.sum(w * w, axis=-1)[:, None] - r * r
    num, valid = _first_root(b, c, dd * r * r - _cross_sq(d, wc))
    return _hit(valid, num, jnp.broadcast_to(_safe_den(dd), num.shape))


def _ellipsoids(scene, xpos, xmat, origin, d, dd):
    # In coordinates scaled by the semi-axes the ellipsoid is the unit sphere (as mjx, whose
    # weights 1 / size^2 are these scales squared); discriminant as for spheres.
    p, v = _frame(scene.ellipsoid_ids, xpos, xmat, origin, d)
    s = [_col(scene.ellipsoid_inv_size, dd.dtype, k) for k in range(3)]
    p = [s[k] * p[k] for k in range(3)]
    v = [s[k] * v[k] for k in range(3)]
    a = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    b = p[0] * v[0] + p[1] * v[1] + p[2] * v[2]
    c = p[0] * p[0] + p[1] * p[1] + p[2] * p[2] - 1.0
    num, valid = _first_root(b, c, a - _cross_sq(v, p))
    return _hit(valid, num, _safe_den(a))


def _u_sqrt_ge(u, det, q):
    """u * sqrt(det) >= q, without the sqrt (det >= 0)."""
    cross = u * u * det
    return jnp.where(u >= 0, (q <= 0) | (cross >= q * q), (q <= 0) & (cross <= q * q))


def _capsules(scene, xpos, xmat, origin, d, dd):
    # mjx tests the round side (between the caps) and each hemispherical cap and keeps the
    # nearest t >= 0: the first crossing of the capsule's surface. A convex surface is
    # crossed once from outside (the near root of one of the three quadrics) and once from
    # inside (a far root; inside = within r of the axis segment), so exactly one quadric's
    # root is the answer: each is vetted by signs alone, and only the chosen one is solved.
    p, v = _frame(scene.capsule_ids, xpos, xmat, origin, d)
    r = _col(scene.capsule_radius_m, dd.dtype)
    h = _col(scene.capsule_half_length_m, dd.dtype)
    rho2 = p[0] * p[0] + p[1] * p[1]
    inside = rho2 + jnp.square(p[2] - jnp.clip(p[2], -h, h)) <= r * r  # (G, 1)
    sigma = jnp.where(inside, 1.0, -1.0)  # root = (sigma sqrt(det) - b) / a

    def quadric(b, c, det):  # det = b^2 - a c in a well-conditioned form
        nonneg = jnp.where(inside, (b <= 0) | (c <= 0), (b <= 0) & (c >= 0))
        return det, (det >= MINVAL) & nonneg

    # Round side, x = num / a: between the caps, |pz a + num vz| <= h a.
    a = v[0] * v[0] + v[1] * v[1]
    b = p[0] * v[0] + p[1] * v[1]
    cross = [v[1] * p[2] - v[2] * p[1], v[2] * p[0] - v[0] * p[2], v[0] * p[1] - v[1] * p[0]]
    det, ok = quadric(b, rho2 - r * r, a * r * r - cross[2] * cross[2])
    q0, u = p[2] * a - b * v[2], sigma * v[2]
    ok &= _u_sqrt_ge(u, det, -h * a - q0) & _u_sqrt_ge(-u, det, q0 - h * a)
    # Caps at z = +-h, x = num / dd: on its own half, sign (pz dd + num vz) >= h dd.
    bz = b + p[2] * v[2]
    pp = rho2 + p[2] * p[2] + h * h - r * r
    caps = []
    for sign in (1.0, -1.0):
        b_q = bz - sign * h * v[2]
        # |v x (p - sign h z)|^2, the origin seen from the cap's centre
        cross_q = jnp.square(cross[0] - sign * h * v[1]) + jnp.square(cross[1] + sign * h * v[0]) + cross[2] * cross[2]
        det_q, ok_q = quadric(b_q, pp - 2.0 * sign * h * p[2], dd * r * r - cross_q)
        ok_q &= _u_sqrt_ge(sign * u, det_q, h * dd - sign * (p[2] * dd - b_q * v[2]))
        caps.append((ok_q, b_q, det_q))
    (ok_t, b_t, det_t), (ok_b, b_b, det_b) = caps
    # mjx's precedence at (rounding-level) ties: side, then top, then bottom.
    b = jnp.where(ok, b, jnp.where(ok_t, b_t, b_b))
    det = jnp.where(ok, det, jnp.where(ok_t, det_t, det_b))
    den = jnp.where(ok, _safe_den(a), _safe_den(dd))
    ok = ok | ok_t | ok_b
    num = sigma * jnp.sqrt(jnp.where(ok, det, 1.0)) - b
    return _hit(ok, num, den)


def _boxes(scene, xpos, xmat, origin, d, dd):
    # Slab test, the nearest t >= 0 on a face as mjx's six face tests give. Per axis the
    # entry and exit parameters are e / |v| and x / |v| (|v| -> mjMINVAL when v == 0, as
    # mjx's safe_div); the largest entry and the smallest exit are found by comparing
    # fractions cross-multiplied, so only the chosen one is divided.
    p, v = _frame(scene.box_ids, xpos, xmat, origin, d)
    for k in range(3):
        half = _col(scene.box_half_m, dd.dtype, k)
        sp = jnp.where(v[k] < 0, -p[k], p[k])
        den = _safe_den(jnp.abs(v[k]))
        e, x = -half - sp, half - sp
        if k == 0:
            (ne, de), (nf, df) = (e, den), (x, den)
            continue
        later = e * de > ne * den
        ne, de = jnp.where(later, e, ne), jnp.where(later, den, de)
        sooner = x * df < nf * den
        nf, df = jnp.where(sooner, x, nf), jnp.where(sooner, den, df)
    valid = (ne * df <= nf * de) & (nf >= 0)
    enter = ne >= 0
    return _hit(valid, jnp.where(enter, ne, nf), jnp.where(enter, de, df))


_TESTS = (
    ("plane_ids", _planes),
    ("sphere_ids", _spheres),
    ("capsule_ids", _capsules),
    ("ellipsoid_ids", _ellipsoids),
    ("box_ids", _boxes),
)


def _cast_one(scene: RayScene, geom_xpos, geom_xmat, origin, dirs):
    """Unbatched core: origin (3,), dirs (R, 3) -> (dist (R,), geom_id (R,))."""
    R, dtype = dirs.shape[0], dirs.dtype
    d = [dirs[None, :, k] for k in range(3)]  # (1, R) each
    dd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    best = jnp.full((R,), _big(dtype), dtype)
    geom = jnp.full((R,), -1, jnp.int32)
    for field, fn in _TESTS:
        ids = getattr(scene, field)
        if not ids.size:
            continue
        t = fn(scene, geom_xpos, geom_xmat, origin, d, dd)  # (G, R)
        for row, gid in enumerate(ids):  # mjx's order; strict < keeps the first of a tie
            closer = t[row] < best
            best = jnp.where(closer, t[row], best)
            geom = jnp.where(closer, jnp.int32(gid), geom)
    # A zero-length direction hits nothing (mjx.ray would report a far box face), nor does
    # one that is not finite.
    hit = (best < _big(dtype)) & (dd[0] > MINVAL) & jnp.isfinite(dd[0])
    return jnp.where(hit, best, -1.0), jnp.where(hit, geom, -1)


def _prepare(scene, geom_xpos, geom_xmat, origin, dirs):
    dtype = jnp.result_type(geom_xpos, geom_xmat, origin, dirs, jnp.float32)
    geom_xpos, geom_xmat, origin, dirs = (jnp.asarray(a, dtype) for a in (geom_xpos, geom_xmat, origin, dirs))
    if geom_xmat.shape[-1] == 9:
        geom_xmat = geom_xmat.reshape(geom_xmat.shape[:-1] + (3, 3))
    g = scene.ngeom
    if geom_xpos.shape[-2:] != (g, 3) or geom_xmat.shape[-3:] != (g, 3, 3):
        raise ValueError(
            f"cast: geom_xpos must be (..., {g}, 3) and geom_xmat (..., {g}, 3, 3) "
            f"or (..., {g}, 9); got {geom_xpos.shape} and {geom_xmat.shape}"
        )
    if origin.shape[-1:] != (3,) or dirs.ndim < 2 or dirs.shape[-1] != 3:
        raise ValueError(f"cast: origin must be (..., 3) and dirs (..., R, 3); got {origin.shape} and {dirs.shape}")
    return geom_xpos, geom_xmat, origin, dirs


def cast(scene: RayScene, geom_xpos, geom_xmat, origin, dirs):
    """First hits of R rays from one origin: (dist (..., R), geom_id (..., R) int32).

    geom_xpos (..., ngeom, 3), geom_xmat (..., ngeom, 3, 3) or (..., ngeom, 9) from mjx
    Data, origin (..., 3), dirs (..., R, 3), all in the world frame; leading batch dims
    broadcast. dist is the ray parameter of the hit (m for unit dirs), -1 and id -1 on a
    miss, as mujoco.mjx.ray. Pure; jit- and vmap-able.
    """
    args = _prepare(scene, geom_xpos, geom_xmat, origin, dirs)
    fn = lambda *a: _cast_one(scene, *a)
    return jnp.vectorize(fn, signature="(g,k),(g,k,k),(k),(r,k)->(r),(r)")(*args)


def cast_many(scene: RayScene, geom_xpos, geom_xmat, origins, dirs):
    """`cast` for C cameras at once: origins (..., C, 3), dirs (..., C, R, 3) -> (..., C, R)."""
    geom_xpos, geom_xmat, origins, dirs = _prepare(scene, geom_xpos, geom_xmat, origins, dirs)
    if origins.ndim < 2 or dirs.ndim < 3 or origins.shape[-2] != dirs.shape[-3]:
        raise ValueError(
            f"cast_many: origins must be (..., C, 3) and dirs (..., C, R, 3); got {origins.shape} and {dirs.shape}"
        )
    many = jax.vmap(lambda *a: _cast_one(scene, *a), in_axes=(None, None, 0, 0))
    return jnp.vectorize(many, signature="(g,k),(g,k,k),(c,k),(c,r,k)->(c,r),(c,r)")(
        geom_xpos, geom_xmat, origins, dirs
    )
