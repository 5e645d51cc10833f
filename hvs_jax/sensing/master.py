"""The Master: EtoH/EinH source switching with hysteresis (paper Sec. 2.1).

EtoH -> EinH once the target is inside the EinH frustum by the hysteresis margin (5 cm);
EinH -> EtoH at once when the target leaves the frustum or is lost (no hysteresis back).
A Kinect-only mode never switches. `switch_soft` is a relaxation with a temperature, for
gradients, that tends to the hard rule as the temperature falls.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

ETOH = 0
EINH = 1


def switch(mode, etoh_margin_m, einh_detected, einh_margin_m, hysteresis_m, kinect_only=False):
    """Next source (ETOH or EINH).

    etoh_margin_m: how far inside the EinH frustum the EtoH estimate of the target is [m];
    einh_detected / einh_margin_m: whether the stereo segmented the target, and how far
    inside its frustum its own estimate lies.
    """
    to_einh = etoh_margin_m >= hysteresis_m
    stay_einh = einh_detected & (einh_margin_m > 0.0)
    nxt = jnp.where(mode == EINH, jnp.where(stay_einh, EINH, ETOH), jnp.where(to_einh, EINH, ETOH))
    return jnp.where(kinect_only, ETOH, nxt).astype(jnp.int32)


def switch_soft(p_einh, etoh_margin_m, einh_detect_prob, einh_margin_m, hysteresis_m, temperature_m):
    """Probability of EinH next, given probability p_einh now; -> `switch` as temperature -> 0."""
    t = jnp.maximum(temperature_m, 1e-6)
    enter = jax.nn.sigmoid((etoh_margin_m - hysteresis_m) / t)
    stay = einh_detect_prob * jax.nn.sigmoid(einh_margin_m / t)
    return (1.0 - p_einh) * enter + p_einh * stay
