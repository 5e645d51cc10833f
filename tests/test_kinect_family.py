"""The identified Kinect family of `hvs calibrate`, at stage level (no fit is run): its CSV,
what a member meets, a member's config, and bad --latencies input."""

import pytest

from hvs_jax import cli
from hvs_jax import config as config_lib
from hvs_jax.experiments import calibrate


@pytest.mark.parametrize("value", ["", "abc", "0.1,-0.2", "3"])
def test_bad_latencies_exit_2(value, capsys, tmp_path):
    assert cli.main(["calibrate", "--out", str(tmp_path / "o"), "--latencies", value]) == 2
    err = capsys.readouterr().err.strip()
    assert "latenc" in err and len(err.splitlines()) == 1


def test_family_csv_and_meets():
    fam = {
        "members": [
            {
                "latency_s": 0.2,
                "fitted": {
                    "kinect.temporal_noise_m": 0.01,
                    "kinect.registration_trans_m": 0.011,
                    "kinect.registration_rot_deg": 0.7,
                },
                "etoh_median_mm": 38.5,
                "registration_mean_mm": 30.1,
                "registration_corner_mm": 35.0,
                "registration_corner_p95_mm": 60.0,
                "registration_absolute_mean_mm": 24.0,
                "meets_etoh": True,
                "meets_registration": False,
                "default": True,
            }
        ]
    }
    lines = calibrate.family_csv(fam).splitlines()
    assert lines[0].split(",") == list(calibrate.FAMILY_CSV_COLUMNS)
    assert lines[1] == "0.2,0.01,0.011,0.7,38.5,30.1,35.0,60.0,24.0,1,0,1"
    assert calibrate.meets(41.7, 38.0) and not calibrate.meets(42.0, 38.0) and not calibrate.meets(None, 38.0)


def test_member_config_applies_latency_and_fit():
    cfg = calibrate.member_config(config_lib.Config(), 0.1, {"kinect.temporal_noise_m": 0.02})
    assert cfg.kinect.latency_s == 0.1 and cfg.kinect.temporal_noise_m == 0.02


def test_default_latency_is_in_the_family():
    assert calibrate.DEFAULT_LATENCY_S in calibrate.FAMILY_LATENCIES_S


def test_registration_fit_meets_both_of_the_papers_figures(wc):
    """Fit 1 on its two targets: Sec. 2.1's ~3 cm mean and Sec. 4's "up to 5 cm" at the far corners
    (95th percentile), each within calibrate.MEETS_REL_TOL, on held-out draws. With one scale on
    both sigmas (the old fit) the corners read 63.5 mm."""
    import dataclasses

    import jax

    from hvs_jax.experiments import tracking
    from hvs_jax.sensing import kinect

    kp = kinect.KinectParams.from_config(wc.config)
    (k_trans, k_rot), _ = calibrate.fit_registration(wc, kp, jax.random.PRNGKey(2018), 60, 0.15)
    kp = dataclasses.replace(
        kp, registration_trans_m=kp.registration_trans_m * k_trans, registration_rot_rad=kp.registration_rot_rad * k_rot
    )
    st = tracking.registration_stats(wc, kp, jax.random.PRNGKey(7))
    assert calibrate.meets(float(st["mean_m"]) * 1e3, tracking.PAPER_REGISTRATION_MEAN_MM)
    assert calibrate.meets(float(st["corner_p95_m"]) * 1e3, tracking.PAPER_REGISTRATION_CORNER_MAX_MM)
