"""Fit the sensors' error sizes to what the paper measured of its sensors, by gradient (optax).

Fit targets are only the paper's measurements of the sensors and the cell (docs/fidelity.md,
"The rule"); Table 1, straw and hand stay predictions. Four one-scale fits, each a scale k
on configured sigmas (so the configured ratio between a translation and a rotation sigma
is kept), in this order:

1. Kinect registration (translation and rotation together) to Sec. 2.1's marker residual,
   "~3 cm on average" (`tracking.registration_stats`); Sec. 4's "up to 5 cm error in the
   far corners of the table" is then a check, not a target.
2. Kinect temporal noise to Sec. 3.1's EtoH median, 38 mm, with the registration of 1 and
   the lag of the ~5 Hz frames and latency at 10 cm/s (`tracking.etoh_errors_m`).
3. Stereo hand-eye (translation and rotation together) to Sec. 2.1's "~1 cm" static EinH
   error, read as the error left once the frame-to-frame noise is averaged away
   (`tracking.static_params`); it does not depend on the noise.
4. Stereo per-frame depth noise to Sec. 3.1's EinH median, 18 mm per detection; the depth
   planes are rounded after the noise, a step of zero gradient, so this fit sees them as
   their dither (stereo.dither_depth: the rounding error's distribution once the noise is
   wider than a plane); `hvs tracking` then reports the rounded model's median.

The error draws are reparameterised (sigma * eps with eps fixed: common
random numbers), so each statistic is a differentiable function of log k, and Adam with
a decaying step drives (log(statistic / paper's value))^2 to zero.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax

from hvs_jax import sizes
from hvs_jax.experiments import tracking
from hvs_jax.sensing import kinect, stereo
from hvs_jax.workcell import Workcell


def _fit(loss_fn, steps: int, learning_rate: float, progress=None, name: str = ""):
    """Fit log_k; loss_fn returns (loss, (statistic, detections)). No detection at the start:
    tracking.Undefined (nothing to fit), before any step is taken or reported."""
    log_k = jnp.zeros(())
    # A decaying step: Adam's fixed step keeps circling the root of a noisy median.
    opt = optax.adam(optax.cosine_decay_schedule(learning_rate, steps, alpha=0.02))
    state = opt.init(log_k)
    step = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))
    history = []
    for i in range(steps):
        (loss, (stat, detected)), g = step(log_k)
        if i == 0 and int(detected) == 0:
            raise tracking.Undefined(f"calibrate: the {name} statistic has no detection to fit (a median of nothing)")
        updates, state = opt.update(g, state)
        log_k = optax.apply_updates(log_k, updates)
        history.append(
            {
                "step": i,
                "scale": float(jnp.exp(log_k - updates)),
                "stat_mm": float(stat) * 1e3,
                "loss": float(loss),
                "grad": float(g),
            }
        )
        if progress:
            progress(history[-1])
    return float(jnp.exp(log_k)), history


def _log_ratio_sq(stat_m, paper_mm):
    return jnp.log(jnp.maximum(stat_m, 1e-6) / (paper_mm * 1e-3)) ** 2


def _scaled(params, log_k, *names):
    return dataclasses.replace(params, **{n: getattr(params, n) * jnp.exp(log_k) for n in names})


def fit(wc: Workcell, key, n_rollouts: int = 256, steps: int = 60, learning_rate: float = 0.15, progress=None) -> dict:
    """Fitted scales and the config values they give, with the optimisation histories."""
    ts = tracking.setup(wc)
    sizes.check(n_rollouts, tracking.rollout_bytes(ts), "calibrate")
    kp = kinect.KinectParams.from_config(wc.config)
    sp = stereo.StereoParams.from_config(wc.config)
    k_reg, k_etoh, k_einh = jax.random.split(key, 3)
    fusion = wc.config.master.fusion
    tag = lambda name: (lambda h: progress(name, h)) if progress else None  # noqa: E731
    scales, history = {}, {}

    def registration_loss(log_k):
        st = tracking.registration_stats(wc, _scaled(kp, log_k, "registration_trans_m", "registration_rot_rad"), k_reg)
        return _log_ratio_sq(st["mean_m"], tracking.PAPER_REGISTRATION_MEAN_MM), (st["mean_m"], 1)

    scales["registration"], history["registration"] = _fit(
        registration_loss, steps, learning_rate, tag("registration"), "registration"
    )
    kp = _scaled(kp, jnp.log(scales["registration"]), "registration_trans_m", "registration_rot_rad")

    def etoh_loss(log_k):
        err, ok = tracking.etoh_errors_m(wc, ts, _scaled(kp, log_k, "temporal_noise_m"), k_etoh, n_rollouts, fusion)
        med = tracking.median_of_detected(err, ok)
        return _log_ratio_sq(med, tracking.PAPER_ETOH_MEDIAN_MM), (med, jnp.sum(ok))

    scales["temporal_noise"], history["temporal_noise"] = _fit(
        etoh_loss, steps, learning_rate, tag("etoh"), "EtoH (Kinect)"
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
        diff, ok = tracking.einh_diffs_m(wc, ts, _scaled(sp, log_k, "depth_noise_m"), k_einh, n_rollouts, dither=True)
        err, ok = tracking.einh_errors_m(diff, ok)
        med = tracking.median_of_detected(err, ok)
        return _log_ratio_sq(med, tracking.PAPER_EINH_MEDIAN_MM), (med, jnp.sum(ok))

    scales["depth_noise"], history["depth_noise"] = _fit(einh_loss, steps, learning_rate, tag("einh"), "EinH (stereo)")

    k, st = wc.config.kinect, wc.config.stereo
    return {
        "scales": scales,
        "fitted": {
            "kinect.registration_trans_m": round(k.registration_trans_m * scales["registration"], 5),
            "kinect.registration_rot_deg": round(k.registration_rot_deg * scales["registration"], 4),
            "kinect.temporal_noise_m": round(k.temporal_noise_m * scales["temporal_noise"], 5),
            "stereo.hand_eye_trans_m": round(st.hand_eye_trans_m * scales["hand_eye"], 5),
            "stereo.hand_eye_rot_deg": round(st.hand_eye_rot_deg * scales["hand_eye"], 4),
            "stereo.depth_noise_m": round(st.depth_noise_m * scales["depth_noise"], 5),
        },
        "history": history,
        "n_rollouts": n_rollouts,
    }
