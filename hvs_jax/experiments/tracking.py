"""Sec. 3.1, tracking accuracy: EtoH on a ball carried by the tooltip, EinH on a static bulls-eye.

EtoH: the red ball is fixed to the tooltip and the arm moves it along a predefined path
at ~10 cm/s; the reference is the tooltip pose from the joint angles; the paper's median
error is 38 mm. EinH: the bulls-eye sits at known placements and the arm puts the stereo
in front of it, inside its 45 deg view and 20-40 cm depth range; median 18 mm. Each
rollout draws its own registration and hand-eye errors; errors are compared at capture
time (the paper's reference is the synchronised joint readout).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from hvs_jax import kinematics, workcell
from hvs_jax.planner import ik
from hvs_jax.sensing import fusion, kinect, sense, stereo
from hvs_jax.workcell import PARK_Z_M, Workcell

PAPER_ETOH_MEDIAN_MM = 38.0  # paper Sec. 3.1
PAPER_EINH_MEDIAN_MM = 18.0  # paper Sec. 3.1
BALL_SPEED_M_S = 0.10  # paper Sec. 3.1: ~10 cm/s
TOWARD_OPERATOR = np.array(workcell.TOWARD_OPERATOR, np.float32)
# The EtoH path: a rectangle in the x-z plane at y = 0.1 m, tool pointing at +y (assumed).
PATH_CORNERS_M = np.array([[-0.4, 0.1, 0.5], [0.4, 0.1, 0.5], [0.4, 0.1, 0.9], [-0.4, 0.1, 0.9]], np.float32)
# Bulls-eye placements (assumed; the paper gives "known reference positions"), facing -y.
BULLSEYE_PLACEMENTS_M = np.array([[-0.3, 0.25, 0.7], [0.0, 0.25, 0.8], [0.3, 0.25, 0.6]], np.float32)
# Stereo poses in front of each: (gap tip->disc along y, lateral x, lateral z) [m] (assumed).
EINH_STANDOFFS_M = np.array([[0.06, 0.0, 0.0], [0.10, 0.02, 0.0], [0.04, -0.02, 0.01], [0.08, 0.0, -0.02]], np.float32)
EINH_DETECTIONS_PER_POSE = 10


@dataclass(frozen=True)
class TrackingSetup:
    """Host-side: the joint path and poses, solved once by IK."""

    etoh_q: np.ndarray  # (T, 6) arm path, sampled at the Kinect rate
    etoh_dt_s: float
    einh_q: np.ndarray  # (P, 6) stereo poses
    einh_target_m: np.ndarray  # (P, 3) bulls-eye position of each pose


def rectangle_path(corners_m: np.ndarray, spacing_m: float) -> np.ndarray:
    """Points every spacing_m along the closed polygon through corners_m."""
    pts = []
    for a, b in zip(corners_m, np.roll(corners_m, -1, axis=0)):
        n = max(1, int(round(np.linalg.norm(b - a) / spacing_m)))
        pts.append(a + (b - a) * (np.arange(n)[:, None] / n))
    return np.concatenate(pts).astype(np.float32)


IK_ITERATIONS = 100


def _ik_path(wc: Workcell, q0, tips_m):
    """Solve IK along a path, each point warm-started from the previous solution."""
    a = jnp.asarray(TOWARD_OPERATOR)

    def body(q, y):
        r = ik.solve_one(wc, q, y, a, tool="touch", iterations=IK_ITERATIONS)
        return r.q, (r.q, r.pos_err_m)

    _, (qs, errs) = jax.lax.scan(body, jnp.asarray(q0), jnp.asarray(tips_m))
    return np.asarray(qs), np.asarray(errs)


def setup(wc: Workcell, rate_hz: float | None = None) -> TrackingSetup:
    """IK for the EtoH path and the EinH stereo poses; raises if a point is not reachable."""
    rate = rate_hz or wc.config.kinect.rate_hz
    ball_r = float(wc.mj_model.geom("ball").size[0])
    tips = rectangle_path(PATH_CORNERS_M, BALL_SPEED_M_S / rate) - ball_r * TOWARD_OPERATOR
    etoh_q, errs = _ik_path(wc, wc.home_q, tips)
    if errs.max() > 1e-3:
        raise RuntimeError(f"EtoH path not reachable (IK error {errs.max():.4f} m)")
    targets = np.repeat(BULLSEYE_PLACEMENTS_M, len(EINH_STANDOFFS_M), axis=0)
    offsets = np.tile(
        EINH_STANDOFFS_M[:, [1, 0, 2]] * np.array([1, -1, 1], np.float32), (len(BULLSEYE_PLACEMENTS_M), 1)
    )
    einh_q, errs = _ik_path(wc, wc.home_q, targets + offsets)
    if errs.max() > 1e-3:
        raise RuntimeError(f"EinH stereo poses not reachable (IK error {errs.max():.4f} m)")
    return TrackingSetup(etoh_q=etoh_q, etoh_dt_s=1.0 / rate, einh_q=einh_q, einh_target_m=targets)


def _parked_mocap(wc: Workcell):
    mocap = jnp.asarray(wc.mocap_pos0)
    return mocap.at[:, 2].set(PARK_Z_M)  # nobody in the cell: every target and the operator away


def etoh_errors_m(wc, ts: TrackingSetup, kp: kinect.KinectParams, key, n_rollouts: int, method: str = "closest2"):
    """(n_rollouts, T) EtoH fused error [m] on the tooltip ball (NaN-free; lost -> detected False)."""
    s = sense.sensing_setup(wc, "ball")
    mocap0 = _parked_mocap(wc)
    ball_r = float(wc.mj_model.geom("ball").size[0])
    qs = jnp.asarray(ts.etoh_q)

    def one_tick(q, reg, k):
        tip, rot = kinematics.tip_pose(wc, q, "touch")
        ball = tip + ball_r * rot[:, 2]
        d = sense.scene_kinematics(wc, q, mocap0.at[s.target.mocap].set(ball))
        dets = sense.sense_kinects(s, kp, reg, d, k)
        est, ok = fusion.fuse(dets, method)
        return jnp.linalg.norm(est - ball), ok

    def one_rollout(k):
        k_reg, k_ticks = jax.random.split(k)
        reg = kinect.registration(kp, *kinect.registration_noise(k_reg))
        keys = jax.random.split(k_ticks, qs.shape[0])
        return jax.vmap(lambda q, kk: one_tick(q, reg, kk))(qs, keys)

    return jax.vmap(one_rollout)(jax.random.split(key, n_rollouts))


def einh_errors_m(wc, ts: TrackingSetup, sp: stereo.StereoParams, key, n_rollouts: int):
    """(n_rollouts, P * EINH_DETECTIONS_PER_POSE) EinH error [m] on the static bulls-eye."""
    s = sense.sensing_setup(wc, "bullseye")
    mocap0 = _parked_mocap(wc)
    site_off = jnp.asarray(wc.mj_model.site("bullseye_centre").pos)

    def one_pose(q, centre, he, k):
        d = sense.scene_kinematics(wc, q, mocap0.at[s.target.mocap].set(centre))
        keys = jax.random.split(k, EINH_DETECTIONS_PER_POSE)
        det = jax.vmap(lambda kk: sense.sense_stereo(s, sp, he, d, kk))(keys)
        return jnp.linalg.norm(det.position_m - (centre + site_off), axis=-1), det.detected

    def one_rollout(k):
        k_he, k_poses = jax.random.split(k)
        he = stereo.hand_eye(sp, *stereo.hand_eye_noise(k_he))
        keys = jax.random.split(k_poses, ts.einh_q.shape[0])
        err, ok = jax.vmap(lambda q, c, kk: one_pose(q, c, he, kk))(
            jnp.asarray(ts.einh_q), jnp.asarray(ts.einh_target_m), keys
        )
        return err.reshape(-1), ok.reshape(-1)

    return jax.vmap(one_rollout)(jax.random.split(key, n_rollouts))


def median_of_detected(err, ok):
    """Median of err over the entries where ok (differentiable; 0 when none is detected)."""
    e = jnp.sort(jnp.where(ok, err, jnp.inf).reshape(-1))
    n = jnp.sum(ok)
    lo = jnp.maximum((n - 1) // 2, 0)
    hi = jnp.maximum(n // 2, 0)
    med = 0.5 * (e[lo] + e[hi])
    return jnp.where(n > 0, med, 0.0)


def run(wc: Workcell, key, n_rollouts: int = 32) -> dict:
    """The Sec. 3.1 experiment: error samples and medians of both sensors (host-side numpy)."""
    ts = setup(wc)
    kp = kinect.KinectParams.from_config(wc.config)
    sp = stereo.StereoParams.from_config(wc.config)
    k_etoh, k_einh = jax.random.split(key)
    e_etoh, ok_etoh = jax.jit(lambda k: etoh_errors_m(wc, ts, kp, k, n_rollouts, wc.config.master.fusion))(k_etoh)
    e_einh, ok_einh = jax.jit(lambda k: einh_errors_m(wc, ts, sp, k, n_rollouts))(k_einh)
    out = {
        name: np.asarray(x)
        for name, x in dict(etoh_err_m=e_etoh, etoh_ok=ok_etoh, einh_err_m=e_einh, einh_ok=ok_einh).items()
    }
    out["etoh_median_mm"] = float(np.median(out["etoh_err_m"][out["etoh_ok"]]) * 1e3) if out["etoh_ok"].any() else None
    out["einh_median_mm"] = float(np.median(out["einh_err_m"][out["einh_ok"]]) * 1e3) if out["einh_ok"].any() else None
    return out
