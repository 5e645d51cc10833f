"""All five cameras on one scene state: ray bundles, detections, fusion (paper Sec. 2.2, 3).

`sense` is the loop's sense stage: rates, latencies (delay lines) and fusion.

`SensingSetup` holds what is static for an experiment (the target, the ray pattern, the
geoms the rays can hit); `sense_kinects` and `sense_stereo` read the geom and camera poses
of a `scene.ScenePose` (`scene_kinematics`), or of an `mjx.Data` on which `mjx.kinematics`
and `mjx.camlight` have run: the same fields.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax.tree_util import register_dataclass

from hvs_jax import scene
from hvs_jax.sensing import camera, detection, fusion, kinect, raycast, stereo
from hvs_jax.sensing.detection import Detection
from hvs_jax.sensing.targets import KINECT_RAYS, TargetSpec, target_spec
from hvs_jax.workcell import OPERATOR_GEOM_GROUP, TARGET_GEOM_GROUP, Workcell

EDGE_RING = 0.8  # pattern radius beyond which a sample counts as a silhouette pixel


@dataclass(frozen=True, eq=False)
class SensingSetup:
    """Static sensing description of one experiment; hashed by identity."""

    target: TargetSpec
    scene: raycast.RayScene
    kinect_cams: tuple
    einh_cam: int
    pattern: np.ndarray  # (R, 2) unit-disk ray pattern of each Kinect (sim.kinect_rays, targets.KINECT_RAYS)
    edge_mask: np.ndarray  # (R,) 1.0 on the silhouette ring
    fusion: str
    hysteresis_on: str  # master.hysteresis_on: the boundary the EtoH -> EinH hysteresis is on
    stereo_pattern: np.ndarray  # (R', 2) unit-disk ray pattern of the stereo (sim.stereo_rays)


@functools.lru_cache(maxsize=64)
def sensing_setup(
    wc: Workcell, target: str, rays_per_camera: int | None = None, fusion: str | None = None
) -> SensingSetup:
    """The sensing of `target` in workcell `wc` (its configured tool occludes too); one object per
    set of arguments (cached), so that equal loop Tasks can be built on it.

    Ray counts: `sim.kinect_rays` per Kinect (0: the target's own, targets.KINECT_RAYS) and
    `sim.stereo_rays` for the stereo, or `rays_per_camera` for every camera when given
    (benchmarks/centroid_scatter.py); each bundle a centrally symmetric sunflower."""
    spec = target_spec(wc, target)
    groups = (0, wc.ids.tool_geom_group, TARGET_GEOM_GROUP, OPERATOR_GEOM_GROUP)
    # The Kinect housings sit behind the camera centres: leave them out of the rays.
    housings = [f"kinect_{i}_body" for i in range(4)]
    scene = raycast.ray_scene(wc, groups=groups, exclude_geoms=housings)
    sim = wc.config.sim
    pattern = camera.symmetric_sunflower(rays_per_camera or sim.kinect_rays or KINECT_RAYS[target])
    edge = (np.linalg.norm(pattern, axis=1) > EDGE_RING).astype(np.float32)
    return SensingSetup(
        target=spec,
        scene=scene,
        kinect_cams=wc.ids.kinect_cams,
        einh_cam=wc.ids.einh_cam,
        pattern=pattern,
        edge_mask=edge,
        fusion=fusion or wc.config.master.fusion,
        hysteresis_on=wc.config.master.hysteresis_on,
        stereo_pattern=camera.symmetric_sunflower(rays_per_camera or sim.stereo_rays),
    )


def scene_kinematics(wc: Workcell, qpos, mocap_pos, mocap_quat=None) -> scene.ScenePose:
    """World poses of bodies, geoms, sites and cameras for arm joints qpos (6,) and mocap poses
    (nmocap, 3), (nmocap, 4): mjx.kinematics + mjx.camlight's numbers, in closed form (hvs_jax.scene)."""
    return scene.pose(scene.rig(wc), qpos, mocap_pos, mocap_quat)


def _aim(d: scene.ScenePose, body: int, centre_body_m) -> jax.Array:
    """World centre of a target's bounding sphere."""
    return d.xpos[body] + d.xmat[body] @ jnp.asarray(centre_body_m)


def sense_kinects(
    s: SensingSetup, p: kinect.KinectParams, reg: kinect.Registration, d: scene.ScenePose, key
) -> Detection:
    """Detections of the four Kinects, each (4, ...)."""
    cams = jnp.asarray(s.kinect_cams)
    cam_pos, cam_rot = d.cam_xpos[cams], d.cam_xmat[cams].reshape(-1, 3, 3)
    aim = _aim(d, s.target.body, s.target.etoh_centre_body_m)
    radius = s.target.etoh_radius_m
    angles = jax.random.uniform(jax.random.fold_in(key, 0), (len(s.kinect_cams),), maxval=2 * jnp.pi)
    dirs = jax.vmap(lambda c, a: camera.bundle_dirs(c, aim, radius, jnp.asarray(s.pattern), a))(cam_pos, angles)
    dist, geom = raycast.cast_many(s.scene, d.geom_xpos, d.geom_xmat, cam_pos, dirs)
    keys = jax.random.split(jax.random.fold_in(key, 1), len(s.kinect_cams))
    ranges = jnp.linalg.norm(aim - cam_pos, axis=1)
    detect = lambda *a: kinect.detect(
        p, a[0], a[1], a[2], a[3], a[4], s.target.etoh_geoms, jnp.asarray(s.edge_mask), radius, a[5], a[6], a[7], a[8]
    )
    return jax.vmap(detect)(cam_pos, cam_rot, dirs, dist, geom, ranges, reg.R, reg.t_m, keys)


def sense_stereo(
    s: SensingSetup, p: stereo.StereoParams, he: stereo.HandEye, d: scene.ScenePose, key, dither: bool = False
) -> Detection:
    """The EinH stereo's detection (camera pose from the arm's joints through FK); `dither`
    (static): the relaxed loop's smooth depth planes (stereo.dither_depth)."""
    cam_pos, cam_rot = d.cam_xpos[s.einh_cam], d.cam_xmat[s.einh_cam].reshape(3, 3)
    aim = _aim(d, s.target.body, s.target.einh_centre_body_m)
    radius = s.target.einh_radius_m
    angle = jax.random.uniform(jax.random.fold_in(key, 0), (), maxval=2 * jnp.pi)
    dirs = camera.bundle_dirs(cam_pos, aim, radius, jnp.asarray(s.stereo_pattern), angle)
    dist, geom = raycast.cast(s.scene, d.geom_xpos, d.geom_xmat, cam_pos, dirs)
    return stereo.detect(
        p,
        cam_pos,
        cam_rot,
        dirs,
        dist,
        geom,
        s.target.einh_geoms,
        radius,
        jnp.linalg.norm(aim - cam_pos),
        s.target.glossy,
        he,
        jax.random.fold_in(key, 1),
        dither,
        aim_cam_m=camera.to_camera(aim, cam_pos, cam_rot),
    )


def einh_margin_m(p: stereo.StereoParams, d: scene.ScenePose, s: SensingSetup, point_world) -> jax.Array:
    """How far inside the EinH frustum `point_world` lies, for the Master (Sec. 2.1)."""
    cam_pos, cam_rot = d.cam_xpos[s.einh_cam], d.cam_xmat[s.einh_cam].reshape(3, 3)
    return stereo.frustum_margin_m(p, cam_pos, cam_rot, point_world)


def einh_entry_margins_m(p: stereo.StereoParams, d: scene.ScenePose, s: SensingSetup, point_world) -> jax.Array:
    """[inside, range] margins [m] of `point_world` in the EinH frustum under s.hysteresis_on,
    for the Master's EtoH -> EinH rule (Sec. 2.1; camera.entry_margins_m)."""
    cam_pos, cam_rot = d.cam_xpos[s.einh_cam], d.cam_xmat[s.einh_cam].reshape(3, 3)
    p_cam = camera.to_camera(point_world, cam_pos, cam_rot)
    return camera.entry_margins_m(p_cam, p.tan_half_h, p.tan_half_v, p.range_min_m, p.range_max_m, s.hysteresis_on)


# ------------------------------------------------------------------ the sense stage (Sec. 3)


@dataclass(frozen=True)
class Schedule:
    """Sensor rates and latencies in ticks (static): a detection every `*_every` ticks reaches
    the Master `*_delay` ticks later (paper Sec. 3: EtoH ~5 Hz, EinH ~10 Hz)."""

    kinect_every: int
    stereo_every: int
    kinect_delay: int
    stereo_delay: int

    @classmethod
    def from_config(cls, cfg) -> Schedule:
        tick = cfg.sim.tick_s
        every = lambda rate_hz: max(1, int(round(1.0 / (rate_hz * tick))))  # noqa: E731
        return cls(
            kinect_every=every(cfg.kinect.rate_hz),
            stereo_every=every(cfg.stereo.rate_hz),
            kinect_delay=int(round(cfg.kinect.latency_s / tick)),
            stereo_delay=int(round(cfg.stereo.latency_s / tick)),
        )


@register_dataclass
@dataclass(frozen=True)
class SenseState:
    """Delay lines of detections in flight, oldest first: rows [x, y, z, ok, sigma] (world, m; sigma the
    estimate's frame-to-frame error per axis, `Detection.sigma_m`)."""

    kinect_buf: jax.Array  # (kinect_delay + 1, 5): EtoH fused estimates
    stereo_buf: jax.Array  # (stereo_delay + 1, 5): EinH estimates

    @classmethod
    def init(cls, schedule: Schedule) -> SenseState:
        return cls(
            kinect_buf=jnp.zeros((schedule.kinect_delay + 1, 5)), stereo_buf=jnp.zeros((schedule.stereo_delay + 1, 5))
        )


@register_dataclass
@dataclass(frozen=True)
class Sensed:
    """What reaches the Master this tick, and this tick's raw detections."""

    etoh_m: jax.Array  # (3,) world: the fused EtoH estimate, after rate and latency
    etoh_ok: jax.Array  # bool
    einh_m: jax.Array  # (3,) world: the EinH estimate, after rate and latency
    einh_ok: jax.Array  # bool
    etoh_sigma_m: jax.Array  # the EtoH estimate's frame-to-frame error per axis (fusion.fuse_with_sigma)
    einh_sigma_m: jax.Array  # the EinH estimate's (stereo: disparity noise and depth planes)
    etoh_margin_m: jax.Array  # (2,) [inside, range]: etoh_m in the EinH frustum (Sec. 2.1; einh_entry_margins_m)
    einh_margin_m: jax.Array  # how far inside it einh_m lies
    kinects: Detection  # (4, ...) each Kinect's detection as sensed this tick
    kinect_fresh: jax.Array  # bool: the Kinects fired this tick
    stereo_rays: jax.Array  # int: the stereo's kept rays this tick (0 when it did not fire)


def not_fired(shape: Detection) -> Detection:
    """The Detection of a camera that did not fire this tick, of the shapes of `shape`: nothing
    detected, nothing in view, the failed detection's range."""
    blank = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shape)
    far = jnp.full(shape.range_m.shape, detection.NOT_SEEN_RANGE_M, shape.range_m.dtype)
    return dataclasses.replace(blank, range_m=far)


def push(buf, value):
    """Delay line: append value, return (oldest, new buffer)."""
    buf = jnp.concatenate([buf[1:], value[None]], axis=0)
    return buf[0], buf


def sense(
    s: SensingSetup,
    schedule: Schedule,
    pk: kinect.KinectParams,
    ps: stereo.StereoParams,
    reg: kinect.Registration,
    he: stereo.HandEye,
    st: SenseState,
    d: scene.ScenePose,
    tick,
    key,
    dither: bool = False,
) -> tuple[SenseState, Sensed]:
    """The sense stage: all five cameras on scene `d`, each at its rate, through its latency.

    Kinects fire every kinect_every ticks (their four detections fused, Sec. 2.2), the stereo
    every stereo_every; between firings the last estimate is held. Pure: (state, inputs) -> (state, Sensed).
    """
    k_kin, k_st = jax.random.split(key)

    def fire():
        det = sense_kinects(s, pk, reg, d, k_kin)
        etoh_now, etoh_ok_now, etoh_sigma = fusion.fuse_with_sigma(det, s.fusion)
        return det, jnp.concatenate([etoh_now, etoh_ok_now.astype(jnp.float32)[None], etoh_sigma[None]])

    fresh = (tick % schedule.kinect_every) == 0
    if schedule.kinect_every > 1:
        # Between firings the Kinects cast no rays: a cond on the tick, which vmap keeps a branch
        # (the tick is the same for every rollout), so the batch pays for the firing ticks only.
        hold = lambda: (not_fired(jax.eval_shape(fire)[0]), st.kinect_buf[-1])  # noqa: E731
        kin_det, kin_entry = jax.lax.cond(fresh, fire, hold)
    else:
        kin_det, kin_entry = fire()
    etoh, kinect_buf = push(st.kinect_buf, kin_entry)
    st_det = sense_stereo(s, ps, he, d, k_st, dither=dither)
    st_entry = jnp.concatenate(
        [st_det.position_m, st_det.detected.astype(jnp.float32)[None], jnp.asarray(st_det.sigma_m, jnp.float32)[None]]
    )
    stereo_rays = st_det.rays
    if schedule.stereo_every > 1:
        st_fresh = (tick % schedule.stereo_every) == 0
        st_entry = jnp.where(st_fresh, st_entry, st.stereo_buf[-1])
        stereo_rays = jnp.where(st_fresh, stereo_rays, 0)
    einh, stereo_buf = push(st.stereo_buf, st_entry)
    out = Sensed(
        etoh_m=etoh[:3],
        etoh_ok=etoh[3] > 0.5,
        einh_m=einh[:3],
        einh_ok=einh[3] > 0.5,
        etoh_sigma_m=etoh[4],
        einh_sigma_m=einh[4],
        etoh_margin_m=einh_entry_margins_m(ps, d, s, etoh[:3]),
        einh_margin_m=einh_margin_m(ps, d, s, einh[:3]),
        kinects=kin_det,
        kinect_fresh=fresh,
        stereo_rays=stereo_rays,
    )
    return SenseState(kinect_buf=kinect_buf, stereo_buf=stereo_buf), out
