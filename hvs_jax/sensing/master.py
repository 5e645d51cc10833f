"""The Master: EtoH/EinH source switching with hysteresis (paper Sec. 2.1).

EtoH -> EinH once the EtoH estimate of the target is inside the EinH frustum and the 5 cm
hysteresis past the boundary it reads (`master.hysteresis_on`, camera.entry_margins_m:
"depth", the default, 5 cm inside the far depth bound; "frustum", 5 cm inside all six
planes); EinH -> EtoH at once when the target leaves the frustum (by master.exit_margin_m,
0 in the paper: no hysteresis back) or is lost.
A Kinect-only mode never switches. `switch_soft` is a relaxation with a temperature, for
gradients, that tends to the hard rule as the temperature falls.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jax.tree_util import register_dataclass

ETOH = 0
EINH = 1


def entry_slack_m(etoh_margins_m, hysteresis_m):
    """How far past the EtoH -> EinH threshold the EtoH estimate is [m]; >= 0: switch.

    etoh_margins_m (..., 2) = [inside, range] from camera.entry_margins_m: the rule is
    inside >= 0 and range >= hysteresis_m, i.e. min(inside, range - hysteresis_m) >= 0.
    Paper Sec. 2.1: "There is a 5 cm hysteresis difference threshold when switching from
    EtoH to EinH". Under "frustum" inside = range, so this is margin - hysteresis_m.
    """
    return jnp.minimum(etoh_margins_m[..., 0], etoh_margins_m[..., 1] - hysteresis_m)


def switch(mode, etoh_margin_m, einh_detected, einh_margin_m, hysteresis_m, kinect_only=False, exit_margin_m=0.0):
    """Next source (ETOH or EINH).

    etoh_margin_m (..., 2): [inside, range] margins of the EtoH estimate of the target in
    the EinH frustum [m] (camera.entry_margins_m, under master.hysteresis_on);
    einh_detected / einh_margin_m: whether the stereo segmented the target, and how far
    inside its frustum (all six planes) its own estimate lies. Paper Sec. 2.1: "If the
    target goes out of the EinH view-frustum, the master switches back ... There is no
    hysteresis when switching from EinH to EtoH."
    """
    to_einh = entry_slack_m(etoh_margin_m, hysteresis_m) >= 0.0
    stay_einh = einh_detected & (einh_margin_m > exit_margin_m)
    nxt = jnp.where(mode == EINH, jnp.where(stay_einh, EINH, ETOH), jnp.where(to_einh, EINH, ETOH))
    return jnp.where(kinect_only, ETOH, nxt).astype(jnp.int32)


def switch_soft(p_einh, etoh_margin_m, einh_detect_prob, einh_margin_m, hysteresis_m, temperature_m, exit_margin_m=0.0):
    """Probability of EinH next, given probability p_einh now; -> `switch` as temperature -> 0.

    The same margins as `switch`: entering is sigmoid(entry_slack_m / T), staying
    einh_detect_prob * sigmoid((einh_margin_m - exit_margin_m) / T).
    """
    t = jnp.maximum(temperature_m, 1e-6)
    enter = jax.nn.sigmoid(entry_slack_m(etoh_margin_m, hysteresis_m) / t)
    stay = einh_detect_prob * jax.nn.sigmoid((einh_margin_m - exit_margin_m) / t)
    return (1.0 - p_einh) * enter + p_einh * stay


# ------------------------------------------------------------------ the switch stage


@register_dataclass
@dataclass(frozen=True)
class MasterState:
    """The Master's memory between ticks."""

    mode: jax.Array  # int32: ETOH or EINH
    p_einh: jax.Array  # probability of EinH (relaxed Master); = mode in the hard loop
    s_m: jax.Array  # (3,) world: the target estimate in use
    s_ok: jax.Array  # bool: an estimate has been obtained

    @classmethod
    def init(cls, s0_m) -> MasterState:
        return cls(mode=jnp.asarray(ETOH, jnp.int32), p_einh=jnp.asarray(0.0), s_m=s0_m, s_ok=jnp.array(False))


def master_step(
    st: MasterState,
    etoh_m,
    etoh_ok,
    etoh_margin_m,
    einh_m,
    einh_ok,
    einh_margin_m,
    hysteresis_m,
    kinect_only,
    temperature_m=None,
    exit_margin_m=0.0,
) -> tuple[MasterState, jax.Array]:
    """The switch stage (Sec. 2.1): the source for this tick and the estimate s it gives.

    temperature_m None: the hard rule (`switch`); a value: the relaxation, EinH with
    probability p_einh (`switch_soft`) and s the blend of the two estimates. Without an
    EtoH estimate the last s is kept. etoh_margin_m (2,): [inside, range] as in `switch`.
    Returns (state, have: a valid estimate this tick).
    """
    etoh_margin_m = jnp.where(etoh_ok, etoh_margin_m, -1.0)
    s_etoh = jnp.where(etoh_ok, etoh_m, st.s_m)  # the last estimate when EtoH has none
    if temperature_m is None:
        mode = switch(st.mode, etoh_margin_m, einh_ok, einh_margin_m, hysteresis_m, kinect_only, exit_margin_m)
        p_einh = mode.astype(jnp.float32)
        use_einh = (mode == EINH) & einh_ok
        s_new = jnp.where(use_einh, einh_m, s_etoh)
    else:
        p_einh = switch_soft(
            st.p_einh,
            etoh_margin_m,
            einh_ok.astype(jnp.float32),
            einh_margin_m,
            hysteresis_m,
            temperature_m,
            exit_margin_m,
        )
        p_einh = jnp.where(kinect_only, 0.0, p_einh)
        mode = jnp.where(p_einh > 0.5, EINH, ETOH).astype(jnp.int32)
        use_einh = (mode == EINH) & einh_ok
        w_einh = jnp.where(einh_ok, p_einh, 0.0)
        s_new = w_einh * einh_m + (1.0 - w_einh) * s_etoh
    have = use_einh | etoh_ok
    return MasterState(mode=mode, p_einh=p_einh, s_m=s_new, s_ok=st.s_ok | have), have
