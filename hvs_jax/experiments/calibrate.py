"""Fit the sensors' error sizes to what the paper measured of its sensors, by gradient (optax).

Fit targets are only the paper's measurements of the sensors and the cell (docs/fidelity.md,
"The rule"); Table 1, straw and hand stay predictions. Four fits, each of scales k on
configured sigmas, in this order:

1. Kinect registration (a scale on the translation and one on the rotation) to Sec. 2.1's
   marker residual, "~3 cm on average", and Sec. 4's "up to 5 cm error in the far corners of
   the table" as the corners' 95th percentile (`tracking.registration_stats`).
2. Kinect temporal noise to Sec. 3.1's EtoH median, 38 mm, with the registration of 1 and
   the lag of the ~5 Hz frames and latency at 10 cm/s (`tracking.etoh_errors_m`).
3. Stereo hand-eye (translation and rotation together) to Sec. 2.1's "~1 cm" static EinH
   error, read as the hand-eye calibration's own residual: every other stereo term off
   (`tracking.static_params`); it depends on neither the per-pose error nor the noise.
4. Stereo per-pose static error (`stereo.pose_error_m`) to Sec. 3.1's EinH median, 18 mm
   per detection over still poses, with the hand-eye of 3 and the per-frame noise at its
   prior (`stereo.depth_noise_m`, not fitted: the 18 mm identifies only the combination of
   the two, docs/fidelity.md F-3.1-einh-median); the per-pose error enters after the depth
   planes, so the fit runs the rounded model itself.

The error draws are reparameterised (sigma * eps with eps fixed: common
random numbers), so each statistic is a differentiable function of log k, and Adam with
a decaying step drives (log(statistic / paper's value))^2 to zero.

The family (`fit_family`): Sec. 3.1's 38 mm is met by many (latency, temporal noise) pairs,
since the lag of a late estimate at 10 cm/s and the per-frame noise add to one median, and
the paper gives no latency. So fit 2 is repeated for each latency of the stated physical
range (`FAMILY_LATENCIES_S`, docs/fidelity.md F-3-latency); fits 1, 3 and 4 do not depend on
the Kinect latency and are done once. Each member records its fitted noise and the
figures it achieves (38 mm, 3 cm, the far corners), beside the noise's physical prior
(`kinect.centroid_jitter_prior_m`); `hvs table1 --band` runs Table 1 for each member.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

from hvs_jax import config as config_lib
from hvs_jax import progress as progress_lib
from hvs_jax import sizes, workcell
from hvs_jax.experiments import tracking
from hvs_jax.sensing import kinect, stereo
from hvs_jax.workcell import Workcell

# The physical range of the Kinects' capture-to-Master latency (docs/fidelity.md F-3-latency):
# a ~5 Hz four-Kinect ROS + Matlab pipeline, whole ticks of 0.1 s.
FAMILY_LATENCIES_S = (0.1, 0.2, 0.3)
# The latency of the default member (docs/fidelity.md F-3-latency): the one both physical
# priors allow. A pipeline delivering ~5 Hz one frame at a time spends at least one frame
# period (0.2 s) on each, plus the Kinect's frame buffering, the ROS hop and the Master's
# cycle: 0.3 s in whole ticks. And its fitted noise is the one nearest the published-noise
# prior (F-3.3-temporal-noise). Chosen from the family's sensor fits, before any Table 1 run.
DEFAULT_LATENCY_S = 0.3
# The Kinect ranges over which the temporal-noise prior is given (the cell's Kinects to the
# EtoH path, assumed) and the boundary pixels' membership sd (a fair coin, assumed).
PRIOR_RANGES_M = (1.5, 2.5, 3.5)
PRIOR_BOUNDARY_SD = 0.5
# A member meets a target when its achieved statistic is within this of the paper's number.
MEETS_REL_TOL = 0.10


def _fit(loss_fn, steps: int, learning_rate: float, progress=None, name: str = "", n_scales: int = 0):
    """Fit log_k (a scalar, or n_scales of them); loss_fn returns (loss, (statistic, detections)).
    No detection at the start: tracking.Undefined (nothing to fit), before any step is taken or
    reported."""
    log_k = jnp.zeros((n_scales,) if n_scales else ())
    value = lambda x: np.asarray(x).tolist()  # noqa: E731  a float, or a list of n_scales
    # A decaying step: Adam's fixed step keeps circling the root of a noisy median.
    opt = optax.adam(optax.cosine_decay_schedule(learning_rate, steps, alpha=0.02))
    state = opt.init(log_k)
    step = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))
    history = []
    with progress_lib.bar(steps, f"calibrate {name}", "steps") as bar:
        for i in range(steps):
            (loss, (stat, detected)), g = step(log_k)
            if i == 0 and int(detected) == 0:
                raise tracking.Undefined(
                    f"calibrate: the {name} statistic has no detection to fit (a median of nothing)"
                )
            updates, state = opt.update(g, state)
            log_k = optax.apply_updates(log_k, updates)
            history.append(
                {
                    "step": i,
                    "scale": value(jnp.exp(log_k - updates)),
                    "stat_mm": value(jnp.asarray(stat) * 1e3),
                    "loss": float(loss),
                    "grad": value(g),
                }
            )
            bar.update(1)
            if progress:
                progress(history[-1])
    return value(jnp.exp(log_k)), history


def _log_ratio_sq(stat_m, paper_mm):
    return jnp.log(jnp.maximum(stat_m, 1e-6) / (paper_mm * 1e-3)) ** 2


def _scaled(params, log_k, *names):
    return dataclasses.replace(params, **{n: getattr(params, n) * jnp.exp(log_k) for n in names})


def fit_registration(wc: Workcell, kp: kinect.KinectParams, key, steps, learning_rate, progress=None):
    """Fit 1: two scales, on kp's translation and rotation sigmas, to the registration's two
    figures: Sec. 2.1's ~30 mm mean residual between cameras and Sec. 4's "up to 5 cm error in
    the far corners of the table", read as the corners' 95th percentile (docs/fidelity.md
    F-2.1-registration-residual). The rotation's lever arm grows towards the corners, so the two
    identify the split. ([translation scale, rotation scale], history)."""

    def registration_loss(log_k):
        kp_ = dataclasses.replace(
            kp,
            registration_trans_m=kp.registration_trans_m * jnp.exp(log_k[0]),
            registration_rot_rad=kp.registration_rot_rad * jnp.exp(log_k[1]),
        )
        st = tracking.registration_stats(wc, kp_, key)
        loss = _log_ratio_sq(st["mean_m"], tracking.PAPER_REGISTRATION_MEAN_MM) + _log_ratio_sq(
            st["corner_p95_m"], tracking.PAPER_REGISTRATION_CORNER_MAX_MM
        )
        return loss, (jnp.stack([st["mean_m"], st["corner_p95_m"]]), 1)

    return _fit(registration_loss, steps, learning_rate, progress, "registration", n_scales=2)


def fit_temporal_noise(wc: Workcell, ts, kp, key, n_rollouts, steps, learning_rate, progress=None):
    """Fit 2: the temporal-noise scale on kp's to Sec. 3.1's 38 mm EtoH median, with wc's
    latency and kp's registration. (scale, history)."""
    fusion = wc.config.master.fusion

    def etoh_loss(log_k):
        err, ok = tracking.etoh_errors_m(wc, ts, _scaled(kp, log_k, "temporal_noise_m"), key, n_rollouts, fusion)
        med = tracking.median_of_detected(err, ok)
        return _log_ratio_sq(med, tracking.PAPER_ETOH_MEDIAN_MM), (med, jnp.sum(ok))

    return _fit(etoh_loss, steps, learning_rate, progress, "EtoH (Kinect)")


def fit(wc: Workcell, key, n_rollouts: int = 256, steps: int = 60, learning_rate: float = 0.15, progress=None) -> dict:
    """Fitted scales and the config values they give, with the optimisation histories (at
    wc's Kinect latency)."""
    ts = tracking.setup(wc)
    sizes.check(n_rollouts, tracking.rollout_bytes(ts), "calibrate")
    kp = kinect.KinectParams.from_config(wc.config)
    sp = stereo.StereoParams.from_config(wc.config)
    k_reg, k_etoh, k_einh = jax.random.split(key, 3)
    tag = lambda name: (lambda h: progress(name, h)) if progress else None  # noqa: E731
    scales, history = {}, {}

    scales["registration"], history["registration"] = fit_registration(
        wc, kp, k_reg, steps, learning_rate, tag("registration")
    )
    k_trans, k_rot = scales["registration"]
    kp = dataclasses.replace(
        kp, registration_trans_m=kp.registration_trans_m * k_trans, registration_rot_rad=kp.registration_rot_rad * k_rot
    )

    scales["temporal_noise"], history["temporal_noise"] = fit_temporal_noise(
        wc, ts, kp, k_etoh, n_rollouts, steps, learning_rate, tag("etoh")
    )

    def static_loss(log_k):
        sp_ = tracking.static_params(_scaled(sp, log_k, "hand_eye_trans_m", "hand_eye_rot_rad"))
        diff, ok = tracking.einh_diffs_m(wc, ts, sp_, k_einh, n_rollouts)
        err, ok = tracking.einh_static_errors_m(diff, ok)
        med = tracking.median_of_detected(err, ok)
        return _log_ratio_sq(med, tracking.PAPER_EINH_STATIC_MM), (med, jnp.sum(ok))

    scales["hand_eye"], history["hand_eye"] = _fit(
        static_loss, steps, learning_rate, tag("einh_static"), "static EinH (stereo)"
    )
    sp = _scaled(sp, jnp.log(scales["hand_eye"]), "hand_eye_trans_m", "hand_eye_rot_rad")

    def einh_loss(log_k):
        diff, ok = tracking.einh_diffs_m(wc, ts, _scaled(sp, log_k, "pose_error_m"), k_einh, n_rollouts)
        err, ok = tracking.einh_errors_m(diff, ok)
        med = tracking.median_of_detected(err, ok)
        return _log_ratio_sq(med, tracking.PAPER_EINH_MEDIAN_MM), (med, jnp.sum(ok))

    scales["pose_error"], history["pose_error"] = _fit(einh_loss, steps, learning_rate, tag("einh"), "EinH (stereo)")

    k, st = wc.config.kinect, wc.config.stereo
    return {
        "scales": scales,
        "fitted": {
            "kinect.registration_trans_m": round(k.registration_trans_m * k_trans, 5),
            "kinect.registration_rot_deg": round(k.registration_rot_deg * k_rot, 4),
            "kinect.temporal_noise_m": round(k.temporal_noise_m * scales["temporal_noise"], 5),
            "stereo.hand_eye_trans_m": round(st.hand_eye_trans_m * scales["hand_eye"], 5),
            "stereo.hand_eye_rot_deg": round(st.hand_eye_rot_deg * scales["hand_eye"], 4),
            "stereo.pose_error_m": round(st.pose_error_m * scales["pose_error"], 5),
        },
        "history": history,
        "n_rollouts": n_rollouts,
    }


def temporal_noise_prior_m(wc: Workcell) -> dict:
    """The temporal noise's physical prior [m] for the ball at PRIOR_RANGES_M (F-3.3-temporal-noise)."""
    kp = kinect.KinectParams.from_config(wc.config)
    r = float(wc.mj_model.geom("ball").size[0])
    return {
        f"{z:.1f}": float(kinect.centroid_jitter_prior_m(kp, r, jnp.float32(z), PRIOR_BOUNDARY_SD))
        for z in PRIOR_RANGES_M
    }


def meets(achieved_mm, paper_mm, tol: float = MEETS_REL_TOL) -> bool:
    """Whether a member's achieved statistic is within tol (relative) of the paper's."""
    return achieved_mm is not None and abs(achieved_mm - paper_mm) <= tol * paper_mm


def member_config(cfg: config_lib.Config, latency_s: float, fitted: dict) -> config_lib.Config:
    """The config of one family member: cfg at latency_s with the member's fitted values."""
    return config_lib.replace(cfg, {"kinect.latency_s": latency_s, **fitted})


# Where each other member's noise fit starts [m]: above every member's fit, so that it descends the
# EtoH median's slope. From below, where the lag and registration alone set the median, the median
# hardly moves with the noise and the fit stalls (from 3 mm at 0.1 s latency it stopped at 4.3 mm,
# the median at 24.8 mm against 38, with 60 steps).
FAMILY_NOISE_START_M = 0.03


def fit_family(
    cfg: config_lib.Config,
    key,
    latencies_s=FAMILY_LATENCIES_S,
    n_rollouts: int = 256,
    steps: int = 60,
    learning_rate: float = 0.15,
    progress=None,
) -> dict:
    """The identified family: `fit` once (registration and stereo, and the noise at cfg's
    latency), then fit 2 again for each other latency from FAMILY_NOISE_START_M, each member's achieved Sec. 3.1 median,
    Sec. 2.1 mean residual and Sec. 4 corners measured at its fitted values on held-out draws
    of the same size (`key` folded). The default member is DEFAULT_LATENCY_S's."""
    if not latencies_s:
        raise ValueError("calibrate: no latency given for the family")
    base = fit(workcell.load(cfg), key, n_rollouts, steps, learning_rate, progress)
    shared = {k: v for k, v in base["fitted"].items() if k != "kinect.temporal_noise_m"}
    _, k_etoh, _ = jax.random.split(key, 3)
    k_check = jax.random.fold_in(key, 1)
    members = []
    for lat in latencies_s:
        start = {"kinect.temporal_noise_m": FAMILY_NOISE_START_M}
        wc = workcell.load(config_lib.replace(cfg, {"kinect.latency_s": float(lat), **shared, **start}))
        ts = tracking.setup(wc)
        kp = kinect.KinectParams.from_config(wc.config)
        if np.isclose(lat, cfg.kinect.latency_s):  # the base fit is this member's
            noise, history = base["fitted"]["kinect.temporal_noise_m"], base["history"]["temporal_noise"]
        else:
            tag = (lambda h, lat=lat: progress(f"etoh@{lat:.1f}s", h)) if progress else None
            scale, history = fit_temporal_noise(wc, ts, kp, k_etoh, n_rollouts, steps, learning_rate, tag)
            noise = round(wc.config.kinect.temporal_noise_m * scale, 5)
        fitted = {**shared, "kinect.temporal_noise_m": noise}
        check = member_figures(member_config(cfg, float(lat), fitted), k_check, n_rollouts)
        members.append(
            {
                "latency_s": float(lat),
                "fitted": fitted,
                "fit_etoh_median_mm": history[-1]["stat_mm"],
                **check,
                "meets_etoh": meets(check["etoh_median_mm"], tracking.PAPER_ETOH_MEDIAN_MM),
                "meets_registration": meets(check["registration_mean_mm"], tracking.PAPER_REGISTRATION_MEAN_MM)
                and meets(check["registration_corner_p95_mm"], tracking.PAPER_REGISTRATION_CORNER_MAX_MM),
                "default": bool(np.isclose(lat, DEFAULT_LATENCY_S)),
            }
        )
    return {
        "members": members,
        "default_latency_s": DEFAULT_LATENCY_S,
        "temporal_noise_prior_m": temporal_noise_prior_m(workcell.load(cfg)),
        "prior_boundary_sd": PRIOR_BOUNDARY_SD,
        "base": base,
        "n_rollouts": n_rollouts,
    }


def member_figures(cfg: config_lib.Config, key, n_rollouts: int) -> dict:
    """What a member achieves of the fitted figures [mm]: the EtoH median (Sec. 3.1) and the
    registration's mean residual and far corners (Sec. 2.1, 4), on draws of key."""
    wc = workcell.load(cfg)
    ts = tracking.setup(wc)
    kp = kinect.KinectParams.from_config(cfg)
    k_etoh, k_reg = jax.random.split(key)
    err, ok = jax.jit(lambda kp_, k: tracking.etoh_errors_m(wc, ts, kp_, k, n_rollouts, cfg.master.fusion))(kp, k_etoh)
    err, ok = np.asarray(err), np.asarray(ok)
    reg = jax.jit(lambda kp_, k: tracking.registration_stats(wc, kp_, k))(kp, k_reg)
    return {
        "etoh_median_mm": float(np.median(err[ok]) * 1e3) if ok.any() else None,
        "registration_mean_mm": float(reg["mean_m"]) * 1e3,
        "registration_corner_mm": float(reg["corner_mean_m"]) * 1e3,
        "registration_corner_p95_mm": float(reg["corner_p95_m"]) * 1e3,
        "registration_absolute_mean_mm": float(reg["absolute_mean_m"]) * 1e3,
    }


FAMILY_CSV_COLUMNS = (
    "latency_s",
    "temporal_noise_m",
    "registration_trans_m",
    "registration_rot_deg",
    "etoh_median_mm",
    "registration_mean_mm",
    "registration_corner_mm",
    "registration_corner_p95_mm",
    "registration_absolute_mean_mm",
    "meets_etoh",
    "meets_registration",
    "default",
)


def family_csv(family: dict) -> str:
    """The family as CSV text, one member a row (FAMILY_CSV_COLUMNS)."""
    rows = [",".join(FAMILY_CSV_COLUMNS)]
    for m in family["members"]:
        f = m["fitted"]
        vals = dict(
            latency_s=m["latency_s"],
            temporal_noise_m=f["kinect.temporal_noise_m"],
            registration_trans_m=f["kinect.registration_trans_m"],
            registration_rot_deg=f["kinect.registration_rot_deg"],
            **{c: m[c] for c in FAMILY_CSV_COLUMNS[4:9]},
            meets_etoh=int(m["meets_etoh"]),
            meets_registration="" if m.get("meets_registration") is None else int(m["meets_registration"]),
            default=int(m["default"]),
        )
        rows.append(",".join("" if vals[c] is None else str(vals[c]) for c in FAMILY_CSV_COLUMNS))
    return "\n".join(rows) + "\n"
