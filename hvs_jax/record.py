"""`hvs record`: one rollout of an experiment, traced per tick, as a rerun recording (.rrd).

The rollout runs jitted with `loop.rollout(..., trace=True)`; the scene's poses per tick are
then recomputed on the host with MuJoCo C (`mj_kinematics`, `mj_camlight`) from the traced
arm joints and mocap poses, and everything is logged on the `sim_time` timeline (seconds,
one row per `sim.tick_s`, the scene at the tick's start). Entities (world frame, metres):

- `world`: z up. `world/static/<geom>`: the world body's geoms (floor, table, Kinect
  housings). `world/bodies/<body>`, a pose per tick (static when it never moves), with its
  geoms under it as `world/bodies/<body>/<geom>`: the arm links, the configured tool, the
  task's target and the operator; parked bodies (below the floor all along) are left out.
- `world/cameras/<camera>`: the four Kinects and the eye-in-hand stereo, a pose and a
  `Pinhole` with the sensor's fields of view and pixels, its frustum drawn to its range.
- `world/target` the true aim point; `world/tip` the tool tip; `world/goal` y* of the
  running segment (Eq. 1); `world/plan` the running segment's tip path (the segment sampled
  evenly in time with `trajectory.sample`, through MuJoCo forward kinematics), logged at
  the start and at each segment boundary.
- `world/estimate/fused` s, the estimate the Master uses; `world/estimate/etoh` (the fused
  Kinects) and `world/estimate/einh` (the stereo) as they reach the Master, after rates and
  latencies; `world/estimate/kinect_<k>` each Kinect's own detection at its 5 Hz samples,
  before latency and fusion. No detection: the entity is empty at that time. The cameras
  are drawn at their true poses; the estimates carry the rollout's calibration errors.
- `plots/distance_m` (the success criterion's distance: to the ball's surface for touching,
  horizontal to the palm for delivery, to the aim point otherwise), `plots/mode`
  (master.ETOH = 0, EINH = 1), `plots/segments` (segments started so far); `events`: the
  Master's switches and the segment boundaries as text; `rollout`: which rollout, its
  mode and its metrics, as a text document.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import jax
import mujoco
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from hvs_jax import loop
from hvs_jax import metrics as metrics_lib
from hvs_jax._files import atomic_path
from hvs_jax.experiments import servo
from hvs_jax.experiments.servo import Experiment
from hvs_jax.planner import trajectory
from hvs_jax.sensing import master
from hvs_jax.vec import quat_to_mat
from hvs_jax.workcell import PARK_Z_M, TARGET_GEOM_GROUP, TOOL_GEOM_GROUP, Workcell

APP_ID = "hvs_jax"
TIMELINE = "sim_time"
PLAN_SAMPLES = 32  # points along a segment's tip path
POINT_RADIUS_M = 0.012
MODE_NAMES = {master.ETOH: "EtoH", master.EINH: "EinH"}
COLORS = {  # RGB of the points and lines
    "target": (40, 200, 80),
    "tip": (255, 255, 255),
    "goal": (255, 150, 0),
    "plan": (255, 150, 0),
    "fused": (255, 230, 0),
    "etoh": (60, 120, 255),
    "einh": (230, 60, 230),
    "kinect": (120, 200, 255),
}


def _set_scene(wc: Workcell, d: mujoco.MjData, qpos, mocap_pos_m=None, mocap_quat=None) -> None:
    """Kinematics and camera poses of MjData d at arm joints qpos (6,) and, if given, mocap poses."""
    d.qpos[list(wc.ids.arm_qpos)] = qpos
    if mocap_pos_m is not None:
        d.mocap_pos[:], d.mocap_quat[:] = mocap_pos_m, mocap_quat
    mujoco.mj_kinematics(wc.mj_model, d)
    mujoco.mj_camlight(wc.mj_model, d)


def scene_poses(wc: Workcell, qpos, mocap_pos_m, mocap_quat) -> dict:
    """Per-tick world poses from MuJoCo C: positions (T, n, 3) and rotations (T, n, 3, 3) of bodies and cameras."""
    d = mujoco.MjData(wc.mj_model)
    rows = []
    for q, mp, mq in zip(qpos, mocap_pos_m, mocap_quat):
        _set_scene(wc, d, q, mp, mq)
        rows.append(
            (d.xpos.copy(), d.xmat.reshape(-1, 3, 3).copy(), d.cam_xpos.copy(), d.cam_xmat.reshape(-1, 3, 3).copy())
        )
    keys = ("body_pos_m", "R_world_body", "cam_pos_m", "R_world_cam")
    return {k: np.stack(v) for k, v in zip(keys, zip(*rows))}


def planned_tip_path_m(wc: Workcell, segment: trajectory.Segment, samples: int = PLAN_SAMPLES) -> np.ndarray:
    """(samples, 3) tool-tip positions along one segment, evenly in time from its start to its end."""
    q, _, _ = trajectory.sample(segment, np.linspace(0.0, float(segment.duration_s), samples))
    d = mujoco.MjData(wc.mj_model)
    tips = []
    for qi in np.asarray(q):
        _set_scene(wc, d, qi)
        tips.append(d.site_xpos[wc.ids.tip_site].copy())
    return np.stack(tips)


def _geom_shape(m: mujoco.MjModel, g: int):
    """Geom g as a rerun shape in its own frame, in its material's colour; None for types not drawn (meshes)."""
    size, G, kind = m.geom_size[g], mujoco.mjtGeom, m.geom_type[g]
    rgba = m.mat_rgba[m.geom_matid[g]] if m.geom_matid[g] >= 0 else m.geom_rgba[g]
    style = {"colors": [np.round(np.asarray(rgba) * 255).astype(np.uint8)], "fill_mode": "solid"}
    if kind == G.mjGEOM_BOX:
        return rr.Boxes3D(half_sizes=[size], **style)
    if kind == G.mjGEOM_PLANE:  # its finite drawing rectangle
        return rr.Boxes3D(half_sizes=[(size[0], size[1], 0.0)], **style)
    if kind == G.mjGEOM_SPHERE:
        return rr.Ellipsoids3D(half_sizes=[(size[0],) * 3], **style)
    if kind == G.mjGEOM_ELLIPSOID:
        return rr.Ellipsoids3D(half_sizes=[size], **style)
    if kind == G.mjGEOM_CAPSULE:  # MuJoCo centres it on z; rerun's starts at the origin
        return rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], translations=[(0.0, 0.0, -size[1])], **style)
    if kind == G.mjGEOM_CYLINDER:
        return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], **style)
    return None


def _drawn_geoms(task: loop.Task) -> list[int]:
    """Geoms as simulated: the cell, the arm, the configured tool (not the others), the task's target, the operator."""
    m, ids = task.wc.mj_model, task.wc.ids
    other_tools = set(TOOL_GEOM_GROUP.values()) - {ids.tool_geom_group}
    return [
        g
        for g in range(m.ngeom)
        if m.geom_group[g] not in other_tools
        and (m.geom_group[g] != TARGET_GEOM_GROUP or m.geom_bodyid[g] == task.sensing.target.body)
    ]


def _times(t_s) -> rr.TimeColumn:
    return rr.TimeColumn(TIMELINE, duration=np.asarray(t_s, np.float64))


def _log_pose(rec: rr.RecordingStream, path: str, t_s, pos_m, R) -> None:
    """A pose (T, 3), (T, 3, 3) per tick, or one static pose when it never changes."""
    if np.ptp(pos_m, axis=0).max() == 0.0 and np.ptp(R, axis=0).max() == 0.0:
        rec.log(path, rr.Transform3D(translation=pos_m[0], mat3x3=R[0]), static=True)
    else:
        rec.send_columns(path, indexes=[_times(t_s)], columns=rr.Transform3D.columns(translation=pos_m, mat3x3=R))


def log_workcell(rec: rr.RecordingStream, task: loop.Task, t_s, poses: dict) -> None:
    """The world body's geoms (static) and each drawn body's pose per tick with its geoms under it."""
    m = task.wc.mj_model
    geoms = _drawn_geoms(task)
    for b in sorted({int(m.geom_bodyid[g]) for g in geoms}):
        if b == 0:
            parent = "world/static"
        else:
            pos_m, R = poses["body_pos_m"][:, b], poses["R_world_body"][:, b]
            if np.all(pos_m[:, 2] <= PARK_Z_M):  # parked out of the cell all along
                continue
            parent = f"world/bodies/{m.body(b).name}"
            _log_pose(rec, parent, t_s, pos_m, R)
        for g in (g for g in geoms if m.geom_bodyid[g] == b):
            shape = _geom_shape(m, g)
            if shape is not None:
                pose = rr.Transform3D(translation=m.geom_pos[g], mat3x3=quat_to_mat(m.geom_quat[g]))
                rec.log(f"{parent}/{m.geom(g).name}", pose, shape, static=True)


def log_cameras(rec: rr.RecordingStream, wc: Workcell, p: loop.LoopParams, t_s, poses: dict) -> None:
    """The four Kinects and the EinH stereo: pose per tick and a pinhole with the sensing's fields of view."""
    cfg = wc.config
    sensors = [(c, cfg.kinect, p.kinect) for c in wc.ids.kinect_cams] + [(wc.ids.einh_cam, cfg.stereo, p.stereo)]
    for cam, c, sp in sensors:
        path = f"world/cameras/{wc.mj_model.cam(cam).name}"
        _log_pose(rec, path, t_s, poses["cam_pos_m"][:, cam], poses["R_world_cam"][:, cam])
        focal_px = (0.5 * c.width_px / float(sp.tan_half_h), 0.5 * c.height_px / float(sp.tan_half_v))
        rec.log(
            path,
            rr.Pinhole(
                focal_length=focal_px,
                width=c.width_px,
                height=c.height_px,
                camera_xyz=rr.ViewCoordinates.RUB,  # MuJoCo cameras look along -z, y up
                image_plane_distance=c.range_max_m,
            ),
            static=True,
        )


def _log_points(rec: rr.RecordingStream, path: str, t_s, pos_m, ok, color) -> None:
    """One point per tick (T, 3) where ok (T,), none where not."""
    ok = np.broadcast_to(ok, len(t_s)).astype(bool)
    k = int(ok.sum())
    cols = rr.Points3D.columns(
        positions=pos_m[ok],
        colors=np.tile(color, (k, 1)).astype(np.uint8),
        radii=np.full(k, POINT_RADIUS_M, np.float32),
    )
    rec.send_columns(path, indexes=[_times(t_s)], columns=cols.partition(ok.astype(np.int32)))


def log_estimates(rec: rr.RecordingStream, task: loop.Task, t_s, tr: loop.Trace) -> None:
    """The true target, the tip, y*, and every estimate (per-Kinect, fused EtoH, EinH, s) per tick."""
    c = COLORS
    _log_points(rec, "world/target", t_s, tr.target_m, True, c["target"])
    _log_points(rec, "world/tip", t_s, tr.tip_m, True, c["tip"])
    _log_points(rec, "world/goal", t_s, tr.y_goal_m, True, c["goal"])
    _log_points(rec, "world/estimate/fused", t_s, tr.s_m, True, c["fused"])
    _log_points(rec, "world/estimate/etoh", t_s, tr.etoh_m, tr.etoh_ok, c["etoh"])
    _log_points(rec, "world/estimate/einh", t_s, tr.einh_m, tr.einh_ok, c["einh"])
    sampled = np.arange(len(t_s)) % task.schedule.kinect_every == 0  # the Kinects' own rate
    for k, cam in enumerate(task.sensing.kinect_cams):
        _log_points(
            rec,
            f"world/estimate/{task.wc.mj_model.cam(cam).name}",
            t_s[sampled],
            tr.kinect_m[sampled, k],
            tr.kinect_ok[sampled, k],
            c["kinect"],
        )


def _segment_at(tr: loop.Trace, i: int) -> trajectory.Segment:
    """The segment running at tick i."""
    return jax.tree.map(lambda x: x[i], tr.segment)


def log_loop(rec: rr.RecordingStream, wc: Workcell, t_s, tr: loop.Trace) -> None:
    """Distance, mode and segment count as plots; switches and boundaries as text; the plan at each boundary."""
    times = [_times(t_s)]
    segments = np.cumsum(tr.boundary)
    rec.send_columns("plots/distance_m", indexes=times, columns=rr.Scalars.columns(scalars=tr.distance_m))
    rec.send_columns("plots/mode", indexes=times, columns=rr.Scalars.columns(scalars=tr.mode))
    rec.send_columns("plots/segments", indexes=times, columns=rr.Scalars.columns(scalars=segments))
    for i, t in enumerate(t_s):
        switched = i > 0 and tr.mode[i] != tr.mode[i - 1]
        if not (i == 0 or switched or tr.boundary[i]):
            continue
        rec.set_time(TIMELINE, duration=float(t))
        if i == 0 or switched:
            rec.log("events", rr.TextLog(f"Master: {MODE_NAMES[int(tr.mode[i])]}", level="INFO"))
        if i == 0 or tr.boundary[i]:
            seg = _segment_at(tr, i)
            if tr.boundary[i]:
                y = ", ".join(f"{v:.3f}" for v in tr.y_goal_m[i])
                rec.log(
                    "events",
                    rr.TextLog(
                        f"segment {segments[i]} starts: y* = ({y}) m, {float(seg.duration_s):.2f} s", level="DEBUG"
                    ),
                )
            rec.log(
                "world/plan", rr.LineStrips3D([planned_tip_path_m(wc, seg)], colors=[COLORS["plan"]], radii=[0.004])
            )


def _rollout_document(exp: Experiment, index: int, mode: str, metrics: dict, seed: int | None) -> str:
    lines = [
        f"# {exp.name}, rollout {index}: {exp.labels[index]}",
        "",
        f"mode **{mode}**" + (f", seed {seed}" if seed is not None else ""),
        "",
        "| metric | value |",
        "|---|---|",
    ]
    lines += [
        f"| {k} | - |" if v is None else f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |"
        for k, v in metrics_lib.reported(metrics).items()
    ]
    return "\n".join(lines)


def blueprint() -> rrb.Blueprint:
    """The workcell in 3D beside the loop's plots, events and the rollout's summary."""
    side = rrb.Vertical(
        rrb.TimeSeriesView(origin="/plots", name="loop"),
        rrb.TextLogView(origin="/events", name="events"),
        rrb.TextDocumentView(origin="/rollout", name="rollout"),
    )
    workcell = rrb.Spatial3DView(origin="/world", name="workcell")
    return rrb.Blueprint(rrb.Horizontal(workcell, side, column_shares=[3, 1]))


def display_available() -> bool:
    """Whether a viewer window can open here (Linux needs an X11 or Wayland display)."""
    return not sys.platform.startswith("linux") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def record(
    exp: Experiment,
    index: int,
    mode: str,
    path: str | Path,
    *,
    seed: int | None = None,
    params: loop.LoopParams | None = None,
    spawn: bool = False,
) -> dict:
    """Run rollout `index` of `exp` in `mode`, write its recording to `path` (and stream it to a
    spawned viewer if `spawn`); returns the rollout's metrics. `seed` is only noted in the recording.
    The file is written beside `path` and renamed onto it once whole."""
    wc = exp.task.wc
    p = params or loop.default_params(wc.config)
    metrics, tr = servo.trace_rollout(exp, index, mode, p)
    t_s = np.arange(exp.task.n_ticks) * wc.config.sim.tick_s
    poses = scene_poses(wc, tr.qpos, tr.mocap_pos_m, tr.mocap_quat)

    with atomic_path(path) as tmp:  # written whole, then renamed: a kill mid-write keeps the previous file
        rec = rr.RecordingStream(APP_ID)
        if spawn:
            rec.spawn(connect=False)
            rec.set_sinks(rr.FileSink(str(tmp)), rr.GrpcSink(), default_blueprint=blueprint())
        else:
            rec.save(tmp, default_blueprint=blueprint())
        try:
            rec.send_recording_name(f"{exp.name} rollout {index} ({exp.labels[index]}), {mode}")
            rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            rec.log(
                "rollout",
                rr.TextDocument(_rollout_document(exp, index, mode, metrics, seed), media_type="text/markdown"),
                static=True,
            )
            log_workcell(rec, exp.task, t_s, poses)
            log_cameras(rec, wc, p, t_s, poses)
            log_estimates(rec, exp.task, t_s, tr)
            log_loop(rec, wc, t_s, tr)
            rec.flush()
        finally:
            rec.disconnect()
    return metrics
