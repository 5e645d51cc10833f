"""Timeline of one ball-touching rollout (Sec. 3.2): distance, active sensor, alpha, segments.

    python paper_figs/timeline.py [--runs DIR] [--out DIR] [--waypoint I] [--mode hybrid|kinect_only]
                                  [--seed S] [--horizon-s T]

No `hvs` command writes a trace, so this script runs the rollout itself (`loop.rollout(...,
trace=True)` under jit, default config) and caches the trace in
RUNS/timeline/trace_<case>.npz; a rerun with the same flags only plots. Writes
OUT/timeline.png. alpha is not traced: it is recomputed from the trace by the rule of
Eq. 1 (hvs_jax.goal.discount), alpha, or 1 when |s - y| < near_m, at every plan.
"""

from __future__ import annotations

import sys
from pathlib import Path

import _common as C
import numpy as np
from _common import plt

import hvs_jax  # noqa: F401  (must precede any jax import)

NAME = "timeline"
DEFAULT_WAYPOINT = 15  # seed 0, Hybrid, before the 1 s planning cycle: EinH, EtoH, EinH from 6.6 s; touch at 9.1 s
TRACE_KEYS = (
    "tip_m",
    "target_m",
    "s_m",
    "mode",
    "distance_m",
    "boundary",
    "y_goal_m",
    "qpos",
    "etoh_m",
    "etoh_ok",
    "einh_m",
    "einh_ok",
)
EINH = 1  # hvs_jax.sensing.master.EINH
FLOOR_MM = 0.5  # log axis floor: a touch has distance 0


def cache_path(runs: Path, waypoint: int, mode: str, seed: int, horizon_s: float | None) -> Path:
    h = "default" if horizon_s is None else f"{horizon_s:g}s"
    return runs / "timeline" / f"trace_ball_wp{waypoint}_{mode}_seed{seed}_{h}.npz"


def simulate(waypoint: int, mode: str, seed: int, horizon_s: float | None) -> dict:
    """One traced ball rollout, as numpy: the trace keys plus what the plot needs to know."""
    from hvs_jax import config as config_lib
    from hvs_jax.experiments import servo

    cfg = config_lib.load()
    exp = servo.build("ball", cfg, seed=seed, horizon_s=horizon_s)
    if not 0 <= waypoint < len(exp.labels):
        raise SystemExit(f"--waypoint must be in [0, {len(exp.labels)}), got {waypoint}")
    print(f"simulating ball {exp.labels[waypoint]}, {mode}, {exp.task.n_ticks} ticks", file=sys.stderr, flush=True)
    metrics, tr = servo.trace_rollout(exp, waypoint, mode)
    out = {k: getattr(tr, k) for k in TRACE_KEYS}
    out.update(
        tick_s=cfg.sim.tick_s,
        alpha=cfg.goal.alpha,
        near_m=cfg.goal.near_m,
        planning=exp.task.planning,
        goal_tick=int(exp.scenarios.goal_tick[waypoint]),
        success=bool(metrics["success"]),
        time_to_goal_s=float(metrics["time_to_goal_s"]),
        label=exp.labels[waypoint],
        mode_name=mode,
        seed=seed,
        success_tol_m=exp.task.success_tol_m,
    )
    return out


def load_trace(path: Path) -> dict:
    with np.load(path) as z:
        return {k: (z[k].item() if z[k].ndim == 0 else z[k]) for k in z.files}


def inputs(runs: Path, waypoint=DEFAULT_WAYPOINT, mode="hybrid", seed=0, horizon_s=None) -> dict:
    """The cached trace, simulated and written first if missing."""
    path = cache_path(runs, waypoint, mode, seed, horizon_s)
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **simulate(waypoint, mode, seed, horizon_s))
    return load_trace(path)


def plan_ticks(tr: dict) -> np.ndarray:
    """Ticks at which the loop planned a segment (Eq. 1 -> Eq. 2), rebuilt from the trace.

    As hvs_jax.planner.segments.plan_step, in both planning modes: an estimate must exist
    (s_ok) and no planned segment may be waiting; a plan waits until its segment starts (a
    boundary), so the next plan is made on the tick after each boundary.
    """
    have = np.where(tr["mode"] == EINH, tr["einh_ok"], False) | tr["etoh_ok"]
    s_ok = np.logical_or.accumulate(have)
    ticks, waiting = [], False
    for j in range(len(s_ok)):
        now = s_ok[j] and not waiting
        if now:
            ticks.append(j)
        waiting = (waiting or now) and not tr["boundary"][j]
    return np.asarray(ticks, int)


def alpha_in_use(tr: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(plan ticks, |s - y| at each plan [m], alpha per tick: that of the running segment's plan)."""
    n = len(tr["boundary"])
    plans = plan_ticks(tr)
    # The plan of tick j starts from the previous segment's end y* (the trace's y_goal at j - 1).
    y_prev = np.concatenate([tr["tip_m"][:1], tr["y_goal_m"][:-1]])
    gap = np.linalg.norm(tr["s_m"][plans] - y_prev[plans], axis=-1)
    alpha_plan = np.where(gap < tr["near_m"], 1.0, tr["alpha"])
    alpha = np.full(n, np.nan)
    for b in np.flatnonzero(tr["boundary"]):
        k = np.searchsorted(plans, b, side="right") - 1  # the latest plan up to this boundary
        if k >= 0:
            alpha[b:] = alpha_plan[k]
    return plans, gap, alpha


def runs(mask: np.ndarray, tick_s: float) -> list[tuple[float, float]]:
    """(start s, length s) of each run of True ticks; tick i covers [i, i + 1) * tick_s."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return [(a * tick_s, (b - a) * tick_s) for a, b in zip(edges[::2], edges[1::2])]


def plot(tr: dict):
    C.style()
    n = len(tr["boundary"])
    t = np.arange(n) * tr["tick_s"]
    bounds = t[np.asarray(tr["boundary"], bool)]
    plans, gap, alpha = alpha_in_use(tr)
    err_mm = np.linalg.norm(tr["s_m"] - tr["target_m"], axis=-1) * 1e3
    fig, (ax_d, ax_m, ax_a) = plt.subplots(
        3, 1, figsize=(11, 8), sharex=True, gridspec_kw=dict(height_ratios=[3, 1, 1.2])
    )
    for ax in (ax_d, ax_m, ax_a):
        for k, b in enumerate(bounds):
            ax.axvline(b, color="0.6", lw=0.8, ls="-", zorder=0, label="segment boundary" if k == 0 else None)
        ax.axvline(
            tr["goal_tick"] * tr["tick_s"],
            color="k",
            lw=1.2,
            ls="--",
            zorder=0,
            label="target arrives and pauses" if ax is ax_d else None,
        )
        if tr["success"]:
            ax.axvline(
                tr["time_to_goal_s"],
                color=C.PAPER,
                lw=1.5,
                zorder=0,
                label=f"converged (time to goal) at {tr['time_to_goal_s']:.1f} s" if ax is ax_d else None,
            )
            ax.axvspan(
                tr["time_to_goal_s"],
                n * tr["tick_s"],
                color="0.5",
                alpha=0.12,
                lw=0,
                zorder=0,
                label="after convergence, the time to goal (the rollout runs on)" if ax is ax_d else None,
            )

    ax_d.plot(t, np.maximum(tr["distance_m"] * 1e3, FLOOR_MM), color="k", lw=2, label="tip to ball surface (true)")
    ax_d.plot(t, np.maximum(err_mm, FLOOR_MM), color="0.4", lw=1, label="estimate error |s - ball centre|")
    ax_d.plot(t[plans], np.maximum(gap * 1e3, FLOOR_MM), "s", color=C.OURS, ms=5, label="|s - y| at each plan (Eq. 1)")
    ax_d.axhline(
        tr["success_tol_m"] * 1e3,
        color=C.PAPER,
        lw=1,
        ls=":",
        label=f"success: within {tr['success_tol_m'] * 1e3:.0f} mm (Sec. 3.2)",
    )
    ax_d.axhline(tr["near_m"] * 1e3, color=C.OURS, lw=1, ls=":", label=f"alpha -> 1 below {tr['near_m'] * 1e2:.0f} cm")
    ax_d.set_yscale("log")
    ax_d.set_ylim(FLOOR_MM, None)
    ax_d.set_ylabel(f"distance (mm, log scale; 0 at {FLOOR_MM:g})")
    ax_d.set_title("Distance to the target, and the planner's |s - y| at each plan", fontsize=10)

    mode = np.asarray(tr["mode"]) == EINH
    for which, color, label in ((False, C.ETOH, "EtoH (Kinects) active"), (True, C.EINH, "EinH (stereo) active")):
        ax_m.broken_barh(runs(mode == which, tr["tick_s"]), (0, 1), color=color, alpha=0.55, label=label)
    ax_m.plot(t, np.where(tr["etoh_ok"], 1.25, np.nan), "|", color=C.ETOH, ms=6, label="EtoH detection available")
    ax_m.plot(t, np.where(tr["einh_ok"], 1.45, np.nan), "|", color=C.EINH, ms=6, label="EinH detection available")
    ax_m.set_ylim(0, 1.6)
    ax_m.set_yticks([0.5, 1.25, 1.45], ["Master", "EtoH det.", "EinH det."], fontsize=8)
    ax_m.grid(axis="y", visible=False)
    ax_m.set_ylabel("sensor")
    ax_m.set_title("Active sensor (Sec. 2.1, 5 cm hysteresis into EinH)", fontsize=10)

    ax_a.step(
        np.append(t, n * tr["tick_s"]),
        np.append(alpha, alpha[-1]),
        where="post",
        color=C.OURS,
        lw=2,
        label="alpha of the running segment",
    )
    ax_a.set_ylim(min(tr["alpha"], 1.0) - 0.15, 1.1)
    ax_a.set_yticks(sorted({round(float(tr["alpha"]), 2), 1.0}))
    ax_a.set_ylabel("alpha (Eq. 1)")
    ax_a.set_xlabel("simulated time (s)")
    ax_a.set_title(f"Discount in use: {tr['alpha']:g}, or 1 within {tr['near_m'] * 1e2:.0f} cm", fontsize=10)
    ax_a.set_xlim(0, t[-1] + tr["tick_s"])
    handles, labels = [], []
    for ax in (ax_d, ax_m, ax_a):
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="outside lower center", ncol=4, fontsize=8)
    mode_name = C.MODE_LABEL.get(str(tr["mode_name"]), str(tr["mode_name"]))
    verdict = verdict_of(tr)
    fig.suptitle(
        f"One ball-touching rollout (Sec. 3.2): {tr['label']}, {mode_name}, seed {tr['seed']}, "
        f"{tr['planning']} planning, {len(bounds)} segments\n{verdict}",
        fontsize=12,
    )
    return fig


def verdict_of(tr) -> str:
    """The title's outcome: when the tip first came within the tolerance of the ball's surface
    once the ball had arrived (the goal tick; on the plot's time axis), and the time to goal,
    later: the action's end at convergence (Sec. 2.3, "until convergence")."""
    d = np.asarray(tr["distance_m"])
    within = np.flatnonzero((d <= tr["success_tol_m"]) & (np.arange(d.size) >= tr["goal_tick"]))
    tol_mm = tr["success_tol_m"] * 1e3
    first = f"first within {tol_mm:.0f} mm at {within[0] * tr['tick_s']:.1f} s" if within.size else ""
    if not tr["success"]:
        return "no success" + (f" ({first})" if first else "")
    return (f"{first}, " if first else "") + f"converged (time to goal) at {tr['time_to_goal_s']:.1f} s"


def main(argv=None) -> Path:
    p = C.parser(__doc__.splitlines()[0])
    p.add_argument("--waypoint", type=int, default=DEFAULT_WAYPOINT, help="ball waypoint (rollout) index, 0-21")
    p.add_argument("--mode", choices=tuple(C.MODE_LABEL), default="hybrid")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--horizon-s", type=float, default=None, help="simulated seconds (default: the experiment's 25 s)")
    args = p.parse_args(argv)
    tr = inputs(args.runs, args.waypoint, args.mode, args.seed, args.horizon_s)
    return C.save(plot(tr), args.out, NAME)


if __name__ == "__main__":
    main(sys.argv[1:])
