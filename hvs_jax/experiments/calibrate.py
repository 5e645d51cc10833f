"""Fit the sensors' error sizes to paper Sec. 3.1 by gradient, with optax.

Only Sec. 3.1 is a fitting target (docs/design.md, "The loop": calibration). Each sensor gets one scale
k on its calibration error sigmas (Kinect registration translation and rotation together;
stereo hand-eye translation and rotation together), so the configured ratio between the
two is kept. The error draws are reparameterised (sigma * eps with eps fixed: common
random numbers), so the simulated median is a differentiable function of log k, and Adam
drives (log(median / paper median))^2 to zero.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax

from hvs_jax.experiments import tracking
from hvs_jax.sensing import kinect, stereo
from hvs_jax.workcell import Workcell


def _fit(loss_fn, steps: int, learning_rate: float, progress=None):
    log_k = jnp.zeros(())
    # A decaying step: Adam's fixed step keeps circling the root of a noisy median.
    opt = optax.adam(optax.cosine_decay_schedule(learning_rate, steps, alpha=0.02))
    state = opt.init(log_k)
    step = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))
    history = []
    for i in range(steps):
        (loss, med), g = step(log_k)
        updates, state = opt.update(g, state)
        log_k = optax.apply_updates(log_k, updates)
        history.append(
            {
                "step": i,
                "scale": float(jnp.exp(log_k - updates)),
                "median_mm": float(med) * 1e3,
                "loss": float(loss),
                "grad": float(g),
            }
        )
        if progress:
            progress(history[-1])
    return float(jnp.exp(log_k)), history


def fit(wc: Workcell, key, n_rollouts: int = 256, steps: int = 60, learning_rate: float = 0.15, progress=None) -> dict:
    """Fitted scales and the config values they give, with the optimisation histories."""
    ts = tracking.setup(wc)
    kp0 = kinect.KinectParams.from_config(wc.config)
    sp0 = stereo.StereoParams.from_config(wc.config)
    k_etoh, k_einh = jax.random.split(key)

    def etoh_loss(log_k):
        kp = dataclasses.replace(
            kp0,
            registration_trans_m=kp0.registration_trans_m * jnp.exp(log_k),
            registration_rot_rad=kp0.registration_rot_rad * jnp.exp(log_k),
        )
        err, ok = tracking.etoh_errors_m(wc, ts, kp, k_etoh, n_rollouts, wc.config.master.fusion)
        med = tracking.median_of_detected(err, ok)
        return jnp.log(jnp.maximum(med, 1e-6) / (tracking.PAPER_ETOH_MEDIAN_MM * 1e-3)) ** 2, med

    def einh_loss(log_k):
        sp = dataclasses.replace(
            sp0,
            hand_eye_trans_m=sp0.hand_eye_trans_m * jnp.exp(log_k),
            hand_eye_rot_rad=sp0.hand_eye_rot_rad * jnp.exp(log_k),
        )
        err, ok = tracking.einh_errors_m(wc, ts, sp, k_einh, n_rollouts)
        med = tracking.median_of_detected(err, ok)
        return jnp.log(jnp.maximum(med, 1e-6) / (tracking.PAPER_EINH_MEDIAN_MM * 1e-3)) ** 2, med

    tag = lambda name: (lambda h: progress(name, h)) if progress else None
    s_etoh, h_etoh = _fit(etoh_loss, steps, learning_rate, tag("etoh"))
    s_einh, h_einh = _fit(einh_loss, steps, learning_rate, tag("einh"))
    k, s = wc.config.kinect, wc.config.stereo
    return {
        "etoh_scale": s_etoh,
        "einh_scale": s_einh,
        "fitted": {
            "kinect.registration_trans_m": round(k.registration_trans_m * s_etoh, 5),
            "kinect.registration_rot_deg": round(k.registration_rot_deg * s_etoh, 4),
            "stereo.hand_eye_trans_m": round(s.hand_eye_trans_m * s_einh, 5),
            "stereo.hand_eye_rot_deg": round(s.hand_eye_rot_deg * s_einh, 4),
        },
        "history": {"etoh": h_etoh, "einh": h_einh},
        "n_rollouts": n_rollouts,
    }
