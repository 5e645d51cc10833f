"""Tuning by gradient: the surrogate objective against optax step, beside the grid's best.

    python paper_figs/tuning.py [--runs DIR] [--out DIR] [--tune FILE]

Reads RUNS/tune/history.csv and summary.json (`hvs tune FILE --out RUNS/tune`, run here when
missing; FILE defaults to sweeps/tune_alpha_hysteresis.toml) and writes OUT/tuning.png: the
estimator's objective per step (the relaxed surrogate for pathwise, the hard objective for
smoothed and blend) with the grid's best marked, each tuned parameter's path
from its default, and the held-out success rates (hard loop) of the tuned, default and
grid-best settings with 95% intervals.

history.csv: step, objective, rollouts, grad_norm, grad_std, weight, then one column per tuned
parameter (dotted config key).
summary.json: params, tuned, defaults, grid_best ({key: value, "objective": x} or null),
held_out ([{setting, success_rate, ci95_lo, ci95_hi, rollouts}]).
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import _common as C
import numpy as np
from _common import plt

import hvs_jax  # noqa: F401  (must precede any jax import)

NAME = "tuning"
DEFAULT_TUNE = C.SWEEPS / "tune_alpha_hysteresis.toml"
SETTING = {
    "tuned": ("tuned (optax)", C.OURS),
    "defaults": ("defaults (config)", "0.45"),
    "grid_best": ("grid best", C.PAPER),
}


def inputs(runs: Path, tune: Path = DEFAULT_TUNE) -> tuple[Path, Path]:
    d = runs / "tune"
    history = C.ensure(d / "history.csv", ["tune", tune, "--out", d])
    return history, C.ensure(d / "summary.json", ["tune", tune, "--out", d])


def read_history(path: Path) -> dict:
    """Column name -> numpy array."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise SystemExit(f"{path} has no rows")
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def plot(history: dict, summary: dict):
    params = list(summary.get("params") or [k for k in history if k not in ("step", "objective")])
    C.style()
    fig = plt.figure(figsize=(14, 5.2))
    gs = fig.add_gridspec(max(len(params), 1), 3, width_ratios=[1.3, 1, 1])
    ax_o = fig.add_subplot(gs[:, 0])
    step, obj = history["step"], history["objective"]
    ax_o.plot(step, obj, color=C.OURS, lw=2, label="tuned run")
    k = len(obj) - 1  # the tuned setting is the last iterate (hvs_jax/tune.py)
    ax_o.plot(step[k], obj[k], "o", color=C.OURS, ms=7, label=f"tuned (last step): {obj[k]:.4g}")
    gb = summary.get("grid_best")
    if gb and gb.get("objective") is not None:
        where = ", ".join(f"{p} {gb[p]:g}" for p in params if p in gb)
        ax_o.axhline(
            gb["objective"], color=C.PAPER, ls="--", lw=1.5, label=f"grid best: {gb['objective']:.4g} ({where})"
        )
    ax_o.set_xlabel("optax step")
    est = summary.get("estimator", "pathwise")
    kind = "surrogate (relaxed loop)" if est == "pathwise" else "hard objective at u +- sigma eps"
    ax_o.set_ylabel(f"{kind} (lower is better)")
    ax_o.set_title(f"Objective per step, {est} estimator")
    ax_o.legend(fontsize=8)

    for i, p in enumerate(params):
        ax = fig.add_subplot(gs[i, 1])
        short, _, f, unit = C.param_info(p)
        u = f" {unit}" if unit else ""
        ax.plot(step, history[p] * f, color=C.OURS, lw=2)
        d = (summary.get("defaults") or {}).get(p)
        if d is not None:
            ax.axhline(d * f, color="0.45", ls=":", lw=1.5, label=f"default {d * f:g}{u}")
        if gb and p in gb:
            ax.axhline(gb[p] * f, color=C.PAPER, ls="--", lw=1.5, label=f"grid best {gb[p] * f:g}{u}")
        t = (summary.get("tuned") or {}).get(p)
        ax.set_title(f"{p}" + (f": tuned {t * f:.3g}{u}" if t is not None else ""), fontsize=9)
        ax.set_ylabel(f"{short} ({unit})" if unit else short)
        ax.legend(fontsize=7, loc="best")
        if i == len(params) - 1:
            ax.set_xlabel("optax step")
        else:
            ax.tick_params(labelbottom=False)

    ax_h = fig.add_subplot(gs[:, 2])
    held = summary.get("held_out") or []
    for j, h in enumerate(held):
        color = SETTING.get(h["setting"], (h["setting"], "0.3"))[1]
        v = h["success_rate"]
        ax_h.bar(
            j, v, 0.6, color=color, yerr=[[v - h["ci95_lo"]], [h["ci95_hi"] - v]], capsize=5, error_kw=dict(lw=1.2)
        )
        ax_h.annotate(
            f"{v:.2f}\n[{h['ci95_lo']:.2f}, {h['ci95_hi']:.2f}]",
            (j, h["ci95_hi"]),
            ha="center",
            va="bottom",
            fontsize=8,
            xytext=(0, 3),
            textcoords="offset points",
        )
    ax_h.set_xticks(
        range(len(held)), [f"{SETTING.get(h['setting'], (h['setting'],))[0]}\nn = {h['rollouts']}" for h in held]
    )
    ax_h.set_ylim(0, 1.2)
    ax_h.set_yticks(np.linspace(0, 1, 6))
    ax_h.set_ylabel("held-out success rate (hard loop)")
    ax_h.set_title("Held-out success, Wilson 95% interval")
    ax_h.grid(axis="x", visible=False)
    if not held:
        ax_h.text(0.5, 0.5, "no held-out evaluation", ha="center", transform=ax_h.transAxes)
    fig.suptitle(
        f"Gradient tuning of {', '.join(params)}: {len(step) - 1} optax steps ({est} estimator), "
        "checked on held-out hard rollouts",
        fontsize=12,
    )
    return fig


def main(argv=None) -> Path:
    p = C.parser(__doc__.splitlines()[0])
    p.add_argument("--tune", type=Path, default=DEFAULT_TUNE, help="the tune file (default: %(default)s)")
    args = p.parse_args(argv)
    history, summary = inputs(args.runs, args.tune)
    return C.save(plot(read_history(history), C.read_json(summary)), args.out, NAME)


if __name__ == "__main__":
    main(sys.argv[1:])
