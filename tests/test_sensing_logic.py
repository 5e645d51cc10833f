"""Frustum geometry, EtoH fusion and the Master's switching rule, against hand checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hvs_jax.sensing import camera, fusion, master
from hvs_jax.sensing.detection import Detection

TAN_45_2 = np.tan(np.radians(22.5))  # EinH half-width: 45 deg frustum


def test_frustum_margin_hand_check():
    # A point on the axis at 0.30 m depth in a [0.20, 0.40] m frustum: 0.10 m from near and far;
    # the side planes are 0.30 tan(22.5 deg) cos(22.5 deg) = 0.30 sin(22.5 deg) = 0.1148 m away.
    p = jnp.array([0.0, 0.0, -0.30])
    m = camera.frustum_margin_m(p, TAN_45_2, 10.0, 0.20, 0.40)
    assert float(m) == pytest.approx(0.10, abs=1e-6)
    # 0.10 m to the right at 0.30 m depth: side distance (0.30 tan 22.5 - 0.10) cos 22.5 = 0.0224 m.
    m = camera.frustum_margin_m(jnp.array([0.10, 0.0, -0.30]), TAN_45_2, 10.0, 0.20, 0.40)
    assert float(m) == pytest.approx((0.30 * TAN_45_2 - 0.10) * np.cos(np.radians(22.5)), abs=1e-6)
    # Behind the camera, beyond far, or outside the side: negative.
    for q in ([0, 0, 0.3], [0, 0, -0.5], [0.2, 0, -0.3]):
        assert float(camera.frustum_margin_m(jnp.array(q, float), TAN_45_2, 10.0, 0.2, 0.4)) < 0


def test_bundle_dirs_hit_the_disk():
    pattern = jnp.asarray(camera.sunflower(16))
    cam, aim = jnp.array([1.0, 1.0, 2.0]), jnp.array([0.0, 0.2, 0.5])
    dirs = camera.bundle_dirs(cam, aim, 0.05, pattern, 0.3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-6)
    view = (aim - cam) / jnp.linalg.norm(aim - cam)
    # Every ray passes within the 5 cm disk around the aim point.
    t = (aim - cam) @ view / (dirs @ view)
    miss = jnp.linalg.norm(cam + t[:, None] * dirs - aim, axis=1)
    assert float(miss.max()) <= 0.05 + 1e-5


def test_small_rotation_is_a_rotation_and_nan_free():
    R = camera.small_rotation(jnp.array([0.01, -0.02, 0.03]))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    g = jax.grad(lambda w: camera.small_rotation(w).sum())(jnp.zeros(3))
    assert np.all(np.isfinite(g))


def _dets(ranges, detected, in_view=None, sigma_m=None):
    """Four Kinect detections: camera i reports (i, i, i); ranges double as the view ranges."""
    ranges = jnp.asarray(ranges, jnp.float32)
    pos = jnp.stack([jnp.full(3, float(i)) for i in range(4)])
    detected = jnp.asarray(detected)
    return Detection(
        position_m=pos,
        detected=detected,
        pixels=jnp.full(4, 100.0),
        range_m=jnp.where(detected, ranges, 1e3),
        rays=jnp.full(4, 100, jnp.int32),
        in_view=jnp.ones(4, bool) if in_view is None else jnp.asarray(in_view),
        view_range_m=ranges,
        sigma_m=jnp.full(4, 0.01) if sigma_m is None else jnp.asarray(sigma_m, jnp.float32),
    )


def test_fusion_closest_two():
    d = _dets([2.0, 1.0, 3.0, 1.5], [True, True, True, True])
    np.testing.assert_allclose(fusion.fusion_weights(d), [0, 0.5, 0, 0.5])
    pos, ok = fusion.fuse(d)
    np.testing.assert_allclose(pos, np.full(3, 2.0))
    assert bool(ok)


def test_fusion_closest_two_among_those_with_it_in_view():
    """Sec. 2.2: the two closest "that ... have it in their field of view": camera 1 is the
    closest but does not have the target in view, so cameras 3 and 0 are the pair."""
    d = _dets([2.0, 1.0, 3.0, 1.5], [True, False, True, True], in_view=[True, False, True, True])
    np.testing.assert_allclose(fusion.fusion_weights(d), [0.5, 0, 0, 0.5])


def test_fusion_uses_all_four_when_detection_fails():
    """Sec. 2.2: "The data from all four Kinects is used if target detection fails": camera 1
    has the target in view but fails to segment it (occluded), so every detecting Kinect is averaged."""
    d = _dets([2.0, 1.0, 3.0, 1.5], [True, False, True, True])
    np.testing.assert_allclose(fusion.fusion_weights(d), [1 / 3, 0, 1 / 3, 1 / 3], rtol=1e-6)
    d = _dets([2.0, 1.0, 3.0, 1.5], [False, False, True, False])
    np.testing.assert_allclose(fusion.fusion_weights(d), [0, 0, 1, 0])


def test_fusion_with_one_camera_in_view_falls_back():
    d = _dets([2.0, 1.0, 3.0, 1.5], [True, True, False, False], in_view=[False, True, False, False])
    np.testing.assert_allclose(fusion.fusion_weights(d), [0.5, 0.5, 0, 0])


def test_fusion_with_no_detection_is_a_value_not_nan():
    d = _dets([1e3] * 4, [False] * 4)
    pos, ok = fusion.fuse(d)
    assert not bool(ok) and np.all(np.isfinite(pos))
    for method in fusion.METHODS:
        w = fusion.fusion_weights(d, method)
        assert np.all(np.isfinite(w)) and float(w.sum()) == 0.0


def test_fusion_all_and_inverse_variance():
    d = _dets([2.0, 1.0, 3.0, 1.5], [True, True, True, False], sigma_m=[0.01, 0.02, 0.02, 0.01])
    np.testing.assert_allclose(fusion.fusion_weights(d, "all"), [1 / 3, 1 / 3, 1 / 3, 0], rtol=1e-6)
    w = fusion.fusion_weights(d, "inverse_variance")
    np.testing.assert_allclose(w, [4 / 6, 1 / 6, 1 / 6, 0], rtol=1e-5)


def _pair(m):
    """A six-plane margin as the Master's [inside, range] pair under hysteresis_on = "frustum"."""
    m = jnp.asarray(m, jnp.float32)
    return jnp.stack([m, m], axis=-1)


def _run_master(etoh_margins, einh_detected, einh_margins, hysteresis=0.05, mode=master.ETOH, kinect_only=False):
    modes = []
    for a, b, c in zip(etoh_margins, einh_detected, einh_margins):
        mode = master.switch(mode, _pair(a), b, c, hysteresis, kinect_only)
        modes.append(int(mode))
    return modes


def test_master_no_chatter_at_the_boundary():
    """A target held near the frustum boundary, its estimate noisy by 1 cm: never enters EinH."""
    rng = np.random.default_rng(0)
    margins = 0.0 + 0.01 * rng.standard_normal(500)
    modes = _run_master(margins, [True] * 500, margins)
    assert modes == [master.ETOH] * 500
    # Held 5 cm inside with 1 cm noise: once it enters, it stays while the stereo sees it inside.
    margins = 0.06 + 0.01 * rng.standard_normal(500)
    modes = _run_master(margins, [True] * 500, np.abs(margins))
    switches = np.count_nonzero(np.diff(modes))
    assert switches <= 1 and modes[-1] == master.EINH


def test_master_no_hysteresis_on_the_way_back():
    assert _run_master([0.1], [True], [-1e-4], mode=master.EINH) == [master.ETOH]
    assert _run_master([0.1], [False], [0.1], mode=master.EINH) == [master.ETOH]  # lost
    assert _run_master([0.049], [True], [0.049], mode=master.ETOH) == [master.ETOH]
    assert _run_master([0.05], [True], [0.05], mode=master.ETOH) == [master.EINH]


def test_kinect_only_never_switches():
    assert _run_master([0.2] * 5, [True] * 5, [0.2] * 5, kinect_only=True) == [master.ETOH] * 5


@pytest.mark.parametrize("p_einh", [0.0, 1.0])
def test_soft_switch_tends_to_the_hard_rule(p_einh):
    rng = np.random.default_rng(1)
    a, c = rng.uniform(-0.1, 0.15, 200), rng.uniform(-0.1, 0.15, 200)
    b = rng.uniform(size=200) < 0.7
    hard = np.array([int(master.switch(int(p_einh), _pair(x), y, z, 0.05)) for x, y, z in zip(a, b, c)])
    errs = []
    for t in (1e-2, 1e-3, 1e-5):
        soft = np.asarray(master.switch_soft(p_einh, _pair(a), b.astype(float), c, 0.05, t))
        errs.append(np.abs(soft - hard).mean())
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-3


def test_exit_margin_leaves_einh_earlier():
    """master.exit_margin_m: EinH is left once the target is less than the margin inside the frustum."""
    stay = master.switch(master.EINH, _pair(0.2), True, 0.03, 0.05, False, 0.0)
    leave = master.switch(master.EINH, _pair(0.2), True, 0.03, 0.05, False, 0.04)
    assert int(stay) == master.EINH and int(leave) == master.ETOH


def _step(st, etoh_m, etoh_ok, einh_m, einh_ok, etoh_margin=(0.1, 0.1), einh_margin=0.1):
    return master.master_step(
        st,
        jnp.asarray(etoh_m, jnp.float32),
        jnp.asarray(etoh_ok),
        jnp.asarray(etoh_margin, jnp.float32),
        jnp.asarray(einh_m, jnp.float32),
        jnp.asarray(einh_ok),
        jnp.asarray(einh_margin, jnp.float32),
        0.05,
        jnp.asarray(False),
    )


def test_the_master_keeps_its_last_estimate_when_no_sensor_has_one():
    # Sec. 2.1-2.2: with no EtoH and no EinH estimate this tick (the delay lines hand out zeros
    # or stale rows) the Master's s stays the last one, and the tick has no estimate.
    s_last = jnp.array([0.3, 0.4, 0.5])
    st = master.MasterState.init(s_last)
    new, have = _step(st, [0.0, 0.0, 0.0], False, [0.9, 0.9, 0.9], False, etoh_margin=(-1.0, -1.0))
    np.testing.assert_array_equal(new.s_m, s_last)
    assert not bool(have) and int(new.mode) == master.ETOH


def test_the_master_uses_einhs_estimate_only_when_the_stereo_has_one():
    # EtoH -> EinH depends on the EtoH estimate alone (it is past the 5 cm threshold here), so the
    # Master can pick EinH on a tick the stereo has no detection: s is then EtoH's, not EinH's.
    st = master.MasterState.init(jnp.zeros(3))
    etoh, einh = [0.1, 0.2, 0.3], [0.7, 0.8, 0.9]
    new, have = _step(st, etoh, True, einh, False)
    assert int(new.mode) == master.EINH and bool(have)
    np.testing.assert_array_equal(new.s_m, np.float32(etoh))
    new, _ = _step(new, etoh, True, einh, True)
    np.testing.assert_array_equal(new.s_m, np.float32(einh))


SIGMA_RTOL = 1e-5  # float32


def test_the_fused_error_is_the_root_of_the_weighted_squares():
    # fuse_with_sigma: sigma = sqrt(sum_i w_i^2 sigma_i^2) (independent detections). closest2 picks
    # cameras 1 (1.0 m, sigma 2 cm) and 3 (1.5 m, 1 cm), w = 1/2 each: sqrt(0.25 (4e-4 + 1e-4));
    # inverse variance over the three detecting ones: 1 / sqrt(sum 1 / sigma_i^2).
    d = _dets([2.0, 1.0, 3.0, 1.5], [True, True, False, True], sigma_m=[0.01, 0.02, 0.02, 0.01])
    _, ok, sigma = fusion.fuse_with_sigma(d, "closest2")
    assert bool(ok)
    np.testing.assert_allclose(sigma, np.sqrt(0.25 * (4e-4 + 1e-4)), rtol=SIGMA_RTOL)
    _, _, sigma = fusion.fuse_with_sigma(d, "inverse_variance")
    np.testing.assert_allclose(sigma, 1 / np.sqrt(1e4 + 2.5e3 + 1e4), rtol=SIGMA_RTOL)
