"""What every servoing experiment's builder shares (Sec. 3.2-3.5): the ball's box and paths, the
start poses' IK, the `Setup` a builder is handed and the `Experiment` it returns.

The builders themselves, one module each (ball.py, bullseye.py, straw.py, hand.py, free.py,
moving.py), are registered by name in registry.py and run by `servo.build`; they call these
helpers rather than repeat them. Lengths in metres, times in seconds, arrays float32 unless said.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from hvs_jax import config as config_lib
from hvs_jax import loop
from hvs_jax import workcell as workcell_lib
from hvs_jax.planner import ik
from hvs_jax.sensing import sense

TOWARD_OPERATOR = np.array(workcell_lib.TOWARD_OPERATOR, np.float32)
DOWN = np.array(workcell_lib.DOWN, np.float32)
MOVE_SPEED_M_S = 0.10  # experiment.target_speed_m_s's default: ~10 cm/s (paper Sec. 3.1; assumed elsewhere)
MOVING_POINTS = 12  # assumed: random points each moving-target path passes through (a spline)
MOVING_START_GAP_M = 0.3  # assumed: the moving target's path starts at least this far from the tip
IDENTITY_QUAT = np.array(workcell_lib.IDENTITY_QUAT, np.float32)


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


def moving_path(
    start_m, end_m, n_ticks: int, tick_s: float, speed_m_s: float = MOVE_SPEED_M_S, hold_ticks: int = 0
) -> np.ndarray:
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


def smooth_path(
    rng: np.random.Generator, start_m, n_ticks: int, tick_s: float, speed_m_s: float, lo_m, hi_m
) -> np.ndarray:
    """(n_ticks, 3): a target carried from start_m at a constant speed_m_s along the Catmull-Rom spline
    through MOVING_POINTS points drawn uniformly in the box [lo_m, hi_m] (clipped to it), pausing at
    its end if the horizon outlasts it; speed 0 holds start_m (assumed: the moving experiment's paths)."""
    lo, hi = np.asarray(lo_m, np.float64), np.asarray(hi_m, np.float64)
    pts = np.concatenate([np.asarray(start_m, np.float64)[None], rng.uniform(lo, hi, (MOVING_POINTS - 1, 3))])
    line = np.clip(catmull_rom(pts), lo, hi)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    s = np.minimum(np.arange(n_ticks) * tick_s * speed_m_s, arc[-1])
    return np.stack([np.interp(s, arc, line[:, k]) for k in range(3)], axis=1).astype(np.float32)


def through_points(points_m, n_ticks: int, tick_s: float, speed_m_s: float) -> np.ndarray:
    """(n_ticks, 3): a target leaving points_m[0] at tick 0 and carried at a constant speed_m_s,
    never pausing, along the Catmull-Rom spline through points_m (P, 3) in order and round again
    (the closed tour, as many times as the horizon needs); speed 0 holds points_m[0]."""
    P = np.asarray(points_m, np.float64)
    laps = 1 + int(n_ticks * tick_s * speed_m_s / max(np.linalg.norm(np.diff(P, axis=0), axis=1).sum(), 1e-9))
    line = catmull_rom(np.concatenate([np.tile(P, (laps + 1, 1)), P[:1]]))
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    s = np.arange(n_ticks) * tick_s * speed_m_s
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


def _ik_starts(wc, tips_m, axes, q_seed) -> np.ndarray:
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


def arrival_tick(path_m: np.ndarray) -> int:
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


IKStarts = Callable[[workcell_lib.Workcell, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""(wc, tips_m (N, 3), axes (N, 3), q_seed (6,)) -> joints (N, 6): `_ik_starts`, or a stand-in."""


@dataclass(frozen=True)
class Setup:
    """What a builder is handed: the config resolved as `servo.build` resolves it, the workcell
    with the builder's registered tool, and this build's random draws. Builders use `task` and
    `experiment` to finish, so every experiment ends the same way."""

    name: str  # the registered experiment name
    cfg: config_lib.Config  # the whole config (cfg.experiment.ball_order, ...)
    wc: workcell_lib.Workcell  # loaded with the registered tool (touch | straw | gripper)
    n_ticks: int  # ticks per rollout: the horizon (s) / sim.tick_s
    tick_s: float  # sim.tick_s
    speed_m_s: float  # experiment.target_speed_m_s: how fast carried targets move
    rng: np.random.Generator  # from the build's seed; draw in a fixed order
    key: jax.Array  # PRNGKey(seed): split into one key per rollout by `experiment`
    repeats: int  # rollouts per protocol case
    execution: str  # planner.execution, or the build's override
    planning: str  # planner.planning, or the build's override
    ik_starts: IKStarts  # the start-pose solver (servo._ik_starts at build time)

    def task(self, target: str, **protocol) -> loop.Task:
        """The loop Task on this workcell sensing `target` (sense.sensing_setup: ball | bullseye |
        face | hand) for n_ticks; `protocol`: the Task's other fields (criterion, approach, ...)."""
        return loop.Task(
            wc=self.wc,
            sensing=sense.sensing_setup(self.wc, target),
            n_ticks=self.n_ticks,
            execution=self.execution,
            planning=self.planning,
            **protocol,
        )

    def experiment(
        self,
        task: loop.Task,
        tips_m,
        axis: np.ndarray,
        paths_m: Sequence[np.ndarray],
        labels: Sequence[str],
        *,
        count_from_arrival: bool,
        repeats: int | None = None,
        quat: np.ndarray = IDENTITY_QUAT,
    ) -> Experiment:
        """The Experiment of C cases, each run `repeats` times (None: self.repeats), case-major.

        tips_m (C, 3): where each case's tool tip starts, the tool along `axis` (3,) (solved by
        ik_starts from the home pose); paths_m: C target paths (n_ticks, 3); labels: C strings;
        count_from_arrival: success counts from the tick the target stops (`arrival_tick`),
        else from tick 0; quat (4,): the target's orientation (w, x, y, z), every tick.
        """
        tips_m = np.asarray(tips_m)
        q0 = self.ik_starts(self.wc, tips_m, np.tile(axis, (len(tips_m), 1)), self.wc.home_q)
        r = self.repeats if repeats is None else repeats
        q0 = np.repeat(np.asarray(q0), r, axis=0)
        paths = np.repeat(np.stack(paths_m), r, axis=0)
        labels = [lab for lab in labels for _ in range(r)]
        sc = _scenarios(q0, paths, quat, self.key, count_from_arrival)
        return Experiment(name=self.name, task=task, scenarios=sc, labels=labels)


def touch_ball(
    s: Setup,
    starts_m,
    paths_m: Sequence[np.ndarray],
    labels: Sequence[str],
    *,
    count_from_arrival: bool = True,
    action_end: str | None = None,
    repeats: int | None = None,
) -> Experiment:
    """The ball experiments' shared end (ball, free, moving): the tip starts touching a ball at each
    of starts_m (C, 3) (the previous action converged there), the tool towards the operator; the
    ball sensed and touched (Sec. 3.2's 5 mm). action_end: the Task's (None: experiment.action_end)."""
    task = s.task("ball", criterion="touch", action_end=action_end)
    return s.experiment(
        task, starts_m, TOWARD_OPERATOR, paths_m, labels, count_from_arrival=count_from_arrival, repeats=repeats
    )


def still_targets(
    s: Setup, targets_m: np.ndarray, offsets_m: np.ndarray, word: str, aim_m: np.ndarray | None = None
) -> tuple[np.ndarray, list[np.ndarray], list[str]]:
    """Every static target (T, 3) with every start offset (S, 3), target-major: the T * S start
    tips (target [+ aim_m (3,), the point the tool aims at on it] + offset), the paths holding each
    target for n_ticks, and labels "{word} t start s"."""
    T, S = len(targets_m), len(offsets_m)
    at = np.repeat(targets_m, S, axis=0)
    tips = (at if aim_m is None else at + aim_m) + np.tile(offsets_m, (T, 1))
    paths = [np.repeat(t[None], s.n_ticks, axis=0) for t in at]
    labels = [f"{word} {i // S} start {i % S}" for i in range(T * S)]
    return tips, paths, labels
