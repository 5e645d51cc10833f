"""Analytic ray casting of a camera's ray bundle, equivalent to `mujoco.mjx.ray` but cheaper.

`mjx.ray` maps every ray into every geom's frame and runs each primitive test as a vmapped
scalar function; a camera casts R rays from one centre, so here the origin goes into each
geom frame once and the directions once per (ray, geom), and each primitive type is tested
as one (R, G_type) array expression. Semantics are mjx.ray's (mujoco-mjx 3.17,
`mjx/_src/ray.py`): `dist` is the ray parameter t of the nearest hit, origin + t * dir (the
distance in m when `dir` is a unit vector), t >= 0; a ray starting inside a sphere, capsule,
ellipsoid or box reports where it leaves it; a plane is seen from its front side only and
within its size rectangle (size <= 0: unbounded); misses give dist -1 and geom id -1; ties
go to the first geom in mjx's order (type PLANE, SPHERE, CAPSULE, ELLIPSOID, BOX, then id).

Which geoms take part is fixed on the host by `ray_scene` (geom groups, excluded geoms and
bodies, transparency), as mjx.ray's `geomgroup`/`flg_static`/`bodyexclude` are static too.
Differences from mjx.ray: a zero-length direction misses (mjx.ray reports a far box hit),
transparency is read from the host model (mjx.ray reads the traced rgba), and cylinders,
meshes and height fields are refused rather than skipped or triangle-tested.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

MINVAL = mujoco.mjMINVAL  # 1e-15, mjx.ray's threshold on discriminants and directions
GeomT = mujoco.mjtGeom
SUPPORTED = tuple(int(t) for t in (GeomT.mjGEOM_PLANE, GeomT.mjGEOM_SPHERE, GeomT.mjGEOM_CAPSULE,
                                    GeomT.mjGEOM_ELLIPSOID, GeomT.mjGEOM_BOX))  # mjx.ray's order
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
    ellipsoid_inv_sq: np.ndarray  # (Ne, 3) 1 / semi-axes^2, 1/m^2
    box_ids: np.ndarray  # (Nb,)
    box_half_m: np.ndarray  # (Nb, 3) half extents

    @property
    def ids(self) -> np.ndarray:
        return np.concatenate([self.plane_ids, self.sphere_ids, self.capsule_ids,
                               self.ellipsoid_ids, self.box_ids]).astype(np.int32)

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


def ray_scene(wc, groups: Iterable[int] = DEFAULT_GROUPS, exclude_geoms: Iterable = (),
              exclude_bodies: Iterable = (), include_static: bool = True) -> RayScene:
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

    keep = np.isin(np.clip(m.geom_group, 0, mujoco.mjNGROUP - 1), groups)
    if not include_static:
        keep &= m.body_weldid[m.geom_bodyid] != 0
    keep &= ~np.isin(m.geom_bodyid, list(bad_bodies))
    keep &= ~np.isin(np.arange(m.ngeom), list(bad_geoms))
    matid = m.geom_matid
    alpha = np.where(matid >= 0, m.mat_rgba[np.maximum(matid, 0), 3] if m.nmat else 1.0,
                     m.geom_rgba[:, 3])
    keep &= alpha != 0

    unsupported = [i for i in np.flatnonzero(keep) if int(m.geom_type[i]) not in SUPPORTED]
    if unsupported:
        desc = ", ".join(
            f"{mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or f'geom {i}'} "
            f"({GeomT(m.geom_type[i]).name[7:].lower()})" for i in unsupported)
        raise ValueError(
            f"ray_scene: the analytic caster handles spheres, capsules, ellipsoids, boxes and "
            f"planes only; selected geoms of another type: {desc}. Rebuild them from those "
            f"primitives, or leave them out with exclude_geoms or groups.")

    def of(t):
        return np.flatnonzero(keep & (m.geom_type == t)).astype(np.int32)

    size = np.asarray(m.geom_size, np.float64)
    P, S, C, E, B = (of(t) for t in SUPPORTED)
    f32 = lambda x: np.asarray(x, np.float32)
    return RayScene(
        ngeom=int(m.ngeom), groups=groups,
        plane_ids=P, plane_half_m=f32(size[P, :2]).reshape(-1, 2),
        sphere_ids=S, sphere_radius_m=f32(size[S, 0]),
        capsule_ids=C, capsule_radius_m=f32(size[C, 0]), capsule_half_length_m=f32(size[C, 1]),
        ellipsoid_ids=E, ellipsoid_inv_sq=f32(1.0 / np.square(size[E, :3])).reshape(-1, 3),
        box_ids=B, box_half_m=f32(size[B, :3]).reshape(-1, 3),
    )


# ----------------------------------------------------------------------------- the core
# Shapes: R rays, G geoms of one type. d*: (R, 1) world direction components; v*: (R, G)
# directions in the geom frames; p*: (G,) the origin in the geom frames. Intermediate roots
# are kept finite (a safe sqrt, a safe reciprocal) and turned into inf only by `where`, so
# neither values nor gradients pick up NaN.


def _recip(x):
    """1 / x, with mjx's safe_div convention for x == 0 (divide by mjMINVAL instead)."""
    return 1.0 / (x + MINVAL * (x == 0))


def _roots(a_inv, b, c, a):
    """Roots x0 <= x1 of a x^2 + 2 b x + c = 0 (a >= 0) and whether each is a hit (real, >= 0)."""
    det = b * b - a * c
    real = det >= MINVAL
    sq = jnp.sqrt(jnp.where(real, det, 1.0))
    x0, x1 = (-b - sq) * a_inv, (-b + sq) * a_inv
    return x0, x1, real & (x0 >= 0), real & (x1 >= 0)


def _first(x0, x1, ok0, ok1):
    """The first root that is a hit, else inf (mjx's choice for spheres and ellipsoids)."""
    return jnp.where(ok0, x0, jnp.where(ok1, x1, jnp.inf))


def _local(R_world_geom, p_world, d):
    """(p (3, G), v (3, R, G)): the origin and the ray directions in each geom frame."""
    p = jnp.einsum("gij,gi->jg", R_world_geom, p_world)
    v = [d[0] * R_world_geom[:, 0, j] + d[1] * R_world_geom[:, 1, j] + d[2] * R_world_geom[:, 2, j]
         for j in range(3)]
    return p, v


def _planes(scene, xpos, xmat, origin, d, dd):
    ids = scene.plane_ids
    M = xmat[ids]
    p, (vx, vy, vz) = _local(M, origin - xpos[ids], d)
    half = jnp.asarray(scene.plane_half_m, d[0].dtype)
    x = -p[2] * _recip(vz)
    ok = (vz <= -MINVAL) & (x >= 0)
    for k, vk in ((0, vx), (1, vy)):
        ok &= (half[:, k] <= 0) | (jnp.abs(p[k] + x * vk) <= half[:, k])
    return jnp.where(ok, x, jnp.inf)


def _spheres(scene, xpos, xmat, origin, d, dd):
    # Rotation invariant: tested in the world frame, no transform at all.
    ids = scene.sphere_ids
    w = origin - xpos[ids]  # (G, 3)
    r = jnp.asarray(scene.sphere_radius_m, dd.dtype)
    b = d[0] * w[:, 0] + d[1] * w[:, 1] + d[2] * w[:, 2]
    c = jnp.sum(w * w, axis=-1) - r * r
    return _first(*_roots(_recip(dd), b, c, dd))


def _capsules(scene, xpos, xmat, origin, d, dd):
    ids = scene.capsule_ids
    M = xmat[ids]
    p, (vx, vy, vz) = _local(M, origin - xpos[ids], d)
    r = jnp.asarray(scene.capsule_radius_m, dd.dtype)
    h = jnp.asarray(scene.capsule_half_length_m, dd.dtype)
    # Round side of the cylinder; mjx keeps its first root only if it lies between the caps.
    a = vx * vx + vy * vy
    b = vx * p[0] + vy * p[1]
    c = p[0] * p[0] + p[1] * p[1] - r * r
    x0, x1, ok0, ok1 = _roots(_recip(a), b, c, a)
    xs = jnp.where(ok0, x0, x1)
    x = jnp.where((ok0 | ok1) & (jnp.abs(p[2] + xs * vz) <= h), xs, jnp.inf)
    # Hemispherical caps at z = +-h: both roots, each only on its own half.
    b_full = b + vz * p[2]
    pp = c + p[2] * p[2] + h * h  # |p|^2 - r^2 + h^2
    dd_inv = _recip(dd)
    for sign in (1.0, -1.0):
        s0, s1, k0, k1 = _roots(dd_inv, b_full - sign * h * vz, pp - 2.0 * sign * h * p[2], dd)
        for s, k in ((s0, k0), (s1, k1)):
            on_half = sign * (p[2] + s * vz) >= h
            x = jnp.where(k & on_half & (s < x), s, x)
    return x


def _ellipsoids(scene, xpos, xmat, origin, d, dd):
    ids = scene.ellipsoid_ids
    M = xmat[ids]
    p, v = _local(M, origin - xpos[ids], d)
    s = jnp.asarray(scene.ellipsoid_inv_sq, dd.dtype)
    a = sum(s[:, k] * v[k] * v[k] for k in range(3))
    b = sum(s[:, k] * v[k] * p[k] for k in range(3))
    c = sum(s[:, k] * p[k] * p[k] for k in range(3)) - 1.0
    return _first(*_roots(_recip(a), b, c, a))


def _boxes(scene, xpos, xmat, origin, d, dd):
    # Slab test: the nearest face hit with t >= 0, as mjx's six face tests give.
    ids = scene.box_ids
    M = xmat[ids]
    p, v = _local(M, origin - xpos[ids], d)
    half = jnp.asarray(scene.box_half_m, dd.dtype)
    near, far = None, None
    for k in range(3):
        inv = _recip(v[k])
        t_lo, t_hi = (-half[:, k] - p[k]) * inv, (half[:, k] - p[k]) * inv
        lo, hi = jnp.minimum(t_lo, t_hi), jnp.maximum(t_lo, t_hi)
        near = lo if near is None else jnp.maximum(near, lo)
        far = hi if far is None else jnp.minimum(far, hi)
    hit = (near <= far) & (far >= 0)
    return jnp.where(hit, jnp.where(near >= 0, near, far), jnp.inf)


_TESTS = (("plane_ids", _planes), ("sphere_ids", _spheres), ("capsule_ids", _capsules),
          ("ellipsoid_ids", _ellipsoids), ("box_ids", _boxes))


def _cast_one(scene: RayScene, geom_xpos, geom_xmat, origin, dirs):
    """Unbatched core: origin (3,), dirs (R, 3) -> (dist (R,), geom_id (R,))."""
    R = dirs.shape[0]
    if scene.size == 0:
        return jnp.full((R,), -1.0, dirs.dtype), jnp.full((R,), -1, jnp.int32)
    d = [dirs[:, k:k + 1] for k in range(3)]  # (R, 1) each
    dd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    parts = [fn(scene, geom_xpos, geom_xmat, origin, d, dd)
             for field, fn in _TESTS if getattr(scene, field).size]
    x = jnp.concatenate([jnp.broadcast_to(t, (R, t.shape[-1])) for t in parts], axis=-1)
    # A zero-length direction hits nothing (mjx.ray would report a far box face).
    x = jnp.where(dd > MINVAL, x, jnp.inf)
    k = jnp.argmin(x, axis=-1)
    best = jnp.take_along_axis(x, k[:, None], axis=-1)[:, 0]
    hit = jnp.isfinite(best)
    dist = jnp.where(hit, best, -1.0)
    geom = jnp.where(hit, jnp.asarray(scene.ids)[k], -1)
    return dist, geom


def _prepare(scene, geom_xpos, geom_xmat, origin, dirs):
    dtype = jnp.result_type(geom_xpos, geom_xmat, origin, dirs, jnp.float32)
    geom_xpos, geom_xmat, origin, dirs = (jnp.asarray(a, dtype)
                                          for a in (geom_xpos, geom_xmat, origin, dirs))
    if geom_xmat.shape[-1] == 9:
        geom_xmat = geom_xmat.reshape(geom_xmat.shape[:-1] + (3, 3))
    g = scene.ngeom
    if geom_xpos.shape[-2:] != (g, 3) or geom_xmat.shape[-3:] != (g, 3, 3):
        raise ValueError(f"cast: geom_xpos must be (..., {g}, 3) and geom_xmat (..., {g}, 3, 3) "
                         f"or (..., {g}, 9); got {geom_xpos.shape} and {geom_xmat.shape}")
    if origin.shape[-1:] != (3,) or dirs.ndim < 2 or dirs.shape[-1] != 3:
        raise ValueError(f"cast: origin must be (..., 3) and dirs (..., R, 3); "
                         f"got {origin.shape} and {dirs.shape}")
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
        raise ValueError(f"cast_many: origins must be (..., C, 3) and dirs (..., C, R, 3); "
                         f"got {origins.shape} and {dirs.shape}")
    many = jax.vmap(lambda *a: _cast_one(scene, *a), in_axes=(None, None, 0, 0))
    return jnp.vectorize(many, signature="(g,k),(g,k,k),(c,k),(c,r,k)->(c,r),(c,r)")(
        geom_xpos, geom_xmat, origins, dirs)
