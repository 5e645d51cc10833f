"""hvs_jax.sensing.raycast against mujoco.mjx.ray, MuJoCo C's mj_ray and hand-worked cases.

References:
- `mujoco.mjx.ray` (float32), the function the caster replaces, with the same geom filter
  (`geomgroup` = the scene's groups as a 0/1 mask).
- `mujoco.mj_ray` (MuJoCo C, float64) on the same geom poses: the precision reference.
  mjx.ray solves b^2 - a c in float32, which cancels for a camera metres from a small or
  thin geom (grazing hits of the 4 mm bulls-eye lose up to ~4e-4 m, a grazed ball can be
  missed); the caster's a r^2 - |v x p|^2 does not. So the caster must match C tightly, and
  mjx.ray wherever mjx.ray itself matches C.

Rays: from the 5 cameras of the default workcell (4 Kinects, the EinH stereo; poses from
mjx.camlight) at random arm poses, random target and operator placements and random
orientations, aimed at random scene geoms with a jitter of about the geom's size, so that
every primitive type is hit, grazed and missed.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import hvs_jax  # noqa: F401  (must precede any jax import)
from hvs_jax.sensing import raycast as rc

DIST_TOL_M = 1e-4  # caster vs mjx.ray, where mjx.ray agrees with C to DIST_TOL_M / 2
C_TOL_M = 2e-5  # caster vs float64 mj_ray: float32 positions ~3 m from the origin, 2.4e-7 m/ulp
TIE_M = 1e-4  # hits on two geoms this close are a tie: either id is right
MAX_MJX_OFF = 0.01  # at most this fraction of rays may be ones where mjx.ray is off from C
N_STATES = 40
RAYS_PER_CAMERA = 8  # 40 states x 5 cameras x 8 rays = 1600 rays
TYPES = {
    int(mujoco.mjtGeom.mjGEOM_PLANE): "plane",
    int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere",
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): "ellipsoid",
    int(mujoco.mjtGeom.mjGEOM_BOX): "box",
}


# ------------------------------------------------------------------------ references


def mjx_rays(m: mjx.Model, mask):
    """mjx.ray over (state, camera, ray).

    Geom poses (N, G, 3) and (N, G, 3, 3), origins (N, C, 3), dirs (N, C, R, 3).
    """

    def state(xpos, xmat, origins, dirs):
        d = mjx.make_data(m).replace(geom_xpos=xpos, geom_xmat=xmat)
        one = lambda o, v: mjx.ray(m, d, o, v, geomgroup=mask)
        return jax.vmap(jax.vmap(one, in_axes=(None, 0)))(origins, dirs)

    return jax.jit(jax.vmap(state))


def c_rays(m: mujoco.MjModel, xpos, xmat, origins, dirs, mask):
    """MuJoCo C mj_ray in float64, same shapes as mjx_rays."""
    data = mujoco.MjData(m)
    mask = np.asarray(mask, np.uint8)
    dist = np.zeros(dirs.shape[:-1])
    geom = np.zeros(dirs.shape[:-1], np.int32)
    gid = np.zeros(1, np.int32)
    for i in range(dirs.shape[0]):
        data.geom_xpos[:] = xpos[i]
        data.geom_xmat[:] = np.asarray(xmat[i], np.float64).reshape(-1, 9)
        for idx in np.ndindex(*dirs.shape[1:-1]):
            o = np.asarray(origins[i][idx[:-1]], np.float64)
            dist[(i, *idx)] = mujoco.mj_ray(m, data, o, np.asarray(dirs[(i, *idx)], np.float64), mask, 1, -1, gid)
            geom[(i, *idx)] = gid[0]
    return dist, geom


def agree(dist, geom, ref_dist, ref_geom, tol):
    """Per ray: same geom (or a tie within TIE_M, both hits) and the same distance within tol."""
    tie = (geom >= 0) & (ref_geom >= 0) & (np.abs(dist - ref_dist) <= TIE_M)
    return ((geom == ref_geom) | tie) & (np.abs(dist - ref_dist) <= tol)


# ------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def scene(wc):
    return rc.ray_scene(wc)


@pytest.fixture(scope="module")
def states(wc):
    """Geom and camera poses of N_STATES random arm poses, targets and operator (numpy)."""
    m, mm = wc.mjx_model, wc.mj_model
    rng = np.random.default_rng(7)
    q = rng.uniform(-np.pi, np.pi, (N_STATES, 6))
    body_of = {int(mm.body_mocapid[b]): b for b in range(mm.nbody) if mm.body_mocapid[b] >= 0}
    mocap = np.stack([np.broadcast_to(mm.body_pos[body_of[i]], (N_STATES, 3)) for i in range(mm.nmocap)], axis=1).copy()
    lo, hi = np.asarray(wc.config.workspace.box_min_m), np.asarray(wc.config.workspace.box_max_m)
    for i in wc.ids.target_mocap.values():  # every target in the workspace box (paper Sec. 2.3)
        mocap[:, i] = rng.uniform(lo, hi, (N_STATES, 3))
    for i in wc.ids.operator_mocap:  # the operator on the +y side, reaching in
        mocap[:, i] = rng.uniform([-0.6, 0.6, 0.0], [0.6, 1.4, 1.0], (N_STATES, 3))
    quat = rng.normal(size=(N_STATES, mm.nmocap, 4))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)

    def one(qi, pos, qt):
        d = mjx.make_data(m)
        d = d.replace(qpos=d.qpos.at[:6].set(qi), mocap_pos=pos, mocap_quat=qt)
        d = mjx.camlight(m, mjx.kinematics(m, d))
        return d.geom_xpos, d.geom_xmat, d.cam_xpos

    f32 = lambda x: jnp.asarray(x, jnp.float32)
    out = jax.jit(jax.vmap(one))(f32(q), f32(mocap), f32(quat))
    return tuple(np.asarray(x) for x in out)


@pytest.fixture(scope="module")
def camera_rays(wc, scene, states):
    """Rays from every camera at random scene geoms, and the three casters' answers."""
    xpos, xmat, cams = states
    mm = wc.mj_model
    rng = np.random.default_rng(8)
    n, c, k = N_STATES, cams.shape[1], RAYS_PER_CAMERA
    targets = rng.choice(scene.ids, size=(n, c, k))
    aim = xpos[np.arange(n)[:, None, None], targets]
    jitter = np.minimum(mm.geom_rbound[targets], 0.5)[..., None]
    aim = aim + jitter * rng.normal(size=aim.shape)
    floor = mm.geom_type[targets] == mujoco.mjtGeom.mjGEOM_PLANE  # anywhere on the floor
    aim[floor] = rng.uniform([-3, -3, -0.8], [3, 3, -0.8], (floor.sum(), 3))
    dirs = aim - cams[:, :, None, :]
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    dirs *= rng.uniform(0.5, 2.0, dirs.shape[:-1] + (1,))  # dist is the ray parameter
    dirs = dirs.astype(np.float32)
    ours = jax.jit(lambda *a: rc.cast_many(scene, *a))(xpos, xmat, cams, dirs)
    ref = mjx_rays(wc.mjx_model, scene.geomgroup_mask)(xpos, xmat, cams, dirs)
    c_ref = c_rays(mm, xpos, xmat, cams, dirs, scene.geomgroup_mask)
    return dirs, tuple(np.asarray(x) for x in ours), tuple(np.asarray(x) for x in ref), c_ref


# ------------------------------------------------------------------------ the workcell


def test_scene_of_default_workcell(wc, scene):
    m = wc.mj_model
    groups = m.geom_group[scene.ids]
    assert set(groups) <= {0, 1, 4, 5} and scene.groups == (0, 1, 4, 5)
    assert scene.size == len(set(scene.ids.tolist()))
    for t in TYPES:  # every primitive type is present
        assert np.any(m.geom_type[scene.ids] == t), TYPES[t]
    assert scene.geomgroup_mask == (1, 1, 0, 0, 1, 1)
    assert not np.any(np.isin(m.geom_group[scene.ids], (2, 3)))  # the other tools


def test_matches_mujoco_c(wc, scene, camera_rays):
    dirs, (dist, geom), _, (c_dist, c_geom) = camera_rays
    ok = agree(dist, geom, c_dist, c_geom, C_TOL_M)
    assert ok.all(), f"{(~ok).sum()} of {ok.size} rays differ from mj_ray; worst {np.max(np.abs(dist - c_dist)[~ok])} m"
    # Every primitive type is hit, and some rays miss everything.
    hit_types = wc.mj_model.geom_type[geom[geom >= 0]]
    for t, name in TYPES.items():
        assert np.sum(hit_types == t) >= 5, f"only {np.sum(hit_types == t)} hits on a {name}"
    assert np.sum(geom < 0) >= 20
    assert np.all((dist == -1) == (geom == -1)) and np.all(dist[geom >= 0] >= 0)


def test_matches_mjx_ray(camera_rays):
    _, (dist, geom), (m_dist, m_geom), (c_dist, c_geom) = camera_rays
    mjx_good = agree(m_dist, m_geom, c_dist, c_geom, DIST_TOL_M / 2)
    assert np.mean(~mjx_good) <= MAX_MJX_OFF  # mjx.ray's float32 trouble is rare...
    ok = agree(dist, geom, m_dist, m_geom, DIST_TOL_M)
    assert ok[mjx_good].all(), f"{(~ok[mjx_good]).sum()} rays differ from mjx.ray"
    # ...and where mjx.ray is off, the caster is the closer of the two to float64.
    off = ~ok
    assert np.all(np.abs(dist - c_dist)[off] < np.abs(m_dist - c_dist)[off] + (m_geom != c_geom)[off])


def test_inside_origins_match_mjx(wc, scene, states):
    """A ray starting inside a geom reports where it leaves it, as mjx.ray."""
    xpos, xmat, _ = states
    mm = wc.mj_model
    rng = np.random.default_rng(9)
    solid = scene.ids[mm.geom_type[scene.ids] != mujoco.mjtGeom.mjGEOM_PLANE]
    n, k = N_STATES, 8
    inside = rng.choice(solid, size=(n, 4))
    # The geom centre, nudged by a fifth of its smallest size (radius, half size) in its frame.
    size = mm.geom_size[inside]
    size = np.where(size > 0, size, np.inf).min(axis=-1, keepdims=True)
    nudge = 0.2 * size * rng.uniform(-1, 1, (n, 4, 3))
    R = xmat.reshape(n, -1, 3, 3)[np.arange(n)[:, None], inside]
    origins = xpos[np.arange(n)[:, None], inside] + np.einsum("ncij,ncj->nci", R, nudge)
    dirs = rng.normal(size=(n, 4, k, 3)).astype(np.float32)
    origins = origins.astype(np.float32)
    dist, geom = (np.asarray(x) for x in jax.jit(lambda *a: rc.cast_many(scene, *a))(xpos, xmat, origins, dirs))
    m_dist, m_geom = (np.asarray(x) for x in mjx_rays(wc.mjx_model, scene.geomgroup_mask)(xpos, xmat, origins, dirs))
    assert np.all(geom >= 0)
    ok = agree(dist, geom, m_dist, m_geom, DIST_TOL_M)
    assert ok.all(), f"{(~ok).sum()} of {ok.size} inside rays differ from mjx.ray"


def test_cast_single_camera_and_flat_xmat(scene, states, camera_rays):
    """`cast` on one camera equals `cast_many`; geom_xmat may come as (ngeom, 9)."""
    xpos, xmat, cams = states
    dirs, (dist, geom), _, _ = camera_rays
    f = jax.jit(lambda *a: rc.cast(scene, *a))
    d1, g1 = f(xpos[3], xmat[3].reshape(-1, 9), cams[3, 2], dirs[3, 2])
    assert d1.shape == g1.shape == (RAYS_PER_CAMERA,) and g1.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(g1), geom[3, 2])
    np.testing.assert_allclose(np.asarray(d1), dist[3, 2], atol=1e-6)
    # Leading batch dims broadcast: one pose for 3 x 2 origins.
    o = np.broadcast_to(cams[3, 2], (3, 2, 3))
    v = np.broadcast_to(dirs[3, 2], (3, 2) + dirs.shape[-2:])
    db, gb = jax.jit(lambda *a: rc.cast(scene, *a))(xpos[3], xmat[3], o, v)
    assert db.shape == (3, 2, RAYS_PER_CAMERA)
    np.testing.assert_array_equal(np.asarray(gb), np.broadcast_to(geom[3, 2], gb.shape))


def test_no_recompile_on_new_values(scene, states):
    xpos, xmat, cams = states
    f = jax.jit(lambda *a: rc.cast(scene, *a))
    dirs = np.tile(np.float32([[0.0, 0.0, -1.0]]), (4, 1))
    for i in range(3):
        jax.block_until_ready(f(xpos[i], xmat[i], cams[i, 0], dirs))
    assert f._cache_size() == 1


# ------------------------------------------------------------------------ worked by hand

# One of each primitive, far apart, in metres (world frame = geom frames, except the box,
# turned 90 deg about z so that its local y half size 0.3 faces the world x axis).
TOY_XML = """
<mujoco>
  <asset><material name="m" rgba="1 1 1 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="10 10 0.1" material="m"/>
    <geom name="ball" type="sphere" size="0.25" pos="0 0 5" material="m"/>
    <geom name="pill" type="capsule" size="0.1 0.3" pos="5 0 5" material="m"/>
    <geom name="crate" type="box" size="0.2 0.3 0.4" pos="0 5 5" euler="0 0 90" material="m"/>
    <geom name="egg" type="ellipsoid" size="0.1 0.2 0.3" pos="5 5 5" material="m"/>
    <geom name="ghost" type="sphere" size="0.25" pos="0 0 8" rgba="1 1 1 0"/>
    <geom name="tube" type="cylinder" size="0.1 0.3" pos="-5 0 5" group="3" material="m"/>
  </worldbody>
</mujoco>
"""

# (name, origin, direction, expected dist, expected geom name or None for a miss)
HAND_CASES = [
    # Sphere r = 0.25 at (0, 0, 5), approached head-on from D = 3 m: D - r = 2.75.
    ("sphere head-on", (0, -3, 5), (0, 1, 0), 2.75, "ball"),
    # The same ray with |dir| = 2: dist is the ray parameter, 2.75 / 2.
    ("sphere, dir of length 2", (0, -3, 5), (0, 2, 0), 1.375, "ball"),
    # From the sphere's centre it leaves at r.
    ("sphere from inside", (0, 0, 5), (0.6, 0, 0.8), 0.25, "ball"),
    # Capsule r = 0.1, half length 0.3 along z at (5, 0, 5): a ray along +y at z = 5.1 (within
    # the round side's |z - 5| <= 0.3) from y = -2 meets the side at y = -0.1: 2 - 0.1 = 1.9.
    ("capsule side", (5, -2, 5.1), (0, 1, 0), 1.9, "pill"),
    # Down the axis from z = 7 onto the top cap's pole at 5 + 0.3 + 0.1 = 5.4: 1.6.
    ("capsule cap, on axis", (5, 0, 7), (0, 0, -1), 1.6, "pill"),
    # 5 cm off axis: the cap sphere (centre z = 5.3) at z = 5.3 + sqrt(0.1^2 - 0.05^2).
    ("capsule cap, off axis", (5, 0.05, 7), (0, 0, -1), 7 - 5.3 - np.sqrt(0.0075), "pill"),
    # Just past the rim of the side (x = 5.1 + 1e-3): misses the capsule, hits the floor at z = 0.
    ("capsule grazed, floor behind", (5.101, 0, 7), (0, 0, -1), 7.0, "floor"),
    # Box half sizes (0.2, 0.3, 0.4) turned 90 deg about z at (0, 5, 5): along +x from x = -3
    # it meets the face at x = -0.3: 2.7. At z = 5.39 still on the face; at z = 5.41 over it.
    ("box face", (-3, 5, 5), (1, 0, 0), 2.7, "crate"),
    ("box face near its edge", (-3, 5, 5.39), (1, 0, 0), 2.7, "crate"),
    ("box passed over", (-3, 5, 5.41), (1, 0, 0), -1, None),
    # From the box centre straight up it leaves through the top face at 0.4.
    ("box from inside", (0, 5, 5), (0, 0, 1), 0.4, "crate"),
    # Ellipsoid semi-axes (0.1, 0.2, 0.3) at (5, 5, 5), along +y from y = 2: 3 - 0.2 = 2.8.
    ("ellipsoid", (5, 2, 5), (0, 1, 0), 2.8, "egg"),
    # Plane z = 0, 10 m half extents: from 3 m above, straight down, 3; from below: a miss
    # (planes are seen from the front only), as is a ray away from it; beyond the rectangle:
    # a miss.
    ("plane from above", (2, 2, 3), (0, 0, -1), 3.0, "floor"),
    ("plane slanted", (2, 2, 3), (0.6, 0, -0.8), 3.75, "floor"),
    ("plane from below", (2, 2, -1), (0, 0, 1), -1, None),
    ("plane behind the origin", (2, 2, -1), (0, 0, -1), -1, None),
    ("plane beyond its rectangle", (20, 0, 3), (0, 0, -1), -1, None),
    # Nothing there at all; and a transparent sphere (alpha 0) is not seen.
    ("miss", (0, 0, 2), (1, 1, 0), -1, None),
    ("transparent geom", (0, -3, 8), (0, 1, 0), -1, None),
    # The cylinder is in group 3, left out by the default groups.
    ("excluded group", (-5, -3, 5), (0, 1, 0), -1, None),
]


@pytest.fixture(scope="module")
def toy():
    m = mujoco.MjModel.from_xml_string(TOY_XML)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    return m, np.float32(d.geom_xpos), np.float32(d.geom_xmat)  # xmat (ngeom, 9), as MuJoCo C


def test_hand_worked_cases(toy):
    m, xpos, xmat = toy
    scene = rc.ray_scene(m)
    origins = np.float32([c[1] for c in HAND_CASES])
    dirs = np.float32([c[2] for c in HAND_CASES])[:, None, :]
    dist, geom = jax.jit(lambda *a: rc.cast_many(scene, *a))(xpos, xmat, origins, dirs)
    # mjx.ray on the same toy (it has a material, as mjx.ray requires).
    mm = mjx.put_model(m)
    ref = mjx_rays(mm, scene.geomgroup_mask)(xpos[None], xmat.reshape(1, -1, 3, 3), origins[None], dirs[None])
    for i, (name, _, _, want, want_geom) in enumerate(HAND_CASES):
        gid = -1 if want_geom is None else mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, want_geom)
        assert int(geom[i, 0]) == gid, name
        assert float(dist[i, 0]) == pytest.approx(want, abs=1e-6), name
        assert int(ref[1][0, i, 0]) == gid, f"mjx.ray: {name}"
        assert float(ref[0][0, i, 0]) == pytest.approx(want, abs=1e-5), f"mjx.ray: {name}"


def test_degenerate_directions_give_no_nan(toy):
    m, xpos, xmat = toy
    scene = rc.ray_scene(m)
    origin = np.float32([5, 0, 7])
    dirs = np.float32(
        [
            [0, 0, 0],  # zero length: a miss
            [0, 0, -1e-30],  # below mjMINVAL squared: a miss
            [0, 0, -1e-6],  # tiny but valid: the capsule at 1.6 / 1e-6
            [0, 0, -1e18],  # huge
            [1, 0, 0],
            [0, 1, 0],
            [0, 0, 1],  # parallel to box faces and the capsule's axis
            [np.nan, 0, -1],
            [np.inf, 0, -1],  # not a ray: a miss
        ]
    )
    dist, geom = jax.jit(lambda *a: rc.cast(scene, *a))(xpos, xmat, origin, dirs)
    dist, geom = np.asarray(dist), np.asarray(geom)
    assert np.all(np.isfinite(dist))
    assert list(geom[:2]) == [-1, -1] and list(dist[:2]) == [-1.0, -1.0]
    pill = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "pill")
    assert geom[2] == pill and dist[2] == pytest.approx(1.6e6, rel=1e-5)
    assert geom[3] == pill and dist[3] == pytest.approx(1.6e-18, rel=1e-5)
    assert list(geom[7:]) == [-1, -1]


def test_gradients_are_finite(toy):
    """d dist / d geom pose is NaN-free for hits and misses alike; head-on, moving the
    sphere 1 m further moves the hit 1 m further."""
    m, xpos, xmat = toy
    scene = rc.ray_scene(m)
    origin = np.float32([0, -3, 5])
    dirs = np.float32([[0, 1, 0], [0, -1, 0], [1, 0, 0], [0, 0, 0]])

    def loss(xp):
        dist, geom = rc.cast(scene, xp, xmat, origin, dirs)
        return jnp.sum(jnp.where(geom >= 0, dist, 0.0))

    g = np.asarray(jax.jit(jax.grad(loss))(jnp.asarray(xpos)))
    assert np.all(np.isfinite(g))
    ball = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ball")
    np.testing.assert_allclose(g[ball], [0.0, 1.0, 0.0], atol=1e-5)


# ------------------------------------------------------------------------ the scene


def test_ray_scene_filters(wc, toy):
    m = wc.mj_model
    gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
    cell = rc.ray_scene(wc, groups=(0,))
    assert set(m.geom_group[cell.ids]) == {0} and gid("ball") not in cell.ids
    no_ball = rc.ray_scene(wc, exclude_geoms=("ball", gid("head")))
    assert gid("ball") not in no_ball.ids and gid("head") not in no_ball.ids
    no_op = rc.ray_scene(wc, exclude_bodies=("operator_torso",))
    assert not {gid("torso"), gid("head"), gid("legs")} & set(no_op.ids.tolist())
    assert gid("forearm") in no_op.ids
    moving = rc.ray_scene(wc, include_static=False)  # as mjx.ray's flg_static=False
    assert gid("table") not in moving.ids and gid("forearm_geom") in moving.ids
    tm = toy[0]
    toy_scene = rc.ray_scene(tm)
    assert mujoco.mj_name2id(tm, mujoco.mjtObj.mjOBJ_GEOM, "ghost") not in toy_scene.ids
    with pytest.raises(ValueError, match="tube.*cylinder"):
        rc.ray_scene(tm, groups=(0, 3))
    with pytest.raises(ValueError, match="no geom named"):
        rc.ray_scene(wc, exclude_geoms=("nonesuch",))
    with pytest.raises(ValueError, match="groups"):
        rc.ray_scene(wc, groups=(7,))
    assert hash(cell) != hash(no_ball)  # static jit arguments, hashed by identity


def test_bad_shapes_are_refused(scene, states):
    xpos, xmat, cams = states
    with pytest.raises(ValueError, match="geom_xpos"):
        rc.cast(scene, xpos[0, :5], xmat[0], cams[0, 0], np.zeros((4, 3), np.float32))
    with pytest.raises(ValueError, match="dirs"):
        rc.cast(scene, xpos[0], xmat[0], cams[0, 0], np.zeros((4, 2), np.float32))
