"""The paper's servoing experiments (Sec. 3.2-3.5) and free motion, as batches of rollouts.

Each experiment builds, on the host, a static `loop.Task` and a batch of `loop.Scenario`
(start pose, target path, key); `run` executes Hybrid and Kinect-only in one jitted,
vmapped call (the mode is a traced parameter) and returns per-rollout metrics.

Protocol choices the paper leaves open are marked "assumed" below.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from hvs_jax import config as config_lib
from hvs_jax import loop
from hvs_jax import workcell as workcell_lib
from hvs_jax.planner import ik
from hvs_jax.sensing import sense

MODES = ("hybrid", "kinect_only")
TOWARD_OPERATOR = np.array(workcell_lib.TOWARD_OPERATOR, np.float32)
DOWN = np.array(workcell_lib.DOWN, np.float32)
MOVE_SPEED_M_S = 0.10  # experiment.target_speed_m_s's default: ~10 cm/s (paper Sec. 3.1; assumed elsewhere)
MOVING_POINTS = 12  # assumed: random points each moving-target path passes through (a spline)
MOVING_START_GAP_M = 0.3  # assumed: the moving target's path starts at least this far from the tip
IDENTITY_QUAT = np.array(workcell_lib.IDENTITY_QUAT, np.float32)

# Paper Table 1 and Sec. 3.4-3.5 (None: not reported).
PAPER = {
    ("ball", "hybrid"): dict(success_rate=0.95, time_to_goal_s=9.0, iterations=11, accuracy_mm=None),
    ("ball", "kinect_only"): dict(success_rate=0.68, time_to_goal_s=10.2, iterations=12, accuracy_mm=None),
    ("bullseye", "hybrid"): dict(success_rate=None, time_to_goal_s=6.4, iterations=6, accuracy_mm=15.0),
    ("bullseye", "kinect_only"): dict(success_rate=None, time_to_goal_s=5.8, iterations=8, accuracy_mm=25.0),
    ("straw", "hybrid"): dict(success_rate=0.67, time_to_goal_s=8.7, iterations=6, accuracy_mm=None),
    ("straw", "kinect_only"): dict(success_rate=None, time_to_goal_s=None, iterations=None, accuracy_mm=None),
    ("hand", "hybrid"): dict(success_rate=0.75, time_to_goal_s=None, iterations=None, accuracy_mm=None),
    ("hand", "kinect_only"): dict(success_rate=0.58, time_to_goal_s=None, iterations=None, accuracy_mm=None),
    ("free", "hybrid"): dict(success_rate=None, time_to_goal_s=None, iterations=None, accuracy_mm=None),
    ("free", "kinect_only"): dict(success_rate=None, time_to_goal_s=None, iterations=None, accuracy_mm=None),
    ("moving", "hybrid"): dict(success_rate=None, time_to_goal_s=None, iterations=None, accuracy_mm=None),
    ("moving", "kinect_only"): dict(success_rate=None, time_to_goal_s=None, iterations=None, accuracy_mm=None),
}
PAPER_EXPERIMENTS = ("ball", "bullseye", "straw", "hand", "free")  # Table 1 and Sec. 3.4-3.5 (and free motion)
EXPERIMENTS = PAPER_EXPERIMENTS + ("moving",)  # moving: beyond the paper, a target that never stops


def ball_waypoints(centre_m=(0.0, -0.15, 0.7), size_m=(1.0, 0.5, 0.5)) -> np.ndarray:
    """The 22 waypoints of Sec. 3.2 on a 100 x 50 x 50 cm (w x h x d) virtual box.

    The paper says "corners and face centres" and 22: 8 corners + 6 face centres = 14, so
    we read the other 8 as the midpoints of the 8 edges of the top and bottom faces
    (assumed). Box: x wide, y deep (towards the operator), z high; centred above the table
    where the inverted arm reaches every waypoint with the tool horizontal towards +y: with
    the tip at x = 0 and 0.15 < y < 0.6 the wrist would pass within d4 = 0.164 m of the base
    axis, where no UR wrist can be (tests/test_ik.py), hence y in [-0.4, 0.1] (assumed).
    """
    c = np.asarray(centre_m, np.float32)
    hx, hy, hz = (s / 2 for s in (size_m[0], size_m[2], size_m[1]))
    corners = [(sx * hx, sy * hy, sz * hz) for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)]
    faces = [(hx, 0, 0), (-hx, 0, 0), (0, hy, 0), (0, -hy, 0), (0, 0, hz), (0, 0, -hz)]
    edges = [(0, sy * hy, sz * hz) for sz in (-1, 1) for sy in (-1, 1)] + [
        (sx * hx, 0, sz * hz) for sz in (-1, 1) for sx in (-1, 1)
    ]
    pts = np.array(corners + faces + edges, np.float32) + c
    assert len(pts) == 22
    # Visit order: nearest neighbour from the first corner, as a demonstrator would walk them.
    order, left = [0], list(range(1, 22))
    while left:
        nxt = min(left, key=lambda j: np.linalg.norm(pts[j] - pts[order[-1]]))
        order.append(nxt)
        left.remove(nxt)
    return pts[order]


def random_starts(rng: np.random.Generator, n_waypoints: int, repeats: int = 1) -> np.ndarray:
    """For each action (waypoint i, repeated `repeats` times, i-major) the index of its start
    waypoint, drawn uniformly among the other n_waypoints - 1 (Sec. 3.2: the ball "moved
    randomly"; assumed: each action on its own, so not a permutation, and never from the
    waypoint itself). The same generator state gives the same starts."""
    goal = np.repeat(np.arange(n_waypoints), repeats)
    j = rng.integers(0, n_waypoints - 1, size=goal.shape)
    return j + (j >= goal)


def moving_path(start_m, end_m, n_ticks: int, tick_s: float, speed_m_s=MOVE_SPEED_M_S, hold_ticks: int = 0):
    """(n_ticks, 3): hold at start for hold_ticks, move at speed_m_s to end, then pause there."""
    start, end = np.asarray(start_m, np.float32), np.asarray(end_m, np.float32)
    t = np.maximum(np.arange(n_ticks) - hold_ticks, 0) * tick_s
    dist = np.linalg.norm(end - start)
    f = np.clip(t * speed_m_s / max(dist, 1e-9), 0.0, 1.0)[:, None]
    return (start + f * (end - start)).astype(np.float32)


def catmull_rom(points_m, per_span: int = 64) -> np.ndarray:
    """A dense polyline (per_span (P - 1) + 1, 3) of the Catmull-Rom spline through points_m (P, 3) (ends doubled)."""
    P = np.asarray(points_m, np.float64)
    ext = np.concatenate([P[:1], P, P[-1:]])
    u = np.linspace(0.0, 1.0, per_span, endpoint=False)[:, None]
    out = []
    for i in range(len(P) - 1):
        p0, p1, p2, p3 = ext[i : i + 4]
        out.append(
            0.5 * (2 * p1 + (p2 - p0) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u**2 + (3 * p1 - p0 - 3 * p2 + p3) * u**3)
        )
    return np.concatenate(out + [P[-1:]])


def smooth_path(rng: np.random.Generator, start_m, n_ticks: int, tick_s: float, speed_m_s: float, lo_m, hi_m):
    """(n_ticks, 3): a target carried from start_m at a constant speed_m_s along the Catmull-Rom spline
    through MOVING_POINTS points drawn uniformly in the box [lo_m, hi_m] (clipped to it), pausing at
    its end if the horizon outlasts it; speed 0 holds start_m (assumed: the moving experiment's paths)."""
    lo, hi = np.asarray(lo_m, np.float64), np.asarray(hi_m, np.float64)
    pts = np.concatenate([np.asarray(start_m, np.float64)[None], rng.uniform(lo, hi, (MOVING_POINTS - 1, 3))])
    line = np.clip(catmull_rom(pts), lo, hi)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    s = np.minimum(np.arange(n_ticks) * tick_s * speed_m_s, arc[-1])
    return np.stack([np.interp(s, arc, line[:, k]) for k in range(3)], axis=1).astype(np.float32)


# Start poses solved in this process, by a digest of all that the IK reads (`_ik_key`): builds
# whose configs differ only outside the arm's kinematics (horizon, seed, rates, execution, ...)
# share them; the op-by-op IK costs 2-4 s on 2 cores per build.
_STARTS: dict[str, np.ndarray] = {}
_STARTS_MAX = 64


def _ik_key(wc, tips_m, axes, q_seed) -> str:
    """sha256 of what `_ik_starts` reads: the arm's hinge chain up to the tool tip it solves for
    (ik.arm_chain, wc.ids.tip_site), the joint limits, and its inputs (as float32, as it solves)."""
    ch, site = ik.arm_chain(wc), wc.ids.tip_site
    tips_m, axes, q_seed = (np.asarray(x, np.float32) for x in (tips_m, axes, q_seed))
    parts = (
        ch.q_index,
        ch.qpos0,
        ch.root_rot,
        ch.root_pos,
        ch.link_rot,
        ch.link_pos,
        ch.jnt_axis,
        ch.jnt_pos,
        ch.site_link[site],
        ch.site_rot[site],
        ch.site_pos[site],
        *wc.joint_limits,
        tips_m,
        axes,
        q_seed,
    )
    h = hashlib.sha256()
    for x in parts:
        x = np.ascontiguousarray(x)
        h.update(f"{x.dtype.str}{x.shape}".encode())
        h.update(x.tobytes())
    return h.hexdigest()


def _ik_starts(wc, tips_m, axes, q_seed):
    """Joint vectors putting the tool tip at tips_m with the tool along axes (host side).

    Where the axis cannot be met (the arm's reach), a horizontal axis is yawed by up to the
    workspace's pi/4 towards the point's side, as the goal rule of Sec. 2.3 allows. Solved once
    per process for the same kinematics and inputs (`_STARTS`); a copy is returned.
    """
    tips_m, axes = np.asarray(tips_m, np.float32), np.asarray(axes, np.float32)
    key = _ik_key(wc, tips_m, axes, q_seed)
    if key not in _STARTS:
        if len(_STARTS) >= _STARTS_MAX:
            _STARTS.pop(next(iter(_STARTS)))  # the oldest
        _STARTS[key] = _solve_starts(wc, tips_m, axes, q_seed)
    return _STARTS[key].copy()


def _solve_starts(wc, tips_m, axes, q_seed):
    """`_ik_starts` without the cache."""
    n = len(tips_m)

    def solve(ax):
        r = ik.solve(
            wc, jnp.broadcast_to(jnp.asarray(q_seed), (n, 6)), jnp.asarray(tips_m), jnp.asarray(ax), iterations=80
        )
        return np.asarray(r.q), np.asarray(r.pos_err_m)

    q, err = solve(axes)
    horizontal = np.abs(axes[:, 2]) < 1e-6
    for gamma in (np.pi / 8, np.pi / 4):
        bad = (err > 1e-3) & horizontal
        if not bad.any():
            break
        g = np.sign(tips_m[:, 0]) * gamma
        yawed = np.stack([np.sin(g), np.cos(g), np.zeros(n)], axis=1).astype(np.float32)
        q2, err2 = solve(np.where(bad[:, None], yawed, axes))
        q, err = np.where(bad[:, None], q2, q), np.where(bad, err2, err)
    if err.max() > 2e-3:
        i = int(np.argmax(err))
        raise RuntimeError(f"start pose {tips_m[i]} not reachable (IK error {err[i] * 1e3:.1f} mm)")
    return q


@dataclass(frozen=True)
class Experiment:
    """A built experiment: its static task and a batch of scenarios (leading axis = rollout)."""

    name: str
    task: loop.Task
    scenarios: loop.Scenario
    labels: list  # one string per rollout (waypoint / placement / start)


def _cfg_with(cfg: config_lib.Config, tool: str) -> config_lib.Config:
    return dataclasses.replace(cfg, workcell=dataclasses.replace(cfg.workcell, tool=tool))


def arrival_tick(path_m) -> int:
    """First tick from which the target stays where it ends (it has arrived and pauses)."""
    moving = np.linalg.norm(path_m - path_m[-1], axis=-1) > 1e-6
    return int(np.flatnonzero(moving)[-1] + 1) if moving.any() else 0


def _scenarios(q0, paths, quat, key, count_from_arrival: bool) -> loop.Scenario:
    n = len(q0)
    goal = [arrival_tick(p) if count_from_arrival else 0 for p in paths]
    return loop.Scenario(
        q0=jnp.asarray(q0, jnp.float32),
        target_pos_m=jnp.asarray(paths, jnp.float32),
        target_quat=jnp.broadcast_to(jnp.asarray(quat), (n, 4)),
        key=jax.random.split(key, n),
        goal_tick=jnp.asarray(goal, jnp.int32),
    )


@functools.lru_cache(maxsize=32)
def build(
    name: str,
    cfg: config_lib.Config | None = None,
    repeats: int = 1,
    seed: int = 0,
    horizon_s: float | None = None,
    execution: str | None = None,
    planning: str | None = None,
) -> Experiment:
    """Build experiment `name` ('ball', 'bullseye', 'straw', 'hand', 'free'); None: from cfg.

    The ball's actions start as cfg.experiment.ball_order says: 'tour' (each from the
    previous waypoint of the walk, `ball_waypoints`) or 'random' (`random_starts`, from
    `seed`). Each action ends when servoing has converged (experiment.action_end,
    metrics.measure); the bulls-eye's accuracy is where the tip rests then and the hand's
    delivery one release at the end of the final approach (metrics.release_step).

    Cached: the same arguments give the same (frozen) Experiment, so a build is paid once per
    process; its start poses (an op-by-op IK, 2-4 s on 2 cores) are shared further, by every
    build on the same arm kinematics (`_ik_starts`).
    """
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r} (known: {', '.join(EXPERIMENTS)})")
    cfg = cfg or config_lib.Config()
    execution = execution or cfg.planner.execution
    planning = planning or cfg.planner.planning
    horizon_s = horizon_s or (cfg.experiment.horizon_s or None)
    rng = np.random.default_rng(seed)
    key = jax.random.PRNGKey(seed)
    tool = {"straw": "straw", "hand": "gripper"}.get(name, "touch")
    wc = workcell_lib.load(_cfg_with(cfg, tool))
    tick = cfg.sim.tick_s
    home = wc.home_q
    speed = cfg.experiment.target_speed_m_s

    if name in ("ball", "free", "moving"):
        horizon_s = horizon_s or (15.0 if name == "moving" else 25.0)
        n = int(round(horizon_s / tick))
        pts = ball_waypoints()
        if name == "moving":  # beyond the paper: the ball carried without pause (experiment.target_speed_m_s)
            lo, hi = pts.min(axis=0), pts.max(axis=0)  # the ball's 100 x 50 x 50 cm box (Sec. 3.2)
            starts, paths = pts, []
            for tip in starts:  # the tip touching a ball at each waypoint; the target away from it
                first = rng.uniform(lo, hi)
                while np.linalg.norm(first - tip) < MOVING_START_GAP_M:
                    first = rng.uniform(lo, hi)
                paths.append(smooth_path(rng, first, n, tick, speed, lo, hi))
            labels = [f"moving from waypoint {i}" for i in range(22)]
        elif name == "ball" and cfg.experiment.ball_order == "random":
            # Each action from a waypoint drawn among the other 21, per repeat (Sec. 3.2, "moved randomly").
            src = random_starts(rng, 22, repeats)
            goal = np.repeat(np.arange(22), repeats)
            labels = [f"waypoint {i} from {j}" for i, j in zip(goal, src)]
            paths = [moving_path(pts[j], pts[i], n, tick, speed, hold_ticks=5) for i, j in zip(goal, src)]
            starts = pts[src]
            repeats = 1  # drawn per rollout above
        elif name == "ball":  # tour: each action starts where the previous waypoint's action ended
            prev, cur = np.roll(pts, 1, axis=0), pts
            labels = [f"waypoint {i}" for i in range(22)]
            paths = [moving_path(a, b, n, tick, speed, hold_ticks=5) for a, b in zip(prev, cur)]
            starts = prev
        else:  # free motion: the ball carried by hand through 4 random waypoints with pauses (assumed)
            labels, paths, starts = [], [], []
            for k in range(8):
                wp = pts[rng.choice(22, 4, replace=False)]
                seg = [moving_path(a, b, n // 4, tick, speed, hold_ticks=10) for a, b in zip(wp[:-1], wp[1:])]
                path = np.concatenate(seg + [np.repeat(seg[-1][-1:], n - 3 * (n // 4), axis=0)])
                paths.append(path[:n])
                starts.append(wp[0])
                labels.append(f"free {k}")
        # Start: touching the start waypoint's ball (the previous action converged there).
        q0 = _ik_starts(wc, np.asarray(starts), np.tile(TOWARD_OPERATOR, (len(starts), 1)), home)
        quat = IDENTITY_QUAT
        task = loop.Task(
            wc=wc,
            sensing=sense.sensing_setup(wc, "ball"),
            n_ticks=n,
            execution=execution,
            planning=planning,
            criterion="touch",
            action_end="contact" if name == "moving" else None,  # moving never pauses: the first touch
        )
    elif name == "bullseye":
        horizon_s = horizon_s or 15.0
        n = int(round(horizon_s / tick))
        # 3 target locations x 4 start poses (assumed placements; Sec. 3.3).
        targets = np.array([[-0.3, 0.45, 0.7], [0.0, 0.45, 0.6], [0.3, 0.45, 0.75]], np.float32)
        offsets = np.array([[0.0, -0.3, 0.0], [-0.2, -0.25, 0.1], [0.2, -0.25, -0.1], [0.0, -0.25, 0.2]], np.float32)
        tg = np.repeat(targets, 4, axis=0)
        starts = tg + np.tile(offsets, (3, 1))
        q0 = _ik_starts(wc, starts, np.tile(TOWARD_OPERATOR, (12, 1)), home)
        paths = [np.repeat(t[None], n, axis=0) for t in tg]
        labels = [f"target {i // 4} start {i % 4}" for i in range(12)]
        quat = IDENTITY_QUAT  # the disc faces -y, towards the arm
        task = loop.Task(
            wc=wc,
            sensing=sense.sensing_setup(wc, "bullseye"),
            n_ticks=n,
            execution=execution,
            planning=planning,
            criterion="aim",
            operator_holds=False,
        )
    elif name == "straw":
        horizon_s = horizon_s or 15.0
        n = int(round(horizon_s / tick))
        # 24 start/target combinations: 4 face placements x 6 starts (assumed; Sec. 3.4).
        # Off the x = 0 column, which the tool cannot reach pointing at +y (see ball_waypoints).
        faces = np.array([[-0.3, 0.45, 0.75], [0.3, 0.45, 0.7], [-0.35, 0.4, 0.65], [0.35, 0.4, 0.8]], np.float32)
        mouth = wc.mj_model.site("mouth").pos.astype(np.float32)
        offsets = np.array(
            [
                [0, -0.3, 0],
                [-0.1, -0.25, 0.1],
                [0.1, -0.25, -0.05],
                [0, -0.2, 0.15],
                [-0.05, -0.35, -0.1],
                [0.05, -0.3, 0.1],
            ],
            np.float32,
        )
        fc = np.repeat(faces, 6, axis=0)
        starts = fc + mouth + np.tile(offsets, (4, 1))
        q0 = _ik_starts(wc, starts, np.tile(TOWARD_OPERATOR, (24, 1)), home)
        paths = [np.repeat(f[None], n, axis=0) for f in fc]
        labels = [f"face {i // 6} start {i % 6}" for i in range(24)]
        quat = IDENTITY_QUAT
        task = loop.Task(
            wc=wc,
            sensing=sense.sensing_setup(wc, "face"),
            n_ticks=n,
            execution=execution,
            planning=planning,
            criterion="mouth",
            operator_holds=False,
        )
    else:  # hand
        horizon_s = horizon_s or 20.0
        n = int(round(horizon_s / tick))
        # 12 hand locations, the hand moving from one to the next (assumed; Sec. 3.5).
        locs = np.array([[x, y, z] for z in (0.45, 0.6) for y in (-0.2, 0.15) for x in (-0.35, 0.0, 0.35)], np.float32)
        prev = np.roll(locs, 1, axis=0)
        paths = [moving_path(a, b, n, tick, speed, hold_ticks=5) for a, b in zip(prev, locs)]
        # Gripper tip above the palm at release (assumed): 13 cm puts the palm 5 cm inside the
        # stereo's 20-40 cm frustum, so the Master can switch to EinH over the hand (Sec. 2.1).
        release_m = 0.13
        starts = prev + np.array([0.0, 0.0, release_m + 0.1], np.float32)
        q0 = _ik_starts(wc, starts, np.tile(DOWN, (12, 1)), home)
        labels = [f"hand location {i}" for i in range(12)]
        quat = IDENTITY_QUAT
        task = loop.Task(
            wc=wc,
            sensing=sense.sensing_setup(wc, "hand"),
            n_ticks=n,
            execution=execution,
            planning=planning,
            approach="down",
            standoff_m=release_m,
            criterion="deliver",
        )

    q0 = np.repeat(np.asarray(q0), repeats, axis=0)
    paths = np.repeat(np.stack(paths), repeats, axis=0)
    labels = [lab for lab in labels for _ in range(repeats)]
    # Ball and hand: success counts once the demonstrator has stopped at the waypoint (Sec. 3.2).
    sc = _scenarios(q0, paths, quat, key, count_from_arrival=name in ("ball", "hand", "free"))
    return Experiment(name=name, task=task, scenarios=sc, labels=labels)


def from_config(cfg: config_lib.Config, seed: int = 0) -> Experiment:
    """The experiment a config's [experiment] section names (name, repeats, horizon_s), built for `seed`."""
    e = cfg.experiment
    return build(e.name, cfg, repeats=e.repeats, seed=seed)


def run(exp: Experiment, params: loop.LoopParams | None = None, modes=MODES) -> dict:
    """Run every scenario in every mode in one jitted call; metrics as numpy, (mode, rollout)."""
    base = params or loop.default_params(exp.task.wc.config)
    n = len(exp.labels)
    ps = [loop.with_mode(base, m) for m in modes]
    metrics = loop.run_batch(exp.task, *loop.cross(ps, exp.scenarios))
    return {k: v.reshape(len(modes), n) for k, v in metrics.items()}


@functools.lru_cache(maxsize=4)
def _traced_rollout(task: loop.Task):
    """jit(rollout with its trace) of one scenario; one compiled function per task, either mode."""
    return jax.jit(lambda p, sc: loop.rollout(task, p, sc, trace=True))


def trace_rollout(exp: Experiment, index: int, mode: str, params: loop.LoopParams | None = None):
    """Rollout `index` of `exp` in `mode` ('hybrid' | 'kinect_only'): (metrics, trace) as numpy."""
    n = len(exp.labels)
    if not 0 <= index < n:
        raise IndexError(f"rollout {index} is not in 0..{n - 1} ({exp.name} has {n} rollouts)")
    if mode not in MODES:
        raise ValueError(f"mode {mode!r} is not one of {', '.join(MODES)}")
    base = params or loop.default_params(exp.task.wc.config)
    p = loop.with_mode(base, mode)
    sc = jax.tree.map(lambda x: x[index], exp.scenarios)
    metrics, tr = _traced_rollout(exp.task)(p, sc)
    return {k: np.asarray(v) for k, v in dataclasses.asdict(metrics).items()}, jax.tree.map(np.asarray, tr)
