"""The workcell (paper Fig. 1, 4): the inverted UR10, the 4 Kinects and the stereo with their frustums.

    python paper_figs/workcell.py [--out DIR] [--backend auto|mujoco|matplotlib] [--runs DIR]

Needs no hvs output (--runs is accepted and unused): it loads the default workcell, puts the
arm at its home pose (mj_kinematics) with the ball touching the tip, and writes
OUT/workcell.png: left, a MuJoCo offscreen render (EGL, else OSMesa) with the view frustums
drawn in, or, where no headless OpenGL works (or --backend matplotlib), the same scene as
matplotlib 3D; right, a top view of each camera's coverage at the height of the ball box's
centre and the 22 ball waypoints of Sec. 3.2.
"""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import _common as C
import mujoco
import numpy as np
from _common import plt

import hvs_jax  # noqa: F401  (must precede any jax import)
from hvs_jax import workcell as wc_lib

NAME = "workcell"
KINECT_COLORS = ("#9467bd", "#8c564b", "#e377c2", "#17becf")
STEREO_COLOR = C.EINH
BOX_COLOR = C.PAPER
RENDER_WH = (1000, 760)
KINECT_DRAW_M = 2.4  # Kinect frustums drawn to this depth (their range runs to 4.5 m, off the picture)
# The render's viewpoint: from behind the arm (-x, -y), above, looking towards the operator.
VIEW = dict(lookat=(0.0, 0.05, 0.6), distance=4.4, azimuth=30.0, elevation=-22.0)
BACKGROUND = (248, 248, 248)  # where nothing opaque was drawn (no skybox); every added geom is opaque
VISIBLE_GROUPS = (0, wc_lib.TOOL_GEOM_GROUP["touch"], wc_lib.TARGET_GEOM_GROUP, wc_lib.OPERATOR_GEOM_GROUP)


def scene():
    """The default workcell at home pose, the ball touching the tip: (wc, MjData, frustums, waypoints)."""
    from hvs_jax import config as config_lib
    from hvs_jax import workcell
    from hvs_jax.experiments import servo

    wc = workcell.load(config_lib.load())
    m = wc.mj_model
    d = mujoco.MjData(m)
    d.qpos[:6] = wc.home_q
    mujoco.mj_kinematics(m, d)
    tip = d.site_xpos[wc.ids.tip_site].copy()
    axis = d.site_xmat[wc.ids.tip_site].reshape(3, 3)[:, 2]
    ball = m.geom("ball")
    d.mocap_pos[m.body_mocapid[m.body("target_ball").id]] = tip + float(ball.size[0]) * axis
    mujoco.mj_kinematics(m, d)
    mujoco.mj_camlight(m, d)
    cfg = wc.config
    cams = []
    for k, cid in enumerate(wc.ids.kinect_cams):
        cams.append(
            dict(
                name=f"Kinect {k} (EtoH)",
                color=KINECT_COLORS[k],
                **frustum(
                    d.cam_xpos[cid],
                    d.cam_xmat[cid],
                    cfg.kinect.fov_h_deg,
                    cfg.kinect.fov_v_deg,
                    cfg.kinect.range_min_m,
                    cfg.kinect.range_max_m,
                ),
            )
        )
    cid = wc.ids.einh_cam
    fov_v = 2 * np.degrees(
        np.arctan(np.tan(np.radians(cfg.stereo.fov_h_deg / 2)) * cfg.stereo.height_px / cfg.stereo.width_px)
    )
    cams.append(
        dict(
            name="stereo (EinH)",
            color=STEREO_COLOR,
            **frustum(
                d.cam_xpos[cid],
                d.cam_xmat[cid],
                cfg.stereo.fov_h_deg,
                fov_v,
                cfg.stereo.range_min_m,
                cfg.stereo.range_max_m,
            ),
        )
    )
    return wc, d, cams, servo.ball_waypoints()


def frustum(pos, xmat, fov_h_deg, fov_v_deg, near_m, far_m) -> dict:
    """Corners (near 4, far 4) of a camera's view volume; a MuJoCo camera looks along its -z."""
    R = np.asarray(xmat).reshape(3, 3)
    th, tv = np.tan(np.radians(fov_h_deg) / 2), np.tan(np.radians(fov_v_deg) / 2)
    dirs = np.array([R @ np.array([sx * th, sy * tv, -1.0]) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    pos = np.asarray(pos, float)
    return dict(pos=pos, near=pos + near_m * dirs, far=pos + far_m * dirs, dirs=dirs, near_m=near_m, far_m=far_m)


def edges(cam: dict, far_m: float | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """The frustum's 12 edges, the far face at far_m (default: its range)."""
    far = cam["far"] if far_m is None else cam["pos"] + min(far_m, cam["far_m"]) * cam["dirs"]
    near = cam["near"]
    out = [(near[i], near[(i + 1) % 4]) for i in range(4)] + [(far[i], far[(i + 1) % 4]) for i in range(4)]
    return out + [(cam["pos"], far[i]) for i in range(4)]


def footprint(cam: dict, z_m: float) -> np.ndarray | None:
    """(n, 2) convex polygon where the view volume (near to far range) cuts the plane z = z_m."""
    pts = []
    for a, b in edges(cam)[:8] + [(cam["near"][i], cam["far"][i]) for i in range(4)]:
        if (a[2] - z_m) * (b[2] - z_m) <= 0 and a[2] != b[2]:
            pts.append(a + (z_m - a[2]) / (b[2] - a[2]) * (b - a))
    if len(pts) < 3:
        return None
    p = np.array(pts)[:, :2]
    c = p.mean(axis=0)
    return p[np.argsort(np.arctan2(p[:, 1] - c[1], p[:, 0] - c[0]))]


def box_edges(points: np.ndarray):
    """The 12 edges of the axis-aligned box around points."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    corners = np.array(list(itertools.product(*zip(lo, hi))))
    return [
        (corners[i], corners[j])
        for i, j in itertools.combinations(range(8), 2)
        if np.count_nonzero(corners[i] != corners[j]) == 1
    ]


# ------------------------------------------------------------------ MuJoCo offscreen render


def _gl_context(w: int, h: int):
    """A headless OpenGL context: EGL, else OSMesa; raises if neither works here."""
    errors = []
    for backend in ("egl", "osmesa"):
        try:
            mod = __import__(f"mujoco.{backend}", fromlist=["GLContext"])
            ctx = mod.GLContext(w, h)
            ctx.make_current()
            return ctx
        except Exception as e:  # noqa: BLE001  (any failure: try the next backend)
            errors.append(f"{backend}: {type(e).__name__}: {e}")
    raise RuntimeError("no headless OpenGL: " + "; ".join(errors))


def _add_capsule(scn, a, b, rgba, radius):
    if scn.ngeom >= scn.maxgeom:
        return
    g = scn.geoms[scn.ngeom]
    mujoco.mjv_initGeom(
        g, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), np.zeros(9), np.asarray(rgba, np.float32)
    )
    mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CAPSULE, radius, np.asarray(a, float), np.asarray(b, float))
    scn.ngeom += 1


def _add_sphere(scn, p, rgba, radius):
    if scn.ngeom >= scn.maxgeom:
        return
    mujoco.mjv_initGeom(
        scn.geoms[scn.ngeom],
        mujoco.mjtGeom.mjGEOM_SPHERE,
        np.array([radius, 0, 0]),
        np.asarray(p, float),
        np.eye(3).ravel(),
        np.asarray(rgba, np.float32),
    )
    scn.ngeom += 1


def _rgba(color, alpha=1.0):
    import matplotlib.colors as mcolors

    return (*mcolors.to_rgb(color), alpha)


def render(wc, d, cams, waypoints) -> tuple[np.ndarray, callable]:
    """(RGB image, project(points) -> pixel coordinates) of the scene from VIEW, frustums drawn in."""
    m = wc.mj_model
    w, h = RENDER_WH
    m.vis.global_.offwidth, m.vis.global_.offheight = max(w, m.vis.global_.offwidth), max(h, m.vis.global_.offheight)
    ctx = _gl_context(w, h)
    try:
        con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, con)
        scn = mujoco.MjvScene(m, maxgeom=2000)
        opt = mujoco.MjvOption()
        opt.geomgroup[:] = [int(g in VISIBLE_GROUPS) for g in range(len(opt.geomgroup))]
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = VIEW["lookat"]
        cam.distance, cam.azimuth, cam.elevation = VIEW["distance"], VIEW["azimuth"], VIEW["elevation"]
        mujoco.mjv_updateScene(m, d, opt, None, cam, mujoco.mjtCatBit.mjCAT_ALL, scn)
        scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0  # the frustum lines' shadows would double them
        for c in cams:
            far = KINECT_DRAW_M if c["far_m"] > KINECT_DRAW_M else None
            for a, b in edges(c, far):
                _add_capsule(scn, a, b, _rgba(c["color"]), 0.004 if far else 0.003)
        for a, b in box_edges(waypoints):
            _add_capsule(scn, a, b, _rgba(BOX_COLOR), 0.004)
        for p in waypoints:
            _add_sphere(scn, p, _rgba(BOX_COLOR), 0.018)
        rect = mujoco.MjrRect(0, 0, w, h)
        mujoco.mjr_render(rect, scn, con)
        rgb = np.zeros((h, w, 3), np.uint8)
        depth = np.zeros((h, w), np.float32)
        mujoco.mjr_readPixels(rgb, depth, rect, con)
        rgb[depth >= 1.0 - 1e-6] = BACKGROUND
        glcam = scn.camera[0]
        eye, fwd, up = (np.array(x, float) for x in (glcam.pos, glcam.forward, glcam.up))
        near, top, bottom = glcam.frustum_near, glcam.frustum_top, glcam.frustum_bottom
        con.free()
    finally:
        ctx.free()
    right = np.cross(fwd, up)
    half_w = 0.5 * (top - bottom) * w / h  # the renderer fits the frustum's width to the aspect

    def project(points):
        rel = np.atleast_2d(points) - eye
        z = rel @ fwd
        u = (rel @ right) * near / z
        v = (rel @ up) * near / z
        return np.stack([(u + half_w) / (2 * half_w) * w, (top - v) / (top - bottom) * h], axis=-1)

    return np.flipud(rgb), project


def draw_render(ax, wc, d, cams, waypoints) -> None:
    img, project = render(wc, d, cams, waypoints)
    ax.imshow(img)
    ax.set_axis_off()
    for c in cams:
        ((x, y),) = project(c["pos"])
        dy = 22 if "Kinect" in c["name"] else 45
        ax.annotate(
            c["name"],
            (x, y),
            xytext=(0, dy),
            textcoords="offset points",
            ha="center",
            fontsize=9,
            color="w",
            bbox=dict(boxstyle="round,pad=0.2", fc=c["color"], ec="none", alpha=0.9),
            arrowprops=dict(arrowstyle="-", color=c["color"]),
        )
    lo, hi = waypoints.min(axis=0), waypoints.max(axis=0)
    ((x, y),) = project([hi[0], lo[1], lo[2]])
    ax.annotate(
        "ball box: 22 waypoints\n(100 x 50 x 50 cm, Sec. 3.2)",
        (x, y),
        xytext=(40, -50),
        textcoords="offset points",
        fontsize=9,
        color="w",
        bbox=dict(boxstyle="round,pad=0.2", fc=BOX_COLOR, ec="none", alpha=0.9),
        arrowprops=dict(arrowstyle="-", color=BOX_COLOR),
    )
    ax.set_title(
        f"MuJoCo render at home pose; Kinect frustums drawn to {KINECT_DRAW_M} m "
        f"(range to {cams[0]['far_m']:g} m), stereo's in full",
        fontsize=10,
    )


# ------------------------------------------------------------------ matplotlib 3D (no OpenGL)


def draw_3d(ax, wc, d, cams, waypoints) -> None:
    """The same scene with matplotlib: table, arm links, frustums, ball box."""
    m = wc.mj_model
    t = m.geom("table")
    (x0, y0, _), (sx, sy, _) = d.geom_xpos[t.id], m.geom_size[t.id]
    xx, yy = np.meshgrid([x0 - sx, x0 + sx], [y0 - sy, y0 + sy])
    ax.plot_surface(xx, yy, np.zeros_like(xx), color="#8c7f73", alpha=0.35)
    chain = [
        "ur10_base",
        "shoulder_link",
        "upper_arm_link",
        "forearm_link",
        "wrist_1_link",
        "wrist_2_link",
        "wrist_3_link",
        "tool0",
    ]
    p = np.array([d.xpos[m.body(b).id] for b in chain] + [d.site_xpos[wc.ids.tip_site]])
    ax.plot(*p.T, "-o", color="0.2", lw=4, ms=4, label="UR10 at home pose (link origins)")
    for c in cams:
        far = KINECT_DRAW_M if c["far_m"] > KINECT_DRAW_M else None
        for k, (a, b) in enumerate(edges(c, far)):
            ax.plot(*np.stack([a, b]).T, color=c["color"], lw=1.2, label=c["name"] if k == 0 else None)
    for k, (a, b) in enumerate(box_edges(waypoints)):
        ax.plot(*np.stack([a, b]).T, color=BOX_COLOR, lw=1, ls="--", label="ball box" if k == 0 else None)
    ax.scatter(*waypoints.T, color=BOX_COLOR, s=14, label="22 ball waypoints")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m), towards the operator")
    ax.set_zlabel("z (m)")
    ax.set_xlim(-1.5, 1.5)
    ax.set_ylim(-1.5, 1.5)
    ax.set_zlim(-0.2, 2.0)
    ax.set_box_aspect((3, 3, 2.2))
    ax.view_init(elev=24, azim=-60)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(f"matplotlib 3D at home pose; Kinect frustums drawn to {KINECT_DRAW_M} m", fontsize=10)


# ------------------------------------------------------------------ top view


def draw_top(ax, wc, d, cams, waypoints) -> None:
    z = float(waypoints[:, 2].mean())
    for c in cams:
        poly = footprint(c, z)
        if poly is not None:
            ax.fill(*poly.T, color=c["color"], alpha=0.12 if "Kinect" in c["name"] else 0.5)
            ax.plot(*np.vstack([poly, poly[:1]]).T, color=c["color"], lw=1.5, label=f"{c['name']} coverage")
        ax.plot(*c["pos"][:2], "^", color=c["color"], ms=10, mec="k")
    ws = wc.config.workspace
    (x0, y0, _), (x1, y1, _) = ws.box_min_m, ws.box_max_m
    ax.add_patch(
        plt.Rectangle(
            (x0, y0), x1 - x0, y1 - y0, fill=False, ec="k", ls="--", lw=1, label="workspace box of y* (Sec. 2.3)"
        )
    )
    t = wc.mj_model.geom("table")
    sx, sy = wc.mj_model.geom_size[t.id][:2]
    ax.add_patch(plt.Rectangle((-sx, -sy), 2 * sx, 2 * sy, fc="#8c7f73", alpha=0.2, ec="#8c7f73", label="table"))
    lo, hi = waypoints.min(axis=0), waypoints.max(axis=0)
    ax.add_patch(plt.Rectangle(lo[:2], *(hi - lo)[:2], fill=False, ec=BOX_COLOR, lw=1.5))
    ax.plot(*waypoints[:, :2].T, "o", color=BOX_COLOR, ms=4, label="ball waypoints (Sec. 3.2)")
    tip = d.site_xpos[wc.ids.tip_site]
    ax.plot(*tip[:2], "*", color="k", ms=12, label=f"tool tip at home ({tip[0]:.1f}, {tip[1]:.1f}, {tip[2]:.1f}) m")
    ax.plot(0, 0, "+", color="k", ms=12, mew=2)
    ax.annotate("UR10 base\n(1.6 m above)", (0, 0), xytext=(-100, -12), textcoords="offset points", fontsize=8)
    ax.annotate("operator side (+y)", (0, 1.45), ha="center", fontsize=9)
    ax.set_xlim(-1.6, 1.6)
    ax.set_ylim(-1.6, 1.6)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"Top view: each camera's view volume cut at z = {z:.2f} m (ball box centre)", fontsize=10)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2)


def plot(backend: str = "auto"):
    wc, d, cams, waypoints = scene()
    C.style()
    fig = plt.figure(figsize=(15, 7.2))
    gs = fig.add_gridspec(1, 2, width_ratios=[1.35, 1])
    used = "matplotlib"
    if backend in ("auto", "mujoco"):
        ax = fig.add_subplot(gs[0])
        try:
            draw_render(ax, wc, d, cams, waypoints)
            used = "mujoco"
        except Exception as e:  # noqa: BLE001  (no headless OpenGL here: fall back, or fail if asked)
            if backend == "mujoco":
                raise SystemExit(f"MuJoCo offscreen rendering failed: {e}") from None
            print(f"MuJoCo offscreen rendering failed ({e}); drawing with matplotlib 3D", file=sys.stderr)
            ax.remove()
    if used == "matplotlib":
        draw_3d(fig.add_subplot(gs[0], projection="3d"), wc, d, cams, waypoints)
    draw_top(fig.add_subplot(gs[1]), wc, d, cams, waypoints)
    k, s = wc.config.kinect, wc.config.stereo
    fig.suptitle(
        f"Workcell: inverted UR10, 4 Kinect v2 (EtoH, {k.fov_h_deg:g} x {k.fov_v_deg:g} deg, "
        f"{k.range_min_m:g}-{k.range_max_m:g} m) and the stereo on the bracket (EinH, {s.fov_h_deg:g} deg "
        f"wide, {s.range_min_m * 100:g}-{s.range_max_m * 100:g} cm)",
        fontsize=12,
    )
    return fig, used


def main(argv=None) -> Path:
    p = C.parser(__doc__.splitlines()[0])
    p.add_argument(
        "--backend",
        choices=("auto", "mujoco", "matplotlib"),
        default="auto",
        help="left panel: MuJoCo offscreen render (auto: if headless OpenGL works) or matplotlib 3D",
    )
    args = p.parse_args(argv)
    fig, _ = plot(args.backend)
    return C.save(fig, args.out, NAME)


if __name__ == "__main__":
    main(sys.argv[1:])
