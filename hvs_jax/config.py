"""Configs: TOML files loaded into frozen dataclasses, checked key by key.

Each term is declared once, here, with its default, unit, source, allowed range and role;
the TOML files in `configs/` carry the same comments for the reader. Loading rejects
unknown keys, wrong types and out-of-range values with one `ConfigError` naming the key.

The role says how the loop uses the key (docs/interface.md):

  STATIC   shapes the compiled program: the model, rates, schedules, the experiment; a
           sweep over it compiles once per value (`static_keys`).
  TRACED   a jax array in `loop.LoopParams.values` (float32; an enum its choice's index),
           stored there once; a sweep vmaps over it (`traced_keys`).
  TUNABLE  traced, and its derivation also accepts a traced value, so `hvs tune` can take
           its gradient within [lo, hi] (`tunable_keys`).

Config values are host-side (Python floats, ints, tuples, strings): they build the
workcell and the static shapes.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

PI = math.pi


class ConfigError(ValueError):
    """A config that cannot be used; the message names the key and says why."""


STATIC, TRACED, TUNABLE = "static", "traced", "tunable"
ROLES = (STATIC, TRACED, TUNABLE)


def param(default, unit: str, source: str, lo=None, hi=None, choices=None, length=None, *, role: str):
    """A config term with its unit, source, bounds and role (module docstring), kept in the field's metadata."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    meta = dict(unit=unit, source=source, lo=lo, hi=hi, choices=choices, length=length, role=role)
    return field(default=default, metadata=meta)


def _vec(*xs) -> tuple[float, ...]:
    return tuple(float(x) for x in xs)


@dataclass(frozen=True)
class WorkcellConfig:
    """Geometry of the cell (paper Sec. 2, Fig. 1 and 4)."""

    mount_height_m: float = param(
        1.6, "m", "assumed (paper gives none; docs/design.md) (docs/fidelity.md F-ns-mount)", 1.0, 2.5, role=STATIC
    )
    kinect_positions_m: tuple = param(
        ((1.2, 1.2, 1.8), (-1.2, 1.2, 1.8), (-1.2, -1.2, 1.8), (1.2, -1.2, 1.8)),
        "m",
        "assumed: the four top corners of the cell frame (paper Fig. 1, 4) (docs/fidelity.md F-2-kinect-poses)",
        -3.0,
        3.0,
        length=(4, 3),
        role=STATIC,
    )
    kinect_look_at_m: tuple = param(
        _vec(0.0, 0.0, 0.5),
        "m",
        "assumed: the centre of the workspace box (docs/fidelity.md F-2-kinect-poses)",
        -3.0,
        3.0,
        length=3,
        role=STATIC,
    )
    tool: str = param(
        "touch",
        "-",
        "paper Sec. 3: touch tip (3.2, 3.3), straw (3.4), gripper (3.5) (docs/fidelity.md F-3.2-tip)",
        choices=("touch", "straw", "gripper"),
        role=STATIC,
    )


@dataclass(frozen=True)
class ArmConfig:
    """The UR10 and its joint servos (UR10 datasheet, URScript manual)."""

    kp_nm_per_rad: tuple = param(
        _vec(4000, 4000, 2000, 500, 500, 300),
        "N m/rad",
        "assumed: stiff position servo (docs/fidelity.md F-ns-servo-gains)",
        1.0,
        1e5,
        length=6,
        role=STATIC,
    )
    kv_nms_per_rad: tuple = param(
        _vec(250, 250, 120, 25, 25, 12),
        "N m s/rad",
        "assumed: about critical damping (docs/fidelity.md F-ns-servo-gains)",
        0.0,
        1e4,
        length=6,
        role=STATIC,
    )
    joint_min_rad: tuple = param(
        _vec(-2 * PI, -2 * PI, -PI, -2 * PI, -2 * PI, -2 * PI),
        "rad",
        "UR10 datasheet +-360 deg; elbow +-180 deg as the ROS URDF (docs/fidelity.md F-2-ur10)",
        -2 * PI,
        2 * PI,
        length=6,
        role=STATIC,
    )
    joint_max_rad: tuple = param(
        _vec(2 * PI, 2 * PI, PI, 2 * PI, 2 * PI, 2 * PI),
        "rad",
        "as joint_min_rad (docs/fidelity.md F-2-ur10)",
        -2 * PI,
        2 * PI,
        length=6,
        role=STATIC,
    )
    max_velocity_rad_s: tuple = param(
        _vec(*(math.radians(v) for v in (120, 120, 180, 180, 180, 180))),
        "rad/s",
        "UR10 datasheet: 120 deg/s shoulders, 180 deg/s elbow and wrists (docs/fidelity.md F-2.3-limits)",
        0.01,
        10.0,
        length=6,
        role=TRACED,
    )
    max_acceleration_rad_s2: tuple = param(
        _vec(2.16, 2.16, 3.15, 3.2, 3.2, 3.2),
        "rad/s^2",
        "MoveIt's UR10 limits, which timed the paper's MoveIt plans (Sec. 2.3): ros-industrial/universal_robot "
        "kinetic-devel ur10_moveit_config/config/joint_limits.yaml (commit f54b360, 2015-08, unchanged to 2019) "
        "(docs/fidelity.md F-2.3-limits)",
        0.01,
        50.0,
        length=6,
        role=TRACED,
    )
    home_q_rad: tuple = param(
        _vec(2.002, -2.915, 1.7771, -2.0037, -2.002, 3.1416),
        "rad",
        "assumed: touch tip at (0, 0, 0.7) m pointing at the operator (+y), stereo above the tool, by IK "
        "(docs/fidelity.md F-ns-home)",
        -2 * PI,
        2 * PI,
        length=6,
        role=STATIC,
    )


@dataclass(frozen=True)
class SimConfig:
    """Physics and control timing."""

    timestep_s: float = param(
        0.004,
        "s",
        "docs/physics_step.md: the coarsest step whose tip path stays within 1 mm of the 0.5 ms reference "
        "(250 Hz physics; docs/fidelity.md F-ns-physics)",
        1e-4,
        0.02,
        role=STATIC,
    )
    integrator: str = param(
        "implicitfast",
        "-",
        "MuJoCo: implicit in the actuators' kv damping (MJX has no full implicit) (docs/fidelity.md F-ns-physics)",
        choices=("euler", "implicitfast", "rk4"),
        role=STATIC,
    )
    physics: str = param(
        "arm",
        "-",
        "docs/physics_step.md: 'arm' steps the arm's own model (the workcell less every body, geom, camera "
        "and light that is not the arm's) through the MJX stages an unconstrained arm uses "
        "(physics.arm_step; implicitfast only, else mjx.step); 'workcell' is mjx.step on the whole "
        "workcell (before issue 14, and for constraints or forces the arm model has not)",
        choices=("arm", "workcell"),
        role=STATIC,
    )
    control_dt_s: float = param(
        0.008, "s", "UR CB3 servo rate, 125 Hz (docs/fidelity.md F-ns-servo-rate)", 1e-3, 0.1, role=STATIC
    )
    tick_s: float = param(
        0.1,
        "s",
        "the loop's tick: one EinH frame (paper Sec. 3: ~10 Hz); sensors, Master and planner act per tick "
        "(docs/fidelity.md F-ns-tick)",
        0.01,
        1.0,
        role=STATIC,
    )
    kinect_rays: int = param(
        0,
        "-",
        "assumed: rays per Kinect per frame over the target's bounding disc, centrally symmetric "
        "pairs; 0: the target's own count, the fewest that keep its noise-free centroid scatter near "
        "2 mm (hvs_jax/sensing/targets.py KINECT_RAYS: ball 16, disc 64, mouth 32, glove 384; "
        "docs/fidelity.md F-2.2-point-cloud)",
        0,
        4096,
        role=STATIC,
    )
    stereo_rays: int = param(
        16,
        "-",
        "assumed: rays of the EinH stereo per frame over the target's bounding disc, centrally "
        "symmetric pairs; 16 keep every target's noise-free centroid scatter under 0.3 mm "
        "(docs/fidelity.md F-2.2-point-cloud)",
        4,
        4096,
        role=STATIC,
    )


@dataclass(frozen=True)
class WorkspaceConfig:
    """Bounds on the planned end-effector goal (paper Sec. 2.3)."""

    box_min_m: tuple = param(
        _vec(-0.9, -0.9, 0.2), "m", "paper Sec. 2.3 (docs/fidelity.md F-2.3-box)", -3.0, 3.0, length=3, role=TRACED
    )
    box_max_m: tuple = param(
        _vec(0.9, 0.9, 1.2), "m", "paper Sec. 2.3 (docs/fidelity.md F-2.3-box)", -3.0, 3.0, length=3, role=TRACED
    )
    yaw_limit_rad: float = param(
        PI / 4, "rad", "paper Sec. 2.3: |gamma*| <= pi/4 (docs/fidelity.md F-2.3-yaw-limit)", 0.0, PI, role=TRACED
    )


@dataclass(frozen=True)
class KinectConfig:
    """Kinect v2 depth sensing (EtoH), paper Sec. 2.2 and 3; Kinect v2 datasheet."""

    fov_h_deg: float = param(
        70.6, "deg", "Kinect v2 datasheet (depth camera) (docs/fidelity.md F-2-kinect-sensor)", 10.0, 120.0, role=TRACED
    )
    fov_v_deg: float = param(
        60.0, "deg", "Kinect v2 datasheet (depth camera) (docs/fidelity.md F-2-kinect-sensor)", 10.0, 120.0, role=TRACED
    )
    width_px: float = param(
        512.0, "px", "Kinect v2 datasheet (docs/fidelity.md F-2-kinect-sensor)", 16.0, 4096.0, role=TRACED
    )
    height_px: float = param(
        424.0, "px", "Kinect v2 datasheet (docs/fidelity.md F-2-kinect-sensor)", 16.0, 4096.0, role=TRACED
    )
    range_min_m: float = param(
        0.5, "m", "Kinect v2 datasheet (docs/fidelity.md F-2-kinect-sensor)", 0.0, 10.0, role=TRACED
    )
    range_max_m: float = param(
        4.5, "m", "Kinect v2 datasheet (docs/fidelity.md F-2-kinect-sensor)", 0.1, 10.0, role=TRACED
    )
    rate_hz: float = param(
        5.0, "Hz", "paper Sec. 3: EtoH detections at ~5 Hz (docs/fidelity.md F-3-etoh-rate)", 0.1, 100.0, role=STATIC
    )
    latency_s: float = param(
        0.3,
        "s",
        "assumed: capture to the Master; physical range 0.1-0.3 s for a ~5 Hz four-Kinect ROS + Matlab pipeline "
        "(paper Sec. 3); 0.3 s, the family's default member (one 5 Hz frame of processing plus buffering, the ROS "
        "hop and the Master's cycle); `hvs calibrate` fits the family over the range (docs/fidelity.md F-3-latency)",
        0.0,
        2.0,
        role=STATIC,
    )
    min_pixels: float = param(
        40.0,
        "px",
        "assumed: segmentation threshold (morphological clean-up) (docs/fidelity.md F-2.2-segmentation)",
        0.0,
        1e5,
        role=TRACED,
    )
    # Axial ToF noise sigma_z(z) = a0 + a1 z + a2 z^2 [mm], z in m: Fankhauser et al.,
    # "Kinect v2 for Mobile Robot Navigation: Evaluation and Modeling", ICAR 2015 (Fig. 7 fit).
    depth_noise_mm: tuple = param(
        _vec(1.5, -0.5, 0.3),
        "mm, mm/m, mm/m^2",
        "Fankhauser et al. 2015 (docs/fidelity.md F-3.3-kinect-errors)",
        -10.0,
        10.0,
        length=3,
        role=TRACED,
    )
    edge_smear_m: float = param(
        0.05,
        "m",
        "assumed: depth gap behind the silhouette that mixed (flying) pixels interpolate along their ray, as left "
        "by the driver's flying-pixel filter (over-smoothing, paper Sec. 3.3); open, range 0-0.5 m "
        "(docs/fidelity.md F-3.3-over-smoothing)",
        0.0,
        0.5,
        role=TRACED,
    )
    temporal_noise_m: float = param(
        0.00104,
        "m",
        "temporal noise (Sec. 3.3) fitted to Sec. 3.1's 38 mm at the default member's 0.3 s latency by `hvs calibrate "
        "--seed 2018 --rollouts 128` (configs/kinect_family.json; docs/fidelity.md F-3.1-etoh-median)",
        0.0,
        0.2,
        role=TRACED,
    )
    registration_trans_m: float = param(
        0.01397,
        "m",
        "a camera's total sigma; fitted with registration_rot_deg to Sec. 2.1's ~3 cm mean residual between cameras "
        "and Sec. 4's 5 cm at the far corners by `hvs calibrate --seed 2018 --rollouts 128` at "
        "registration_common_fraction 0.2 (docs/fidelity.md F-2.1-registration-residual)",
        0.0,
        0.2,
        role=TRACED,
    )
    registration_rot_deg: float = param(
        0.2468,
        "deg",
        "fitted with registration_trans_m (docs/fidelity.md F-2.1-registration-residual, F-4-corner-alignment)",
        0.0,
        10.0,
        role=TRACED,
    )
    registration_common_fraction: float = param(
        0.2,
        "1",
        "assumed: share of each camera's registration error variance from the common april-grid / reference-Kinect "
        "step (paper Sec. 2.1), which the between-camera residual does not see; open, range 0-0.5 "
        "(docs/fidelity.md F-2.1-april-grid)",
        0.0,
        0.9,
        role=TRACED,
    )
    calibration_centre_m: tuple = param(
        _vec(0.0, 0.0, 0.5),
        "m",
        "assumed: registration is best at the cell centre (docs/fidelity.md F-2.1-april-grid)",
        -3.0,
        3.0,
        length=3,
        role=TRACED,
    )


@dataclass(frozen=True)
class StereoConfig:
    """EinH stereo sensor on the bracket (paper Sec. 2; Honegger et al. 2017)."""

    fov_h_deg: float = param(
        45.0, "deg", "paper Sec. 2: 45 deg wide frustum (docs/fidelity.md F-2-stereo-frustum)", 5.0, 120.0, role=TRACED
    )
    width_px: float = param(720.0, "px", "paper Sec. 2 (docs/fidelity.md F-2-stereo-sensor)", 16.0, 4096.0, role=TRACED)
    height_px: float = param(
        480.0, "px", "paper Sec. 2 (docs/fidelity.md F-2-stereo-sensor)", 16.0, 4096.0, role=TRACED
    )
    range_min_m: float = param(
        0.20, "m", "paper Sec. 2: frustum from 20 cm (docs/fidelity.md F-2-stereo-frustum)", 0.0, 2.0, role=TRACED
    )
    range_max_m: float = param(
        0.40, "m", "paper Sec. 2: frustum to 40 cm (docs/fidelity.md F-2-stereo-frustum)", 0.05, 5.0, role=TRACED
    )
    depth_planes: float = param(
        30.0,
        "-",
        "paper Sec. 2: 30 depth planes (~0.7 cm steps) (docs/fidelity.md F-2-stereo-quantisation)",
        2.0,
        1000.0,
        role=TRACED,
    )
    rate_hz: float = param(
        10.0, "Hz", "paper Sec. 3: EinH detections at ~10 Hz (docs/fidelity.md F-3-einh-rate)", 0.1, 100.0, role=STATIC
    )
    latency_s: float = param(0.1, "s", "assumed (docs/fidelity.md F-3-latency)", 0.0, 2.0, role=STATIC)
    min_pixels: float = param(
        40.0, "px", "assumed: segmentation threshold (docs/fidelity.md F-2.2-segmentation)", 0.0, 1e6, role=TRACED
    )
    point_noise_m: float = param(
        0.002,
        "m",
        "assumed: per-point stereo matching noise, along depth before the planes (docs/fidelity.md "
        "F-2.2-einh-centroid)",
        0.0,
        0.1,
        role=TRACED,
    )
    depth_noise_m: float = param(
        0.0016,
        "m",
        "assumed: per-frame disparity noise of the segmented region, a prior from stereo matching noise "
        "(0.2 px at ~7.8 mm per px at 0.30 m), not fitted; the open direction of Sec. 3.1's 18 mm, up to "
        "~0.02 m (all of it per frame, pose_error_m = 0) (docs/fidelity.md F-2.2-einh-frame-noise)",
        0.0,
        0.2,
        role=TRACED,
    )
    hand_eye_trans_m: float = param(
        0.0051,
        "m",
        "fitted to Sec. 2.1's ~1 cm static EinH error by `hvs calibrate` (docs/fidelity.md F-2.1-einh-static)",
        0.0,
        0.1,
        role=TRACED,
    )
    hand_eye_rot_deg: float = param(
        0.851,
        "deg",
        "assumed ratio to hand_eye_trans_m, scaled with it (docs/fidelity.md F-2.1-einh-static)",
        0.0,
        10.0,
        role=TRACED,
    )
    pose_error_m: float = param(
        0.00974,
        "m",
        "per-pose static error per axis (arm positioning, the sensor's systematic error where the target "
        "sits in the frustum), fitted to Sec. 3.1's 18 mm by `hvs calibrate` given depth_noise_m "
        "(docs/fidelity.md F-3.1-einh-median)",
        0.0,
        0.1,
        role=TRACED,
    )
    pose_error_length_m: float = param(
        0.03,
        "m",
        "assumed: length scale of the per-pose error over the pose (target in the camera frame, camera "
        "in the world); poses this far apart read errors correlated by exp(-1/2) (docs/fidelity.md "
        "F-3.1-einh-pose-error)",
        0.005,
        1.0,
        role=TRACED,
    )
    glossy_probability: float = param(
        0.1,
        "-",
        "assumed: paper Sec. 3.2 failures from glossy-ball depth (docs/fidelity.md F-3.2-glossy)",
        0.0,
        1.0,
        role=TRACED,
    )
    glossy_depth_bias_m: float = param(
        0.015,
        "m",
        "assumed: depth read short on a glossy surface (docs/fidelity.md F-3.2-glossy)",
        0.0,
        0.2,
        role=TRACED,
    )


@dataclass(frozen=True)
class MasterConfig:
    """The Master's EtoH/EinH switching (paper Sec. 2.1)."""

    mode: str = param(
        "hybrid",
        "-",
        "paper Sec. 3: Hybrid or Kinect-only (docs/fidelity.md F-3.2-modes)",
        choices=("hybrid", "kinect_only"),
        role=TRACED,
    )
    hysteresis_m: float = param(
        0.05, "m", "paper Sec. 2.1: 5 cm EtoH -> EinH (docs/fidelity.md F-2.1-hysteresis)", 0.0, 0.5, role=TUNABLE
    )
    hysteresis_on: str = param(
        "depth",
        "-",
        "paper Sec. 2.1 + abstract: the 5 cm EtoH -> EinH threshold is a distance ('depending on the distance "
        "between the robot and target', 'once the robot is close enough'): depth = 5 cm inside the far 40 cm bound, "
        "in the 45 deg view laterally (our reading); frustum = 5 cm inside all six planes (docs/fidelity.md "
        "F-2.1-hysteresis)",
        choices=("depth", "frustum"),
        role=STATIC,
    )
    exit_margin_m: float = param(
        0.0,
        "m",
        "paper Sec. 2.1: EinH -> EtoH once the target is less than this inside the frustum (0: on leaving) "
        "(docs/fidelity.md F-2.1-no-hysteresis-back)",
        -0.1,
        0.2,
        role=TRACED,
    )
    fusion: str = param(
        "closest2",
        "-",
        "paper Sec. 2.2: the two closest Kinects that see it, all four if that fails (docs/fidelity.md "
        "F-2.2-closest2); kalman_all: every sensor into one Kalman filter, the paper's rejected alternative "
        "(docs/fidelity.md F-2.1-no-kalman)",
        choices=("closest2", "all", "inverse_variance", "kalman_all"),
        role=STATIC,
    )
    prediction: str = param(
        "off",
        "-",
        "beyond the paper (Eq. 1 plans on the last estimate): 'constant_velocity', a Kalman filter on the estimate "
        "stream, latency compensated, gives Eq. 1 the target predicted for the segment's end (docs/fidelity.md "
        "F-ns-prediction)",
        choices=("off", "constant_velocity"),
        role=STATIC,
    )
    prediction_q_m2_s3: float = param(
        0.1,
        "m^2/s^3",
        "assumed: master.prediction's white-acceleration spectral density q; a ball carried on ~0.3 m curves at up to "
        "0.3 m/s accelerates by ~0.3 m/s^2, correlated over ~1 s: q ~ 0.3^2 x 1 (docs/fidelity.md F-ns-prediction)",
        0.0,
        100.0,
        role=TRACED,
    )


@dataclass(frozen=True)
class GoalConfig:
    """The goal update, Eq. 1 (paper Sec. 2.3)."""

    alpha: float = param(
        0.8, "-", "paper Sec. 2.3: movement discount alpha (docs/fidelity.md F-2.3-alpha)", 0.01, 1.0, role=TUNABLE
    )
    near_m: float = param(
        0.02,
        "m",
        "paper Sec. 2.3: alpha = 1 when the target is closer than 2 cm (docs/fidelity.md F-2.3-near)",
        0.0,
        0.5,
        role=TUNABLE,
    )
    yaw_hold_m: float = param(
        0.05,
        "m",
        "assumed: below this horizontal offset yaw(s - y) is noise, so a* keeps its yaw (docs/fidelity.md "
        "F-ns-yaw-hold)",
        0.0,
        1.0,
        role=TUNABLE,
    )


@dataclass(frozen=True)
class PlannerConfig:
    """Eq. 2 weights and the execution scheme (paper Sec. 2.3-2.4, Fig. 3)."""

    w1_m: float = param(
        1e-3,
        "m",
        "assumed (paper: empirically set): W1 = 1 / w1_m^2 on the tip position (docs/fidelity.md F-2.3-weights)",
        1e-5,
        1.0,
        role=TUNABLE,
    )
    w2_rad: float = param(
        1e-2,
        "rad",
        "assumed: W2 = 1 / w2_rad^2 on the approach axis (docs/fidelity.md F-2.3-weights)",
        1e-4,
        10.0,
        role=TUNABLE,
    )
    c_rad: float = param(
        1.0,
        "rad",
        "assumed: C = 1 / c_rad^2 on the joint change (docs/fidelity.md F-2.3-weights)",
        1e-3,
        1e3,
        role=TUNABLE,
    )
    planning: str = param(
        "stop_and_go",
        "-",
        "paper Conclusions 3: the real arm stopped before each new plan, a ~1 Hz cycle (planner.cycle_s); "
        "'parallel': Fig. 3 / Sec. 2.4, the next segment starts once execution and planning are complete "
        "(docs/fidelity.md F-2.4-parallel); 'velocity': beyond the paper (Conclusions 3), the stop-and-go cycle "
        "while far and a resolved-rate law for the final approach on EinH (docs/fidelity.md F-4-velocity-control)",
        choices=("parallel", "stop_and_go", "velocity"),
        role=STATIC,
    )
    planning_s: float = param(
        0.03,
        "s",
        "paper Sec. 2.4: 'The planner typically takes about 30ms per segment'; a segment starts no sooner than this "
        "after its plan began (docs/fidelity.md F-2.4-timing)",
        0.0,
        1.0,
        role=TRACED,
    )
    cycle_s: float = param(
        1.0,
        "s",
        "paper Conclusions 3: 'limits the servoing cycle to ~1 Hz in practice'; stop_and_go: a segment starts at "
        "least this after the previous one started (docs/fidelity.md F-4-cycle)",
        0.0,
        10.0,
        role=TRACED,
    )
    velocity_gain_1_s: float = param(
        4.0,
        "1/s",
        "assumed (beyond the paper): planning=velocity, the resolved-rate gain K on the tip and axis error; "
        "monotone below 1 / control_dt_s (docs/fidelity.md F-ns-velocity-gain)",
        0.1,
        500.0,
        role=TUNABLE,
    )
    velocity_damping_m: float = param(
        0.05,
        "m",
        "assumed (beyond the paper): planning=velocity, the damped least-squares lambda of J^T (J J^T + lambda^2 I)^-1 "
        "(docs/fidelity.md F-ns-velocity-damping)",
        1e-4,
        1.0,
        role=TUNABLE,
    )
    velocity_switch_m: float = param(
        0.0,
        "m",
        "assumed (beyond the paper): planning=velocity, the law also takes over on EtoH when the estimate is this "
        "close to the tip; 0 = on EinH only (docs/fidelity.md F-ns-velocity-switch)",
        0.0,
        2.0,
        role=TUNABLE,
    )
    velocity_lead_s: float = param(
        0.0,
        "s",
        "assumed (beyond the paper): planning=velocity with master.prediction on, the law steers to the filter's "
        "target this far ahead of the tick's start (p + v lead); 0 = the target now (docs/fidelity.md "
        "F-ns-velocity-lead)",
        0.0,
        1.0,
        role=TUNABLE,
    )
    velocity_settle_s: float = param(
        1.0,
        "s",
        "assumed (beyond the paper): planning=velocity, converged once the commanded tip has stayed within "
        "goal.near_m of one point this long; 1 s = 4 time constants 1 / K of the default gain (docs/fidelity.md "
        "F-ns-velocity-settle)",
        0.0,
        10.0,
        role=TRACED,
    )
    velocity_converged: str = param(
        "still",
        "-",
        "assumed (beyond the paper): planning=velocity, what the law's convergence (and the gripper's release) "
        "asks: 'still' = the commanded tip within goal.near_m of one point for velocity_settle_s (a target at "
        "rest); 'tracking' = within goal.near_m of the law's aim for that long, the aim moving with the target "
        "(a delivery to a moving palm) (docs/fidelity.md F-ns-velocity-tracking)",
        choices=("still", "tracking"),
        role=STATIC,
    )
    path: str = param(
        "cartesian",
        "-",
        "paper Sec. 2.3: MoveIt's Cartesian path, the tip on a straight line (docs/fidelity.md F-2.3-moveit)",
        choices=("cartesian", "joint"),
        role=STATIC,
    )
    execution: str = param(
        "physics",
        "-",
        "MJX physics, or kinematic (the arm follows the reference exactly) (docs/fidelity.md F-2.4-actual-differs)",
        choices=("physics", "kinematic"),
        role=STATIC,
    )


@dataclass(frozen=True)
class ExperimentConfig:
    """Which experiment `hvs run` runs (paper Sec. 3.2-3.5)."""

    name: str = param(
        "ball",
        "-",
        "paper Sec. 3.2 ball, 3.3 bullseye, 3.4 straw, 3.5 hand; free motion; beyond the paper: moving, the ball "
        "carried without pause; moving_hand, the hand never pausing; drifting_head, the face drifting "
        "(docs/fidelity.md F-3-experiments)",
        choices=("ball", "bullseye", "straw", "hand", "free", "moving", "moving_hand", "drifting_head"),
        role=STATIC,
    )
    target_speed_m_s: float = param(
        0.10,
        "m/s",
        "paper Sec. 3.1: the demonstrator moved the ball at ~10 cm/s; the speed the ball, hand, free and moving "
        "targets are carried at (docs/fidelity.md F-3.1-speed)",
        0.0,
        0.5,
        role=STATIC,
    )
    repeats: int = param(
        1,
        "-",
        "rollouts per protocol case (each with its own noise draws) (docs/fidelity.md F-3.3-protocol)",
        1,
        10_000,
        role=STATIC,
    )
    horizon_s: float = param(
        0.0,
        "s",
        "simulated time per rollout; 0 = the experiment's default (docs/fidelity.md F-3.2-pausing)",
        0.0,
        600.0,
        role=STATIC,
    )
    ball_order: str = param(
        "tour",
        "-",
        "paper Sec. 3.2: the ball 'moved randomly' to 22 waypoints, order not stated (assumed; a sensitivity): tour "
        "= each action starts at the previous waypoint of a nearest-neighbour walk; random = at one of the other 21 "
        "drawn per action (seeded) (docs/fidelity.md F-3.2-moved-randomly)",
        choices=("tour", "random"),
        role=STATIC,
    )
    action_end: str = param(
        "converged",
        "-",
        "paper Sec. 3.2 'pausing at each waypoint until servoing converged to its goal', Sec. 2.3 'until "
        "convergence. When the target is less than 2 cm away, the discount used is alpha = 1.0': converged = an "
        "action ends when the arm rests at the end of Eq. 1's last (alpha = 1) segment after the target arrived; "
        "time to goal and iterations are counted to that end; contact = it ends at the first tick the criterion "
        "holds (a sensitivity). The hand's delivery ends at its release either way (docs/fidelity.md F-3.2-pausing)",
        choices=("converged", "contact"),
        role=STATIC,
    )


@dataclass(frozen=True)
class Config:
    """The whole configuration; `Config()` is the default workcell and experiment."""

    workcell: WorkcellConfig = field(default_factory=WorkcellConfig)
    arm: ArmConfig = field(default_factory=ArmConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    workspace: WorkspaceConfig = field(default_factory=WorkspaceConfig)
    kinect: KinectConfig = field(default_factory=KinectConfig)
    stereo: StereoConfig = field(default_factory=StereoConfig)
    master: MasterConfig = field(default_factory=MasterConfig)
    goal: GoalConfig = field(default_factory=GoalConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)

    def __post_init__(self):
        ws, arm = self.workspace, self.arm
        for i, axis in enumerate("xyz"):
            if ws.box_min_m[i] >= ws.box_max_m[i]:
                raise ConfigError(f"workspace.box_min_m[{i}] must be below workspace.box_max_m[{i}] ({axis})")
        for i in range(6):
            if arm.joint_min_rad[i] >= arm.joint_max_rad[i]:
                raise ConfigError(f"arm.joint_min_rad[{i}] must be below arm.joint_max_rad[{i}]")
            if not arm.joint_min_rad[i] <= arm.home_q_rad[i] <= arm.joint_max_rad[i]:
                raise ConfigError(f"arm.home_q_rad[{i}] is outside the joint limits")
        for name in ("kinect", "stereo"):
            sensor = getattr(self, name)
            if sensor.range_min_m >= sensor.range_max_m:
                raise ConfigError(f"{name}.range_min_m must be below {name}.range_max_m")
        if 0.0 < self.experiment.horizon_s < self.sim.tick_s:
            raise ConfigError(
                f"experiment.horizon_s = {self.experiment.horizon_s} is below one tick (sim.tick_s = "
                f"{self.sim.tick_s}): use 0 for the experiment's default, or at least one tick"
            )
        if self.sim.tick_s < self.sim.control_dt_s:
            raise ConfigError("sim.tick_s must be at least sim.control_dt_s")
        if self.sim.control_dt_s < self.sim.timestep_s:
            raise ConfigError("sim.control_dt_s must be at least sim.timestep_s")
        # The physics runs on the rollout's grid of timestep_s, which must hold the control instants;
        # a tick need not be a whole number of steps (physics.execute_tick cuts the step at its end).
        ratio = self.sim.control_dt_s / self.sim.timestep_s
        if abs(ratio - round(ratio)) > 1e-6:
            raise ConfigError("sim.control_dt_s must be a whole number of sim.timestep_s")
        for name in ("timestep_s", "control_dt_s", "tick_s"):
            us = getattr(self.sim, name) * 1e6
            if abs(us - round(us)) > 1e-6 * max(1.0, us):
                raise ConfigError(f"sim.{name} must be a whole number of microseconds")


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _shown(value) -> str:
    """A value for a one-line message: a huge integer by its digit count, not its digits."""
    if isinstance(value, int) and abs(value) >= 10**15:
        return f"an integer of {len(str(abs(value))) if abs(value) < 10**4000 else 'over 4000'} digits"
    return str(value)


def _as_float(key: str, value) -> float:
    """float(value), or ConfigError naming `key` when it does not fit a float (a huge integer)."""
    try:
        return float(value)
    except OverflowError:
        raise ConfigError(f"config key '{key}' = {_shown(value)} is out of range (too large for a float)") from None


def _check_value(key: str, value, default, meta: Mapping[str, Any]):
    """Return `value` converted to the type of `default`, or raise ConfigError."""
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"config key '{key}' must be a string, got {type(value).__name__}")
        if meta["choices"] and value not in meta["choices"]:
            raise ConfigError(f"config key '{key}' = {value!r} is not one of {', '.join(meta['choices'])}")
        return value
    if isinstance(default, int):  # an integer key takes a TOML integer
        if not isinstance(value, int) or isinstance(value, bool):
            raise ConfigError(f"config key '{key}' must be an integer, got {type(value).__name__}")
        _check_range(key, value, meta)
        return value
    length = meta["length"]
    if isinstance(default, tuple):
        shape = length if isinstance(length, tuple) else (length,)
        return _check_array(key, value, shape, meta)
    if not _is_number(value):
        raise ConfigError(f"config key '{key}' must be a number, got {type(value).__name__}")
    value = _as_float(key, value)
    _check_range(key, value, meta)
    return value


def check_number(key: str, value, lo=None, hi=None, unit: str = "-") -> float:
    """`value` as a float if it is a finite number in [lo, hi] (None: open), else ConfigError naming `key`.

    The one number check for config files, sweep and tune files and `--set`.
    """
    if not _is_number(value):
        raise ConfigError(f"config key '{key}' must be a number, got {type(value).__name__}")
    value = _as_float(key, value)
    _check_range(key, value, dict(lo=lo, hi=hi, unit=unit))
    return value


def _check_range(key, value: float, meta) -> None:
    lo, hi = meta["lo"], meta["hi"]
    finite = isinstance(value, int) or math.isfinite(value)  # an int of any size is finite (no float)
    if not finite or (lo is not None and value < lo) or (hi is not None and value > hi):
        unit = f" {meta['unit']}" if meta["unit"] not in ("-", "") else ""
        raise ConfigError(f"config key '{key}' = {_shown(value)} is out of range [{lo}, {hi}]{unit}")


def _check_array(key, value, shape, meta):
    if len(shape) == 0:
        if not _is_number(value):
            raise ConfigError(f"config key '{key}' must be numbers, got {type(value).__name__}")
        value = _as_float(key, value)
        _check_range(key, value, meta)
        return value
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"config key '{key}' must be a list of {shape[0]}, got {type(value).__name__}")
    if len(value) != shape[0]:
        raise ConfigError(f"config key '{key}' must have {shape[0]} entries, got {len(value)}")
    return tuple(_check_array(key, v, shape[1:], meta) for v in value)


def _build(cls, table: Mapping[str, Any], prefix: str):
    if not isinstance(table, Mapping):
        raise ConfigError(f"config key '{prefix}' must be a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in table.items():
        full = f"{prefix}.{key}" if prefix else key
        if key not in fields:
            raise ConfigError(f"unknown config key '{full}' (known: {', '.join(fields)})")
        f = fields[key]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(default):
            kwargs[key] = _build(type(default), value, full)
        else:
            kwargs[key] = _check_value(full, value, default, f.metadata)
    return cls(**kwargs)


def from_dict(table: Mapping[str, Any]) -> Config:
    """A Config from a nested mapping (as TOML gives), checked key by key."""
    return _build(Config, table, "")


def read_toml(path: str | Path, what: str = "config") -> dict:
    """Parse a TOML file; a missing file or bad TOML is a ConfigError naming it."""
    path = Path(path)
    try:
        if not path.is_file():
            raise ConfigError(not_found(path, what))
        text = path.read_bytes().decode("utf-8")
    except OSError as e:
        raise ConfigError(f"{what} file {path} cannot be read ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{what} file {path} is not UTF-8 text (byte {e.start}: {e.reason})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{what} file {path} is not valid TOML: {' '.join(str(e).split())}") from None
    except ValueError as e:  # e.g. an integer literal of more digits than Python converts
        raise ConfigError(f"{what} file {path} has a value Python cannot read: {' '.join(str(e).split())}") from None
    except RecursionError:
        raise ConfigError(f"{what} file {path} nests arrays or tables too deeply for Python's parser") from None


# The files the package ships (importlib.resources), by kind: folder, suffix, and which names.
SHIPPED = {
    "config": ("configs", ".toml", lambda n: True),
    "family": ("configs", ".json", lambda n: True),
    "sweep": ("sweeps", ".toml", lambda n: not n.startswith("tune_")),
    "tune": ("sweeps", ".toml", lambda n: n.startswith("tune_")),
}


def shipped_names(kind: str) -> list[str]:
    """The names of the `kind` files the package ships ("config", "family", "sweep", "tune")."""
    folder, suffix, keep = SHIPPED[kind]
    root = resources.files("hvs_jax") / folder
    if not root.is_dir():
        return []
    return sorted(p.name[: -len(suffix)] for p in root.iterdir() if p.name.endswith(suffix) and keep(p.name))


def resolve(name: str | Path, kind: str) -> Path:
    """The file `name` names: the path as given if it exists, else the `kind` file of that name
    the package ships (`hvs run ball` is the package's configs/ball.toml, from any folder);
    a name that is neither is returned as given (the reader then says it is not found)."""
    path = Path(name)
    if path.exists() or kind not in SHIPPED or len(path.parts) != 1:
        return path
    folder, suffix, _ = SHIPPED[kind]
    stem = path.name[: -len(suffix)] if path.name.endswith(suffix) else path.name
    if stem in shipped_names(kind):
        return Path(str(resources.files("hvs_jax") / folder / f"{stem}{suffix}"))
    return path


def not_found(path: str | Path, kind: str) -> str:
    """'config file not found: X (shipped: ball, bullseye, ...; or give a path)'."""
    names = shipped_names(kind) if kind in SHIPPED else []
    shipped = f" (shipped: {', '.join(names)}; or give a path)" if names else ""
    return f"{kind} file not found: {path}{shipped}"


def load(path: str | Path | None = None) -> Config:
    """Load a TOML config (a path, or the name of a shipped one: `resolve`); None gives the
    defaults (identical to configs/default.toml)."""
    return Config() if path is None else from_dict(read_toml(resolve(path, "config")))


def load_named(name: str | Path | None, spec_path: str | Path) -> Config:
    """The config a sweep or tune file names (None: the defaults), relative to that file's
    folder unless the path exists as given (from the working directory)."""
    if name is None:
        return Config()
    if not isinstance(name, (str, Path)):
        raise ConfigError(f"the config a spec names must be a path (a string), got {type(name).__name__}")
    path = Path(name)
    if not path.is_absolute() and not path.exists():
        path = Path(spec_path).parent / path
    return load(path)


def replace(cfg: Config, overrides: Mapping[str, Any]) -> Config:
    """`cfg` with dotted keys overridden, e.g. {"workcell.mount_height_m": 1.5}, checked."""
    table = to_dict(cfg)
    for dotted, value in overrides.items():
        node = table
        *parents, leaf = dotted.split(".")
        for p in parents:
            if not isinstance(node.get(p), dict):
                raise ConfigError(f"unknown config key '{dotted}'")
            node = node[p]
        if leaf not in node:
            raise ConfigError(f"unknown config key '{dotted}'")
        if isinstance(node[leaf], dict):  # a whole section would reset its other keys to their defaults
            raise ConfigError(f"'{dotted}' is a section: set its keys one by one, e.g. {dotted}.KEY=VALUE")
        node[leaf] = value
    return from_dict(table)


def _field(cfg_cls, dotted: str):
    *parents, leaf = dotted.split(".")
    cls = cfg_cls
    for name in parents:
        fields = {f.name: f for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else {}
        if name not in fields or fields[name].default_factory is dataclasses.MISSING:
            raise ConfigError(f"unknown config key '{dotted}'")
        cls = type(fields[name].default_factory())
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if leaf not in fields or "unit" not in fields[leaf].metadata:
        raise ConfigError(f"unknown config key '{dotted}'")
    return fields[leaf]


def field_meta(dotted: str) -> dict:
    """Unit, source and bounds of a dotted config key, e.g. 'goal.alpha'."""
    return dict(_field(Config, dotted).metadata)


def get(cfg: Config, dotted: str):
    """The value of a dotted config key in `cfg`."""
    _field(Config, dotted)
    for name in dotted.split("."):
        cfg = getattr(cfg, name)
    return cfg


def to_dict(cfg) -> dict:
    """A nested plain dict (lists for tuples), as written to summary.json."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = to_dict(v) if dataclasses.is_dataclass(v) else _plain(v)
    return out


def _plain(v):
    return [_plain(x) for x in v] if isinstance(v, tuple) else v


def _walk(cls, prefix=""):
    for f in dataclasses.fields(cls):
        dotted = f"{prefix}{f.name}"
        if f.default_factory is not dataclasses.MISSING:
            yield from _walk(type(f.default_factory()), dotted + ".")
        else:
            yield dotted, f


def keys(*roles: str) -> tuple[str, ...]:
    """Every dotted config key (in declaration order), or those of the given roles."""
    return tuple(k for k, f in _walk(Config) if not roles or f.metadata["role"] in roles)


def role(dotted: str) -> str:
    """STATIC, TRACED or TUNABLE: how the loop uses the key (module docstring)."""
    return _field(Config, dotted).metadata["role"]


def static_keys() -> tuple[str, ...]:
    """Keys that shape the compiled program (a sweep groups its rollouts by their values)."""
    return keys(STATIC)


def traced_keys() -> tuple[str, ...]:
    """Keys that become jax arrays of `loop.LoopParams.values` (tunable ones included)."""
    return keys(TRACED, TUNABLE)


def tunable_keys() -> tuple[str, ...]:
    """Traced keys whose derivation takes a traced value: `hvs tune` may optimise them."""
    return keys(TUNABLE)


def key_rows(pattern: str | None = None) -> list[dict]:
    """Every config key matching `pattern` (a prefix or substring such as 'goal.', or a glob such as
    '*_m'; None: all), in declaration order: {key, default, unit, range, role, source}."""
    import fnmatch

    def match(k: str) -> bool:
        if not pattern:
            return True
        return fnmatch.fnmatchcase(k, pattern) if any(c in pattern for c in "*?[") else pattern in k

    rows = []
    for k, f in _walk(Config):
        if not match(k):
            continue
        m = f.metadata
        if m["choices"] is not None:
            rng = " | ".join(str(c) for c in m["choices"])
        elif m["lo"] is not None or m["hi"] is not None:
            lo = "-inf" if m["lo"] is None else _shown(m["lo"])
            rng = f"[{lo}, {'inf' if m['hi'] is None else _shown(m['hi'])}]"
        else:
            rng = ""
        rows.append(
            {
                "key": k,
                "default": _plain(f.default),
                "unit": m["unit"],
                "range": rng,
                "role": m["role"],
                "source": m["source"],
            }
        )
    return rows


def parse_set(item: str) -> tuple[str, Any]:
    """'section.key=value' (as `--set` takes it) -> (dotted key, value); the value is read as a
    TOML value (`0.5`, `[1, 2, 3]`, `"x"`), a bare word as a string (`master.mode=kinect_only`)."""
    if "=" not in item:
        raise ConfigError(f"--set {item}: expected section.key=value")
    key, text = (x.strip() for x in item.split("=", 1))
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        value = text
    except ValueError:  # an integer of more digits than Python converts
        raise ConfigError(f"--set {key}: the value has too many digits") from None
    except RecursionError:
        raise ConfigError(f"--set {key}: the value nests arrays or tables too deeply") from None
    return key, value


def with_sets(cfg: Config, items) -> Config:
    """`cfg` with each 'section.key=value' applied, checked exactly as a config file is."""
    return replace(cfg, dict(parse_set(i) for i in items or ()))
