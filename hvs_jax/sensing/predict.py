"""Target-motion prediction: a constant-velocity Kalman filter on the estimate stream (beyond the paper;
`master.prediction = "constant_velocity"`, and the fusion of `master.fusion = "kalman_all"`).

The paper plans each segment on the last estimate, s_{k-1} (Eq. 1), of a target that keeps moving
("the target location is usually dynamic", Sec. 2.3) and reaches the Master a latency after its
capture. This filter, per axis with one shared covariance (the noise is isotropic):

    state x = [p, v] at the tick's start;  predict:  x <- F x,  P <- F P F^T + Q
    F = [[1, dt], [0, 1]],  Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]      (white acceleration, density q)
    a new estimate z of the target at capture, L = the source's latency earlier:
    H = [1, -L]  (p(t - L) = p(t) - L v),  S = H P H^T + R,  K = P H^T / S,
    x <- x + K (z - H x),  P <- (I - K H) P

q = master.prediction_q_m2_s3 (m^2/s^3); R = sigma^2 of the source: each estimate's own
frame-to-frame error from the sensor models (`Detection.sigma_m`: the Kinects' temporal and depth
noise, fused as `fusion.fuse_with_sigma`; the stereo's disparity noise and depth planes); the fixed
registration and hand-eye errors are biases the filter cannot see. A new estimate is one that
differs from the last taken in from its source (the sense stage holds estimates between
firings). With prediction, a change of source restarts the position (the sources' biases
differ by cm, which the filter would read as motion) and keeps the velocity; kalman_all
averages the sources instead. The first estimate starts the filter at rest with velocity
sigma `V0_M_S`.

`predicted(st, horizon_s)` = p + v horizon: Eq. 1 gets the position predicted for the end of the
segment it plans (position modes), or for now (the velocity law).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jax.tree_util import register_dataclass

PREDICTIONS = ("off", "constant_velocity")  # master.prediction
V0_M_S = 0.3  # assumed: the velocity sigma at the first estimate (the moving experiment's top speed)


@register_dataclass
@dataclass(frozen=True)
class PredictState:
    """The filter's memory: position and velocity (world) at the tick's start, their shared 2 x 2 covariance."""

    p_m: jax.Array  # (3,)
    v_m_s: jax.Array  # (3,)
    cov: jax.Array  # (2, 2): [[var p, cov pv], [cov pv, var v]] per axis (m^2, m^2/s, m^2/s^2)
    last_z_m: jax.Array  # (2, 3): the last estimate taken in from each source (master.ETOH, EINH)
    source: jax.Array  # int32: the source of the last one (master.ETOH / EINH)
    started: jax.Array  # bool: an estimate has been taken in

    def replace(self, **kw) -> PredictState:
        return dataclasses.replace(self, **kw)

    @classmethod
    def init(cls, s0_m) -> PredictState:
        return cls(
            p_m=s0_m,
            v_m_s=jnp.zeros(3),
            cov=jnp.eye(2),
            last_z_m=jnp.stack([s0_m, s0_m]),
            source=jnp.asarray(0, jnp.int32),
            started=jnp.array(False),
        )


def transition(dt_s, q_m2_s3):
    """F (2, 2) and Q (2, 2) of the white-acceleration model over dt_s."""
    F = jnp.array([[1.0, dt_s], [0.0, 1.0]])
    Q = q_m2_s3 * jnp.array([[dt_s**3 / 3.0, dt_s**2 / 2.0], [dt_s**2 / 2.0, dt_s]])
    return F, Q


def update(p_m, v_m_s, cov, z_m, latency_s, sigma_m):
    """The measurement update for an estimate z_m (3,) of the target latency_s ago, noise sigma_m per axis."""
    H = jnp.stack([jnp.ones_like(latency_s), -latency_s])
    S = H @ cov @ H + jnp.square(sigma_m)
    K = cov @ H / S
    innovation = z_m - (p_m - latency_s * v_m_s)
    return p_m + K[0] * innovation, v_m_s + K[1] * innovation, cov - jnp.outer(K, H @ cov)


def step(st: PredictState, zs_m, fresh, sources, latencies_s, sigmas_m, tick_s, q_m2_s3, restart_on_switch=True):
    """One tick: predict over tick_s, then take in each fresh estimate in turn (module docstring).

    zs_m (M, 3), fresh (M,) bool, sources (M,) int32, latencies_s (M,), sigmas_m (M,): the estimates
    reaching the filter this tick (M static). restart_on_switch: a change of source restarts the
    position (prediction); False for master.fusion = kalman_all, which averages the sources.
    """
    F, Q = transition(tick_s, q_m2_s3)
    p, v = st.p_m + tick_s * st.v_m_s, st.v_m_s
    cov = F @ st.cov @ F.T + Q
    started, source, last = st.started, st.source, st.last_z_m
    for m in range(zs_m.shape[0]):
        z, f, src, lat, sig = zs_m[m], fresh[m], sources[m], latencies_s[m], sigmas_m[m]
        restart = f & (~started | ((src != source) if restart_on_switch else False))
        # restart: the position from this estimate (at capture, moved on by the kept velocity)
        v_keep = jnp.where(started, v, 0.0)
        var_v = jnp.where(started, cov[1, 1], V0_M_S**2)
        cov_r = jnp.diag(jnp.stack([jnp.square(sig), var_v]))
        p_u, v_u, cov_u = update(p, v, cov, z, lat, sig)
        p = jnp.where(restart, z + lat * v_keep, jnp.where(f, p_u, p))
        v = jnp.where(restart, v_keep, jnp.where(f, v_u, v))
        cov = jnp.where(restart, cov_r, jnp.where(f, cov_u, cov))
        last = jnp.where(f, last.at[src].set(z), last)
        source = jnp.where(f, src, source).astype(jnp.int32)
        started = started | f
    return PredictState(p_m=p, v_m_s=v, cov=cov, last_z_m=last, source=source, started=started)


def is_new(st: PredictState, z_m, source) -> jax.Array:
    """bool: z_m differs from the last estimate taken in from `source` (the sense stage holds estimates)."""
    return jnp.any(z_m != st.last_z_m[source])


def predicted(st: PredictState, horizon_s) -> jax.Array:
    """p + v horizon_s (3,): the target where the filter expects it horizon_s after the tick's start."""
    return st.p_m + horizon_s * st.v_m_s
