"""The paper's servoing experiments (Sec. 3.2-3.5) and free motion, as batches of rollouts.

Each experiment builds, on the host, a static `loop.Task` and a batch of `loop.Scenario`
(start pose, target path, key); `run` executes Hybrid and Kinect-only in one jitted,
vmapped call (the mode is a traced parameter) and returns per-rollout metrics.

`build(name, ...)` resolves the config and dispatches to the builder registered under `name`
(registry.py; one module per experiment: ball.py, bullseye.py, straw.py, hand.py, free.py,
moving.py). What the builders share (waypoints, paths, start-pose IK, `Experiment`) is in
common.py and re-exported here under its old names. Protocol choices the paper leaves open are
marked "assumed" in the builders.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np

from hvs_jax import config as config_lib
from hvs_jax import loop
from hvs_jax import workcell as workcell_lib
from hvs_jax.experiments import registry
from hvs_jax.experiments.common import (  # noqa: F401  (re-exported: servo's names before the registry)
    _STARTS,
    _STARTS_MAX,
    DOWN,
    IDENTITY_QUAT,
    MOVE_SPEED_M_S,
    MOVING_POINTS,
    MOVING_START_GAP_M,
    TOWARD_OPERATOR,
    Experiment,
    Setup,
    _cfg_with,
    _ik_key,
    _ik_starts,
    _scenarios,
    _solve_starts,
    arrival_tick,
    ball_waypoints,
    catmull_rom,
    moving_path,
    random_starts,
    smooth_path,
)

MODES = ("hybrid", "kinect_only")
PAPER_EXPERIMENTS = ("ball", "bullseye", "straw", "hand", "free")  # Table 1 and Sec. 3.4-3.5 (and free motion)
# Every registered experiment, in registry order (the package's import registers them all first):
# PAPER_EXPERIMENTS, then moving, moving_hand and drifting_head (beyond the paper: targets that never stop).
EXPERIMENTS = registry.names()
_NOT_REPORTED = dict(success_rate=None, time_to_goal_s=None, iterations=None, accuracy_mm=None)
# Paper Table 1 and Sec. 3.4-3.5 (None: not reported), (experiment, mode) -> row, from each
# experiment's registration (its module's PAPER).
PAPER = {(e, m): dict(registry.builder(e).paper.get(m, _NOT_REPORTED)) for e in EXPERIMENTS for m in MODES}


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
    """Build experiment `name` (one of EXPERIMENTS: 'ball', 'bullseye', 'straw', 'hand', 'free',
    'moving'; ValueError otherwise) with `repeats` rollouts per protocol case, its random draws
    from `seed`. None: from cfg (default Config()): horizon_s (s) from experiment.horizon_s, else
    the experiment's registered default; execution and planning from [planner].

    The builder registered under `name` (registry.py) is handed a `Setup`: the workcell with its
    registered tool, the horizon in ticks, target_speed_m_s, the seed's numpy generator and JAX
    key. See each builder for its protocol: the ball's actions start as
    cfg.experiment.ball_order says ('tour' or 'random'); each action ends when servoing has
    converged (experiment.action_end, metrics.measure); the bulls-eye's accuracy is where the
    tip rests then and the hand's delivery one release at the end of the final approach
    (metrics.release_step).

    Cached: the same arguments give the same (frozen) Experiment, so a build is paid once per
    process; its start poses (an op-by-op IK, 2-4 s on 2 cores) are shared further, by every
    build on the same arm kinematics (`_ik_starts`, looked up here at each build).
    """
    b = registry.builder(name)
    cfg = cfg or config_lib.Config()
    tick = cfg.sim.tick_s
    horizon_s = horizon_s or cfg.experiment.horizon_s or b.horizon_s
    setup = Setup(
        name=name,
        cfg=cfg,
        wc=workcell_lib.load(_cfg_with(cfg, b.tool)),
        n_ticks=int(round(horizon_s / tick)),
        tick_s=tick,
        speed_m_s=cfg.experiment.target_speed_m_s,
        rng=np.random.default_rng(seed),
        key=jax.random.PRNGKey(seed),
        repeats=repeats,
        execution=execution or cfg.planner.execution,
        planning=planning or cfg.planner.planning,
        ik_starts=_ik_starts,
    )
    return b(setup)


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
