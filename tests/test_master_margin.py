"""The Master's EtoH -> EinH margin under each reading of the 5 cm hysteresis (paper Sec. 2.1).

camera.entry_margins_m against an independent computation (each side plane's inward normal
from the cross product of the frustum's edge rays), the region where the rule fires at 30 cm
depth in closed form, and the switch rule under each reading: into EinH only past the
threshold, out of it with no hysteresis.
"""

from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from hvs_jax import config as C
from hvs_jax import workcell
from hvs_jax.sensing import camera, master, sense

TOL_M = 2e-6  # float32 margins of points ~0.3 m from the camera vs float64 references
BISECT_TOL_M = 1e-5  # the bisected edge of the entry region vs its closed form

S = C.Config().stereo
TAN_H = float(np.tan(np.radians(S.fov_h_deg) / 2))
TAN_V = TAN_H * S.height_px / S.width_px  # square pixels, as stereo.StereoParams
NEAR_M, FAR_M = S.range_min_m, S.range_max_m
H_M = C.Config().master.hysteresis_m
READINGS = C.field_meta("master.hysteresis_on")["choices"]

# Camera-frame points (x right, y up, looking along -z): inside, near each plane, outside.
POINTS = np.array(
    [
        [0.0, 0.0, -0.30],
        [0.10, 0.05, -0.30],
        [-0.05, -0.07, -0.26],
        [0.0, 0.0, -0.37],
        [0.0, 0.02, -0.21],
        [0.20, 0.0, -0.30],  # outside the right plane
        [0.0, -0.10, -0.33],  # outside the bottom plane
        [0.0, 0.0, -0.45],  # beyond the far bound
        [0.0, 0.0, -0.15],  # before the near bound
    ]
)


def _reference_planes(p):
    """(near, far, sides (4,)) signed distances [m], each side from its plane's inward unit
    normal: the plane through the camera centre spanned by two adjacent corner rays."""
    corners = [np.array([sx * TAN_H, sy * TAN_V, -1.0]) for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    sides = []
    for a, b in zip(corners, corners[1:] + corners[:1]):
        n = np.cross(a, b)
        n = n / np.linalg.norm(n)
        if np.dot(n, [0.0, 0.0, -1.0]) < 0:  # inward: the optical axis is inside
            n = -n
        sides.append(float(np.dot(n, p)))
    depth = -p[2]
    return depth - NEAR_M, FAR_M - depth, np.array(sides)


def _reference_pair(p, reading):
    near, far, sides = _reference_planes(p)
    if reading == "frustum":
        m = min(near, far, sides.min())
        return np.array([m, m])
    return np.array([min(near, sides.min()), far])  # depth: [near and sides, far bound]


def _margins(p_cam, reading):
    return camera.entry_margins_m(jnp.asarray(p_cam, jnp.float32), TAN_H, TAN_V, NEAR_M, FAR_M, reading)


def _enters(p_cam, reading, hysteresis_m=H_M):
    return bool(master.entry_slack_m(_margins(p_cam, reading), hysteresis_m) >= 0.0)


def test_readings_are_the_config_choices():
    assert tuple(READINGS) == camera.HYSTERESIS_ON
    assert C.Config().master.hysteresis_on == "depth"
    with pytest.raises(ValueError, match="hysteresis_on"):
        _margins(POINTS[0], "radius")


@pytest.mark.parametrize("reading", READINGS)
def test_entry_margins_against_the_plane_normals(reading):
    got = np.asarray(_margins(POINTS, reading))
    want = np.array([_reference_pair(p, reading) for p in POINTS])
    np.testing.assert_allclose(got, want, atol=TOL_M)
    # The six-plane margin (the stereo's own, used for the exit) is the frustum reading's.
    six = np.asarray(camera.frustum_margin_m(jnp.asarray(POINTS, jnp.float32), TAN_H, TAN_V, NEAR_M, FAR_M))
    want_six = [min(near, far, sides.min()) for near, far, sides in map(_reference_planes, POINTS)]
    np.testing.assert_allclose(six, want_six, atol=TOL_M)


def test_margins_are_finite_at_the_camera_centre():
    for reading in READINGS:
        assert np.all(np.isfinite(np.asarray(_margins(np.zeros(3), reading))))


def _half_extent_m(axis, depth_m, reading):
    """Bisect the largest offset along `axis` (0: x, 1: y) at depth_m where the rule fires."""
    lo, hi = 0.0, 0.5
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        p = np.zeros(3)
        p[axis], p[2] = mid, -depth_m
        lo, hi = (mid, hi) if _enters(p, reading) else (lo, mid)
    return lo


def test_entry_region_at_30_cm_in_closed_form():
    """Where EtoH -> EinH fires at 30 cm depth: frustum, |x| <= 7.0 cm and |y| <= 3.1 cm (the
    issue's "box about +-3 cm tall"); depth, the whole 45 deg view, |x| < 12.4, |y| < 8.3 cm."""
    d = 0.30
    sec_h, sec_v = np.sqrt(1 + TAN_H**2), np.sqrt(1 + TAN_V**2)
    want = {
        "frustum": (d * TAN_H - H_M * sec_h, d * TAN_V - H_M * sec_v),
        "depth": (d * TAN_H, d * TAN_V),
    }
    for reading, (wx, wy) in want.items():
        got = (_half_extent_m(0, d, reading), _half_extent_m(1, d, reading))
        np.testing.assert_allclose(got, (wx, wy), atol=BISECT_TOL_M)
    np.testing.assert_allclose(want["frustum"], (0.0701, 0.0310), atol=1e-4)
    np.testing.assert_allclose(want["depth"], (0.1243, 0.0828), atol=1e-4)


def test_entry_depths_on_the_axis():
    """On the axis both readings fire from 35 cm (5 cm inside the 40 cm bound); the frustum
    reading stops at 25 cm (5 cm past the near bound), the depth reading at 20 cm."""
    for reading, nearest in (("frustum", NEAR_M + H_M), ("depth", NEAR_M)):
        for depth, fires in ((FAR_M - H_M + 1e-3, False), (FAR_M - H_M - 1e-3, True), (nearest + 1e-3, True)):
            assert _enters([0.0, 0.0, -depth], reading) == fires, (reading, depth)
        assert not _enters([0.0, 0.0, -(nearest - 1e-3)], reading), reading


def _tip_in_camera_m():
    """The touch tool's tip in the EinH camera frame (rigid on the arm: any pose will do)."""
    wc = workcell.load(C.Config())
    m, d = wc.mj_model, mujoco.MjData(wc.mj_model)
    d.qpos[:6] = wc.home_q
    mujoco.mj_forward(m, d)
    R = d.cam_xmat[wc.ids.einh_cam].reshape(3, 3)
    return (d.site_xpos[wc.ids.tip_site] - d.cam_xpos[wc.ids.einh_cam]) @ R


def test_tip_resting_on_the_bullseye():
    """The disc under a resting tip: 4.7 cm inside the frustum (the bottom plane), short of the
    5 cm frustum threshold; under "depth" 14.6 cm inside the far bound, past it by 9.6 cm."""
    p = _tip_in_camera_m()
    np.testing.assert_allclose(np.asarray(_margins(p, "frustum")), _reference_pair(p, "frustum"), atol=TOL_M)
    np.testing.assert_allclose(np.asarray(_margins(p, "depth")), _reference_pair(p, "depth"), atol=TOL_M)
    inside, far = _reference_pair(p, "depth")
    assert 0.04 < inside < H_M and far > H_M + 0.05
    assert not _enters(p, "frustum") and _enters(p, "depth")


def _run(points, einh_detected, einh_margins, reading, mode=master.ETOH):
    modes = []
    for p, det, em in zip(points, einh_detected, einh_margins):
        mode = master.switch(mode, _margins(p, reading), det, em, H_M)
        modes.append(int(mode))
    return modes


@pytest.mark.parametrize("reading", READINGS)
def test_switch_enters_past_the_threshold_and_leaves_without_hysteresis(reading):
    # Approach on the axis from 45 to 25 cm: EtoH until 35 cm, EinH from there.
    depths = np.linspace(0.45, 0.25, 21)
    pts = [[0.0, 0.0, -z] for z in depths]
    six = [float(camera.frustum_margin_m(jnp.asarray(p), TAN_H, TAN_V, NEAR_M, FAR_M)) for p in pts]
    modes = _run(pts, [True] * 21, six, reading)
    first = modes.index(master.EINH)
    assert depths[first] <= FAR_M - H_M + 1e-6 < depths[first - 1]
    assert modes[first:] == [master.EINH] * (21 - first)
    # In EinH, back at once: the stereo's estimate 0.1 mm outside, or no detection.
    at = [0.0, 0.0, -0.30]
    assert _run([at], [True], [-1e-4], reading, mode=master.EINH) == [master.ETOH]
    assert _run([at], [False], [0.1], reading, mode=master.EINH) == [master.ETOH]
    # Receding to 39 cm (1 cm inside the far bound) keeps EinH: no hysteresis on the way out.
    assert _run([[0.0, 0.0, -0.39]], [True], [0.01], reading, mode=master.EINH) == [master.EINH]


def test_readings_differ_off_axis_and_after_a_missed_frame_at_the_disc():
    """5 cm above the axis at 30 cm only the depth reading enters; at the resting tip a missed
    stereo frame sends both to EtoH, and only the depth reading comes back."""
    off = [0.0, 0.05, -0.30]
    assert not _enters(off, "frustum") and _enters(off, "depth")
    p = _tip_in_camera_m()
    six = float(camera.frustum_margin_m(jnp.asarray(p, jnp.float32), TAN_H, TAN_V, NEAR_M, FAR_M))
    for reading, back in (("frustum", master.ETOH), ("depth", master.EINH)):
        modes = _run([p] * 3, [True, False, True], [six] * 3, reading, mode=master.EINH)
        assert modes == [master.EINH, master.ETOH, back], reading


@pytest.mark.parametrize("reading", READINGS)
@pytest.mark.parametrize("p_einh", [0.0, 1.0])
def test_soft_switch_uses_the_same_margin(reading, p_einh):
    """switch_soft (the relaxed Master of `hvs tune`) -> switch as T -> 0 under each reading."""
    rng = np.random.default_rng(2)
    z = -rng.uniform(0.15, 0.45, 300)
    pts = np.stack([rng.uniform(-0.2, 0.2, 300), rng.uniform(-0.12, 0.12, 300), z], axis=1)
    a = _margins(pts, reading)
    c = rng.uniform(-0.1, 0.15, 300)
    b = rng.uniform(size=300) < 0.7
    hard = np.asarray(master.switch(jnp.full(300, int(p_einh)), a, jnp.asarray(b), jnp.asarray(c), H_M))
    errs = []
    for t in (1e-2, 1e-3, 1e-5):
        soft = np.asarray(master.switch_soft(p_einh, a, b.astype(float), c, H_M, t))
        assert np.all(np.isfinite(soft))
        errs.append(np.abs(soft - hard).mean())
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-3


def test_sensing_setup_reads_the_reading():
    for reading in READINGS:
        wc = workcell.load(C.replace(C.Config(), {"master.hysteresis_on": reading}))
        assert sense.sensing_setup(wc, "bullseye").hysteresis_on == reading
