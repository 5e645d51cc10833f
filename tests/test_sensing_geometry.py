"""Analytic checks of the ray-cast sensing geometry (paper Sec. 2.2, 3.2, 3.5).

What the cameras report is decided by where their rays land, so the tests below compare
ray-cast results with hand calculations on scenes simple enough to solve on paper:

1. a sphere with the half-space x < 0 hidden by a thin box between it and a far camera:
   the visible fraction and the centroid shift of the visible points;
2. the Kinect model (`kinect.detect`) with its noise, smear and registration switched off:
   the centroid's front-surface bias and the segmented pixel count;
3. the stereo model (`stereo.detect`): depth planes, the frustum's far plane, the glossy
   bias;
4. the carried item of the gripper workcell occluding the palm circle (Sec. 3.5).

SAMPLING. Every camera model here casts a sunflower (Vogel) pattern of rays through a
disk that faces the camera at the target (`camera.bundle_dirs`), and each ray stands for
the same image area (= the same solid angle, the pixels are a regular grid). A camera far
from a sphere of radius r is then an orthographic view: the rays sample the sphere's
silhouette disk (radius r) UNIFORMLY IN IMAGE AREA, not the sphere's surface uniformly.
For a ray at distance rho from the centre the visible hit lies h = sqrt(r^2 - rho^2)
toward the camera, so with u = rho^2 / r^2 uniform on [0, 1]:

    E[h]       = r * int_0^1 sqrt(1 - u) du = 2 r / 3                        (image area)
    E[x | x>0] = mean x of a half disk of radius r = 4 r / (3 pi) = 0.4244 r

Points uniform over the hemisphere's SURFACE would instead give E[h] = r / 2 (Archimedes'
hat-box theorem: the surface area of a sphere is uniform in each coordinate); that is
each ray weighted by the surface it covers, 1 / cos(incidence) = r / h:
E_w[h] = E[h * r/h] / E[r/h] = r / (r * int_0^1 (1 - u)^(-1/2) du) = r / 2, and for the
visible quarter sphere x > 0 likewise E_w[x] = r / 2. Test 1 checks both, to show that
the model is the image-area one (2 r / 3) and that the difference is the weighting only.

Quadrature: the sunflower pattern puts its k-th point at u = (k + 1/2) / n, a midpoint rule
in u, so the radial means are exact to ~n^-1.5 (E[h] of 1024 rays is off by 3e-6 relative);
half-disk means carry the golden-angle pattern's angular discrepancy, ~1e-3 at n = 1024
(measured: x mean -3.5e-4, z mean -9e-4, kept fraction +1e-3). The surface-weighted means
integrate (1 - u)^(-1/2), singular at the rim: ~1-2 % at n = 1024.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import hvs_jax  # noqa: F401  (must precede any jax import)
from hvs_jax import config as config_lib
from hvs_jax import kinematics, workcell
from hvs_jax.sensing import camera, detection, kinect, raycast, sense, stereo
from hvs_jax.sensing.targets import target_spec

N_RAYS = 1024  # rays per bundle, everywhere in this file (one compiled shape)
R_M = 0.05  # sphere radius
FAR_M = 50.0  # test 1's camera distance: r / D = 1e-3, orthographic to ~0.1 % of r
# Tolerances, as fractions of r: image-area means, quadrature ~1e-3 plus perspective ~r/D.
AREA_TOL = 0.01
# Camera at a few r (the Kinect at 2 m, r / D = 2.5 %): 2r/3 up to the perspective term r^2/(2D).
PERSPECTIVE_TOL = 0.03
# Surface-weighted means: quadrature of the rim singularity (measured 0.2-1.8 % of r/2).
SURFACE_TOL = 0.03
FRACTION_TOL = 0.01  # kept fractions: sunflower counts in a region are exact to a few / n
# kinect.detect clamps sigma_z at 0.1 mm: a per-point sigma of 1e-4 m along each ray averages
# to ~1e-4 / sqrt(1024) = 3e-6 m in the centroid; the full per-point sigma is a bound for any key.
KINECT_NOISE_FLOOR_M = 1e-4

TINY_XML = f"""
<mujoco>
  <asset><material name="paint" rgba="1 0 0 1"/></asset>
  <worldbody>
    <!-- MJX's kinematics needs a degree of freedom: a slide joint, left at qpos = 0. -->
    <body name="ball_body">
      <joint name="slide" type="slide" axis="0 0 1"/>
      <geom name="ball" type="sphere" size="{R_M}" material="paint"/>
    </body>
    <!-- Thin box covering x in [-2, 0] at z = 0.5: the plane x = 0 holds every camera of
         test 1, so the box hides exactly the rays going to x < 0. -->
    <geom name="occluder" type="box" pos="-1 0 0.5" size="1 1 0.005" material="paint"/>
  </worldbody>
</mujoco>
"""
OCCLUDER_TOP_Z_M = 0.505


@functools.cache
def _caster(scene):
    """One jitted `raycast.cast` per scene (scenes hash by identity)."""
    return jax.jit(functools.partial(raycast.cast, scene))


@pytest.fixture(scope="module")
def tiny():
    m = mujoco.MjModel.from_xml_string(TINY_XML)
    mx = mjx.put_model(m)
    d = jax.jit(mjx.kinematics)(mx, mjx.make_data(mx))
    return dict(
        m=m,
        xpos=d.geom_xpos,
        xmat=d.geom_xmat,
        ball=m.geom("ball").id,
        occluder=m.geom("occluder").id,
        full=raycast.ray_scene(m, groups=(0,)),
        bare=raycast.ray_scene(m, groups=(0,), exclude_geoms=("occluder",)),
        pattern=jnp.asarray(camera.sunflower(N_RAYS)),
    )


def _shoot(t, scene, cam_pos, aim, radius_m, angle=0.0):
    """(dirs, dist, geom, hit points) of one bundle from cam_pos through a disk at aim."""
    cam_pos, aim = jnp.asarray(cam_pos, jnp.float32), jnp.asarray(aim, jnp.float32)
    dirs = camera.bundle_dirs(cam_pos, aim, radius_m, t["pattern"], angle)
    dist, geom = _caster(t[scene])(t["xpos"], t["xmat"], cam_pos, dirs)
    return dirs, dist, geom, cam_pos + dist[:, None] * dirs


# ---------------------------------------------------------------- 1. half-hidden sphere


@pytest.fixture(scope="module")
def half_hidden(tiny):
    cam = (0.0, 0.0, FAR_M)
    bare = _shoot(tiny, "bare", cam, (0, 0, 0), R_M)
    full = _shoot(tiny, "full", cam, (0, 0, 0), R_M)
    return bare, full


def test_half_hidden_sphere_visible_fraction(tiny, half_hidden):
    (_, dist0, geom0, _), (_, dist1, geom1, p1) = half_hidden
    ids = [tiny["ball"]]
    seen0 = detection.on_target(dist0, geom0, ids)
    seen1 = detection.on_target(dist1, geom1, ids)
    # The bundle disk (radius r at the centre) lies inside the silhouette: every ray hits.
    assert int(jnp.sum(seen0)) == N_RAYS
    # With the box: the rays to x < 0 stop on its top face (z = 0.505), the others reach the ball.
    hidden = geom1 == tiny["occluder"]
    assert bool(jnp.all(hidden | seen1))
    assert np.allclose(np.asarray(p1[hidden, 2]), OCCLUDER_TOP_Z_M, atol=1e-4)
    assert bool(jnp.all(p1[hidden, 0] < 0)) and bool(jnp.all(p1[seen1, 0] > 0))
    frac = float(jnp.sum(seen1) / jnp.sum(seen0))
    assert abs(frac - 0.5) < FRACTION_TOL, frac


def test_half_hidden_sphere_centroid_shift(tiny, half_hidden):
    """Image-area sampling: full view (0, 0, 2r/3), half view (4r/(3 pi), 0, 2r/3)."""
    (_, dist0, geom0, p0), (_, dist1, geom1, p1) = half_hidden
    ids = [tiny["ball"]]
    c0, n0 = detection.masked_mean(p0, detection.on_target(dist0, geom0, ids))
    c1, n1 = detection.masked_mean(p1, detection.on_target(dist1, geom1, ids))
    tol = AREA_TOL * R_M
    np.testing.assert_allclose(np.asarray(c0), [0.0, 0.0, 2 * R_M / 3], atol=tol)
    np.testing.assert_allclose(np.asarray(c1), [4 * R_M / (3 * np.pi), 0.0, 2 * R_M / 3], atol=tol)
    # Not the surface-uniform r/2: the two differ by r/6, 17x the tolerance.
    assert abs(float(c0[2]) - R_M / 2) > 10 * tol


def test_surface_weighting_gives_archimedes_half_radius(tiny, half_hidden):
    """Weighting each hit by 1/cos(incidence) turns the image-area mean into the surface mean r/2."""
    (dirs0, dist0, geom0, p0), (dirs1, dist1, geom1, p1) = half_hidden

    def weighted_mean(dirs, p, keep):
        dirs, p, keep = (np.asarray(a, np.float64) for a in (dirs, p, keep))
        normal = p / np.linalg.norm(p, axis=1, keepdims=True)  # sphere at the origin
        cos_inc = np.abs(np.sum(normal * dirs, axis=1))
        w = keep / np.maximum(cos_inc, 1e-6)
        return (w[:, None] * p).sum(0) / w.sum()

    ids = [tiny["ball"]]
    tol = SURFACE_TOL * R_M
    full = weighted_mean(dirs0, p0, detection.on_target(dist0, geom0, ids))
    np.testing.assert_allclose(full, [0.0, 0.0, R_M / 2], atol=tol)
    quarter = weighted_mean(dirs1, p1, detection.on_target(dist1, geom1, ids))
    np.testing.assert_allclose(quarter, [R_M / 2, 0.0, R_M / 2], atol=tol)


# ------------------------------------------------------------------- 2. Kinect detect

KINECT_D_M = 2.0  # camera distance, inside the 0.5-4.5 m range
BUNDLE_OVERSIZE = 1.25  # the bundle disk is 1.25 r: 1/1.25^2 = 64 % of the rays hit


@pytest.fixture(scope="module")
def kinect_quiet():
    p = kinect.KinectParams.from_config(config_lib.Config())
    return dataclasses.replace(
        p, depth_noise_mm=jnp.zeros(3), edge_smear_m=jnp.asarray(0.0), temporal_noise_m=jnp.asarray(0.0)
    )


@functools.cache
def _kinect_detect():
    return jax.jit(kinect.detect)


def test_kinect_pixel_solid_angle_by_hand(kinect_quiet):
    # (2 tan(70.6/2 deg) / 512) (2 tan(60/2 deg) / 424) = (1.41608/512)(1.15470/424)
    #   = 2.76578e-3 * 2.72335e-3 = 7.5322e-6 sr
    assert float(kinect_quiet.pixel_sr) == pytest.approx(7.5322e-6, rel=1e-4)


def test_kinect_quiet_centroid_and_pixels(tiny, kinect_quiet):
    """Fully visible sphere at D = 2 m: centroid = centre + (2r/3) z, pixels = pi r^2 / (D^2 sr_px).

    Pixels by hand: pi 0.05^2 / 2^2 / 7.5322e-6 = 1.9635e-3 / 7.5322e-6 = 260.7 px (the exact
    solid angle 2 pi (1 - sqrt(1 - r^2/D^2)) is larger by r^2 / (4 D^2) = 1.6e-4).
    Perspective: the ray through the bundle disk at rho (centre plane) runs x = rho (D - z)/D,
    so it meets the sphere at rho^2 (1 - h/D)^2 + h^2 = r^2, i.e. to first order in r/D
    h = sqrt(r^2 - rho^2) + rho^2 / D; with E[rho^2] = r^2/2 over the silhouette disk,
    E[h] = 2r/3 + r^2/(2D) = 0.033333 + 0.000625 = 0.033958 m (exact quadrature: 0.033950).
    So 2r/3 holds to 3 % of r (PERSPECTIVE_TOL) and the corrected value to AREA_TOL.
    """
    cam = jnp.array([0.0, 0.0, KINECT_D_M])
    dirs, dist, geom, pts = _shoot(tiny, "bare", cam, (0, 0, 0), BUNDLE_OVERSIZE * R_M)
    ids = jnp.array([tiny["ball"]])
    edge = jnp.asarray((np.linalg.norm(camera.sunflower(N_RAYS), axis=1) > sense.EDGE_RING), jnp.float32)
    exact, n = detection.masked_mean(pts, detection.on_target(dist, geom, ids))
    assert float(n) / N_RAYS == pytest.approx(1 / BUNDLE_OVERSIZE**2, abs=FRACTION_TOL)
    ortho = np.array([0.0, 0.0, 2 * R_M / 3])  # centre + (2r/3) * (toward the camera = +z)
    expect = ortho + [0.0, 0.0, R_M**2 / (2 * KINECT_D_M)]  # + the first-order perspective term
    np.testing.assert_allclose(np.asarray(exact), ortho, atol=PERSPECTIVE_TOL * R_M)
    np.testing.assert_allclose(np.asarray(exact), expect, atol=AREA_TOL * R_M)
    pixels_hand = np.pi * R_M**2 / KINECT_D_M**2 / float(kinect_quiet.pixel_sr)
    assert pixels_hand == pytest.approx(260.7, rel=1e-3)
    for seed in range(3):  # the noise floor bound holds whatever the key
        det = _kinect_detect()(
            kinect_quiet,
            cam,
            jnp.eye(3),
            dirs,
            dist,
            geom,
            ids,
            edge,
            BUNDLE_OVERSIZE * R_M,
            KINECT_D_M,
            jnp.eye(3),
            jnp.zeros(3),
            jax.random.PRNGKey(seed),
        )
        assert bool(det.detected)
        np.testing.assert_allclose(np.asarray(det.position_m), np.asarray(exact), atol=KINECT_NOISE_FLOOR_M)
        np.testing.assert_allclose(np.asarray(det.position_m), expect, atol=AREA_TOL * R_M + KINECT_NOISE_FLOOR_M)
        assert float(det.pixels) == pytest.approx(pixels_hand, rel=0.02)
        assert float(det.range_m) == pytest.approx(KINECT_D_M - expect[2], abs=AREA_TOL * R_M + KINECT_NOISE_FLOOR_M)


# ------------------------------------------------------------------- 3. stereo detect

# 30 planes over 0.20-0.40 m: step = 0.20 / 29 = 6.8966e-3 m.
STEP_M = 0.20 / 29
STEREO_D_M = 0.30  # camera to sphere centre: the front cap at 0.25-0.30 m, inside the frustum


@pytest.fixture(scope="module")
def stereo_quiet():
    p = stereo.StereoParams.from_config(config_lib.Config())
    return dataclasses.replace(p, point_noise_m=jnp.asarray(0.0), depth_noise_m=jnp.asarray(0.0))


@functools.cache
def _stereo_detect():
    return jax.jit(stereo.detect)


def _no_hand_eye():
    return stereo.HandEye(R=jnp.eye(3), t_m=jnp.zeros(3))


def _stereo(tiny, p, cam_z, aim, radius, ids, glossy=False, seed=0):
    """stereo.detect from a camera at (0, 0, cam_z) looking down -z (camera frame = world)."""
    cam = jnp.array([0.0, 0.0, cam_z])
    # The occluder is behind (above) every stereo camera used here except the flat-face one,
    # which looks at its top face: one scene, one compile.
    dirs, dist, geom, pts = _shoot(tiny, "full", cam, aim, radius)
    det = _stereo_detect()(
        p,
        cam,
        jnp.eye(3),
        dirs,
        dist,
        geom,
        jnp.asarray(ids),
        radius,
        jnp.linalg.norm(jnp.asarray(aim, jnp.float32) - cam),
        jnp.asarray(glossy),
        _no_hand_eye(),
        jax.random.PRNGKey(seed),
    )
    return det, dist, geom, pts


def test_quantize_depth_by_hand(stereo_quiet):
    # (depth - 0.20) / step -> nearest integer k in [0, 29] -> 0.20 + k * 0.20 / 29
    #   0.25: 7.25 -> 7 -> 0.248276;   0.35: 21.75 -> 22 -> 0.351724;
    #   0.2206: 2.987 -> 3 -> 0.220690;   0.10: clipped to 0 -> 0.20;   0.55: clipped -> 0.40
    depth = jnp.array([0.25, 0.35, 0.2206, 0.10, 0.55, 0.20, 0.40])
    hand = [0.248276, 0.351724, 0.220690, 0.20, 0.40, 0.20, 0.40]
    np.testing.assert_allclose(np.asarray(stereo.quantize_depth(stereo_quiet, depth)), hand, atol=1e-6)
    assert float(stereo_quiet.range_max_m - stereo_quiet.range_min_m) / float(
        stereo_quiet.depth_planes - 1
    ) == pytest.approx(STEP_M, rel=1e-6)


def test_flat_face_reads_its_depth_plane(tiny, stereo_quiet):
    """All rays on the box's top face at depth 0.25 m: the reported depth is plane 7, 0.248276 m."""
    cam_z = OCCLUDER_TOP_Z_M + 0.25
    # Aim at the face 6 cm to -x, disk 4 cm: within the 45 x 30.8 deg frustum at 0.25 m
    # (half widths 0.104 m and 0.069 m).
    aim = (-0.06, 0.0, OCCLUDER_TOP_Z_M)
    det, _, geom, _ = _stereo(tiny, stereo_quiet, cam_z, aim, 0.04, [tiny["occluder"]])
    assert bool(jnp.all(geom == tiny["occluder"])) and bool(det.detected)
    assert cam_z - float(det.position_m[2]) == pytest.approx(0.20 + 7 * STEP_M, abs=1e-5)


FRAMES = 24  # still frames of one pose


def test_still_face_reads_several_planes_with_frame_noise(tiny, stereo_quiet):
    """Noise before the planes (issue 12): a still flat face at 0.25 m reads one plane for
    ever without noise, and with the frame's disparity noise its reads spread over planes
    whose mean comes back towards the true depth (a dither), within the noise's standard error."""
    cam_z = OCCLUDER_TOP_Z_M + 0.25
    aim = (-0.06, 0.0, OCCLUDER_TOP_Z_M)
    noisy = dataclasses.replace(stereo_quiet, depth_noise_m=jnp.asarray(0.01))
    depths = {}
    for name, p in (("quiet", stereo_quiet), ("noisy", noisy)):
        dets = [_stereo(tiny, p, cam_z, aim, 0.04, [tiny["occluder"]], seed=k)[0] for k in range(FRAMES)]
        depths[name] = np.array([cam_z - float(d.position_m[2]) for d in dets])
    assert len(np.unique(np.round(depths["quiet"] / STEP_M))) == 1
    planes = np.unique(np.round((depths["noisy"] - 0.20) / STEP_M))
    assert len(planes) >= 3
    assert np.allclose((depths["noisy"] - 0.20) / STEP_M, np.round((depths["noisy"] - 0.20) / STEP_M), atol=1e-3)
    assert abs(depths["noisy"].mean() - 0.25) < 3 * 0.01 / np.sqrt(FRAMES) + STEP_M / np.sqrt(12 * FRAMES)


def test_frustum_margin_signs_by_hand(stereo_quiet):
    """Points 1 mm inside / outside each of the near, far and side planes."""
    p, eps = stereo_quiet, 1e-3
    th, tv = float(p.tan_half_h), float(p.tan_half_v)
    cos_h = 1 / np.sqrt(1 + th**2)
    pts = jnp.array(
        [
            [0, 0, -(0.40 - eps)],
            [0, 0, -(0.40 + eps)],  # far plane
            [0, 0, -(0.20 + eps)],
            [0, 0, -(0.20 - eps)],  # near plane
            [0.3 * th - eps, 0, -0.3],
            [0.3 * th + eps, 0, -0.3],  # side, measured perpendicular
            [0, -(0.3 * tv - eps), -0.3],
            [0, -(0.3 * tv + eps), -0.3],
        ]
    )
    margin = np.asarray(stereo.frustum_margin_m(p, jnp.zeros(3), jnp.eye(3), pts))
    np.testing.assert_allclose(margin[:4], [eps, -eps, eps, -eps], atol=1e-6)
    np.testing.assert_allclose(margin[4:6], [eps * cos_h, -eps * cos_h], atol=1e-6)
    assert margin[6] > 0 > margin[7]


def test_sphere_just_beyond_far_plane_is_not_kept(tiny, stereo_quiet):
    """The sphere's nearest point 1 mm beyond 0.40 m: nothing kept, nothing detected, no NaN."""
    cam_z = 0.40 + R_M + 1e-3
    det, dist, geom, _ = _stereo(tiny, stereo_quiet, cam_z, (0, 0, 0), R_M, [tiny["ball"]])
    assert bool(jnp.all(geom == tiny["ball"]))  # every ray hits the ball ...
    assert not bool(det.detected) and float(det.pixels) == 0.0  # ... and none is kept
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(det))


def test_sphere_cap_inside_far_plane_by_hand(tiny, stereo_quiet):
    """Centre at D = 0.445 m: only the cap z > z0 = 0.045 m (depth < 0.40 m) is kept.

    The cap's rim is at rho_c = sqrt(r^2 - z0^2) = sqrt(0.0025 - 0.002025) = 0.021794 m; seen
    from the camera it is at tan = rho_c / (D - z0) = 0.054486, which the bundle disk (at the
    centre, radius r) crosses at rho = D tan = 0.024246 m: the kept fraction is
    (0.024246 / 0.05)^2 = 0.23514 (exact, no orthographic approximation).
    """
    D, z0 = 0.40 + R_M - 0.005, R_M - 0.005
    frac_hand = (np.sqrt(R_M**2 - z0**2) * D / (D - z0) / R_M) ** 2
    assert frac_hand == pytest.approx(0.23514, rel=1e-4)
    det, *_ = _stereo(tiny, stereo_quiet, D, (0, 0, 0), R_M, [tiny["ball"]])
    disk_px = np.pi * R_M**2 / D**2 / float(stereo_quiet.pixel_sr)
    assert bool(det.detected)
    assert float(det.pixels) / disk_px == pytest.approx(frac_hand, abs=FRACTION_TOL)


def test_glossy_bias_pulls_toward_the_camera(tiny, stereo_quiet):
    """glossy_probability = 1: every point reads 15 mm short, the centroid moves ~15 mm toward the camera.

    Each point's measured depth is Q(z - b) instead of Q(z), b = 15 mm = 2.175 steps: 2 or 3
    steps less depending on where z falls between planes. The front cap spans 50 mm (7 steps),
    so the fractional parts are spread and the mean shift is b to a fraction of a step;
    the tolerance is a quarter step (1.7 mm).
    """
    always = dataclasses.replace(stereo_quiet, glossy_probability=jnp.asarray(1.0))
    never = dataclasses.replace(stereo_quiet, glossy_probability=jnp.asarray(0.0))
    args = (STEREO_D_M, (0, 0, 0), R_M, [tiny["ball"]])
    matte, *_ = _stereo(tiny, always, *args, glossy=False)
    shiny, *_ = _stereo(tiny, always, *args, glossy=True)
    lucky, *_ = _stereo(tiny, never, *args, glossy=True)
    assert bool(matte.detected & shiny.detected)
    np.testing.assert_array_equal(np.asarray(lucky.position_m), np.asarray(matte.position_m))
    shift = np.asarray(shiny.position_m - matte.position_m)  # the camera is at +z
    bias = float(always.glossy_depth_bias_m)
    assert bias == pytest.approx(0.015)
    assert shift[2] == pytest.approx(bias, abs=STEP_M / 4)
    assert np.hypot(shift[0], shift[1]) < 1e-4  # along the rays: no sideways shift on the axis
    # Unbiased reading: centre + (2r/3 + r^2/(2D)) toward the camera (the perspective term of
    # the Kinect test; 0.03333 + 0.00417 = 0.0375 m, exact quadrature 0.03784 m), to within
    # the plane quantisation averaged over the cap's 7 planes.
    assert STEREO_D_M - float(matte.range_m) == pytest.approx(2 * R_M / 3 + R_M**2 / (2 * STEREO_D_M), abs=STEP_M / 4)


# -------------------------------------------------- 4. the carried item occludes (Sec. 3.5)

PALM_DEPTH_M = 0.30  # palm circle centre on the chosen line of sight, mid-frustum
MIN_OCCLUDED_DROP = 0.05  # pixels lost to the item, as a fraction of the unoccluded count


@pytest.fixture(scope="module")
def gripper():
    cfg = config_lib.replace(config_lib.Config(), {"workcell.tool": "gripper"})
    wc = workcell.load(cfg)
    m = wc.mj_model
    item = m.geom("carried_item").id
    base = sense.sensing_setup(wc, "hand").scene
    housings = [f"kinect_{i}_body" for i in range(4)]  # as sense.sensing_setup
    no_item = raycast.ray_scene(wc, groups=base.groups, exclude_geoms=housings + ["carried_item"])
    assert item in base.ids and item not in no_item.ids
    q = jnp.asarray(wc.home_q)
    cam_pos, cam_rot = jax.jit(lambda q: kinematics.camera_pose(wc, q))(q)
    spec = target_spec(wc, "hand")

    @jax.jit
    def cast_both(mocap_pos, mocap_quat, dirs):
        d = sense.scene_kinematics(wc, q, mocap_pos, mocap_quat)
        c = d.cam_xpos[wc.ids.einh_cam]
        return c, [raycast.cast(s, d.geom_xpos, d.geom_xmat, c, dirs) for s in (base, no_item)]

    mocap = jnp.asarray(wc.mocap_pos0).at[:, 2].set(workcell.PARK_Z_M)  # operator too
    quat = jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (m.nmocap, 1))
    return dict(
        wc=wc,
        m=m,
        item=item,
        cam_pos=np.asarray(cam_pos),
        cam_rot=np.asarray(cam_rot),
        spec=spec,
        cast_both=cast_both,
        mocap=mocap,
        quat=quat,
    )


def _item_in_camera(g):
    """The carried item's corners in the EinH camera frame, from the tool0 geometry alone."""
    m, wc = g["m"], g["wc"]
    cam, item = wc.ids.einh_cam, g["item"]
    assert m.cam_bodyid[cam] == m.geom_bodyid[item] == wc.ids.tool_body  # both ride on tool0
    R_tc, R_ti = np.zeros(9), np.zeros(9)
    mujoco.mju_quat2Mat(R_tc, m.cam_quat[cam])
    mujoco.mju_quat2Mat(R_ti, m.geom_quat[item])
    R_tc, R_ti = R_tc.reshape(3, 3), R_ti.reshape(3, 3)
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    corners_tool = m.geom_pos[item] + (signs * m.geom_size[item]) @ R_ti.T
    return (corners_tool - m.cam_pos[cam]) @ R_tc


def _hand_facing(g, palm_world):
    """mocap pos/quat putting the palm circle's centre at palm_world, its face to the camera."""
    spec = g["spec"]
    quat = workcell.look_at_quat(palm_world, 2 * palm_world - g["cam_pos"])  # body z -> camera
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, quat)
    body = palm_world - R.reshape(3, 3) @ spec.einh_centre_body_m
    return g["mocap"].at[spec.mocap].set(body), g["quat"].at[spec.mocap].set(quat)


def test_carried_item_occludes_the_palm_circle(gripper):
    """Palm circle behind the item's silhouette: pixels drop; moved clear: no ray hits the item.

    Hand geometry (tool0 frame): the camera sits at (0, -0.1, 0.066) looking along
    (0, 0.316, 0.949); the item's centre (0, 0, 0.155) is then at (0, -0.067, -0.116) in the
    camera frame, tan_y = -0.575, well below the frustum's bottom edge -tan_v = -0.276
    (tan 22.5 deg * 480/720), and its line of sight meets finger_r first. So "directly in
    front" is out of view; the item pokes into the view only with its top edge: from the
    corners (both item and camera ride on tool0, so this is fixed) tan_y_top = -0.266, a
    band 0.010 high (~9 of 480 rows) at the bottom of the image, whose middle the finger on
    the camera's side hides. Rays in that band run from the camera into the item. The palm
    circle goes at 0.30 m on a line of sight through the band, on the side of the finger
    with item rays: half of it is below the frustum, and the band takes 33 of the 399 rays
    that see it inside the frustum without the item (8.3 % of the pixels; the detection
    itself survives, 5365 of 5849 px >> 40).
    """
    g = gripper
    p = dataclasses.replace(
        stereo.StereoParams.from_config(g["wc"].config), point_noise_m=jnp.asarray(0.0), depth_noise_m=jnp.asarray(0.0)
    )
    tan_h, tan_v = float(p.tan_half_h), float(p.tan_half_v)
    corners = _item_in_camera(g)
    assert np.all(corners[:, 2] < 0)  # in front of the camera
    tan_y_top = float(np.max(corners[:, 1] / -corners[:, 2]))
    assert tan_y_top > -tan_v, "the carried item never enters the stereo's view"
    # Scan the band: 4 rows x 256 columns of frustum rays (one bundle shape).
    ty = np.linspace(-tan_v, min(tan_y_top, tan_v), 6)[1:-1]
    tx = np.linspace(-tan_h, tan_h, N_RAYS // 4 + 2)[1:-1]
    TX, TY = np.meshgrid(tx, ty)
    d_cam = np.stack([TX.ravel(), TY.ravel(), -np.ones(TX.size)], 1)
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    scan = jnp.asarray(d_cam @ g["cam_rot"].T, jnp.float32)
    cam_pos, ((_, geom), _) = g["cast_both"](g["mocap"], g["quat"], scan)
    np.testing.assert_allclose(np.asarray(cam_pos), g["cam_pos"], atol=1e-6)  # FK == camlight
    on_item = np.asarray(geom) == g["item"]
    assert on_item.any(), "no frustum ray reaches the carried item"
    # Fallback check (rays toward points just beyond the item hit its geom id) holds here;
    # now put the palm on one of those lines of sight, on the side with most item rays.
    side = np.where(TX.ravel() > 0, 1, -1)
    best = 1 if (on_item & (side > 0)).sum() >= (on_item & (side < 0)).sum() else -1
    pick = on_item & (side == best)
    aim_tan = np.array([TX.ravel()[pick].mean(), TY.ravel()[pick].mean()])

    def sense_palm(tan_xy):
        palm = g["cam_pos"] + g["cam_rot"] @ (PALM_DEPTH_M * np.array([tan_xy[0], tan_xy[1], -1.0]))
        mocap, quat = _hand_facing(g, palm)
        radius = g["spec"].einh_radius_m
        cam = jnp.asarray(g["cam_pos"], jnp.float32)
        dirs = camera.bundle_dirs(
            cam, jnp.asarray(palm, jnp.float32), radius, jnp.asarray(camera.sunflower(N_RAYS)), 0.0
        )
        _, rays = g["cast_both"](mocap, quat, dirs)
        dets = [
            _stereo_detect()(
                p,
                cam,
                jnp.asarray(g["cam_rot"]),
                dirs,
                dist,
                geom,
                jnp.asarray(g["spec"].einh_geoms),
                radius,
                jnp.asarray(np.linalg.norm(palm - g["cam_pos"]), jnp.float32),
                jnp.asarray(False),
                _no_hand_eye(),
                jax.random.PRNGKey(0),
            )
            for dist, geom in rays
        ]
        return dets, [np.asarray(geom) for _, geom in rays]

    (occl, open_), (geom_occl, geom_open) = sense_palm(aim_tan)
    blocked = geom_occl == g["item"]
    circle = np.isin(geom_open, g["spec"].einh_geoms)
    assert blocked.any() and circle[blocked].mean() > 0.5  # the item stands where the circle was
    assert float(open_.pixels) > 0
    drop = 1.0 - float(occl.pixels) / float(open_.pixels)
    assert (not bool(occl.detected)) or drop > MIN_OCCLUDED_DROP, drop
    # The hand moved up to the image's middle row, same column and depth: line of sight clear.
    (clear, _), (geom_clear, _) = sense_palm(np.array([aim_tan[0], 0.0]))
    assert not (geom_clear == g["item"]).any() and bool(clear.detected)
    assert float(clear.pixels) > float(occl.pixels)


# The stereo's noise-free in-plane error on the bulls-eye with the tip 5 cm short of its centre,
# the final approach (F-3.3-einh-view): ~1 mm on the red centre; the whole print overflows the
# vertical field and read 9.5 mm.
BULLSEYE_CENTRE_INPLANE_TOL_M = 0.002


def test_stereo_locates_the_bullseye_centre_in_the_final_approach(wc):
    import mujoco

    from benchmarks.centroid_scatter import quiet_stereo
    from hvs_jax import kinematics
    from hvs_jax.sensing import sense, stereo, targets
    from hvs_jax.workcell import PARK_Z_M

    assert targets.SEGMENTED["bullseye"][2] == ("bullseye_centre_mark",)
    s = sense.sensing_setup(wc, "bullseye")
    sp = quiet_stereo(stereo.StereoParams.from_config(wc.config))
    he = stereo.hand_eye(sp, jnp.zeros(3), jnp.zeros(3))
    q = jnp.asarray(wc.home_q)
    tip, rot = (np.asarray(a, np.float64) for a in kinematics.tip_pose(wc, q))
    # The print (body -y) faces the tool: body y along the tool axis, body z along tool x.
    R_world_body = np.stack([np.cross(rot[:, 2], rot[:, 0]), rot[:, 2], rot[:, 0]], axis=1)
    centre = tip + 0.05 * rot[:, 2]
    site = wc.mj_model.site("bullseye_centre").pos
    mocap = np.asarray(wc.mocap_pos0, np.float64).copy()
    mocap[:, 2] = PARK_Z_M
    mocap[s.target.mocap] = centre - R_world_body @ site
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (mocap.shape[0], 1))
    mujoco.mju_mat2Quat(quat[s.target.mocap], R_world_body.reshape(9))
    d = sense.scene_kinematics(wc, q, jnp.asarray(mocap, jnp.float32), jnp.asarray(quat, jnp.float32))
    keys = jax.random.split(jax.random.PRNGKey(0), 16)
    det = jax.jit(jax.vmap(lambda k: sense.sense_stereo(s, sp, he, d, k)))(keys)
    assert bool(np.all(det.detected))
    err = np.asarray(det.position_m, np.float64) - centre
    inplane = err - np.outer(err @ rot[:, 2], rot[:, 2])
    assert np.max(np.linalg.norm(inplane, axis=1)) <= BULLSEYE_CENTRE_INPLANE_TOL_M
