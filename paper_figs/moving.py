"""The moving target (beyond the paper): success and time to the first touch against the target's speed,
one line per planning mode and prediction (configs/moving.toml, sweeps/moving_speed.toml).

    python paper_figs/moving.py [--runs DIR] [--out DIR]

Reads RUNS/sweep_moving_speed/results.csv (`hvs sweep sweeps/moving_speed.toml --out
RUNS/sweep_moving_speed`, run here when missing, ~20 min on 2 cores) and writes OUT/moving.png:
success rate with Wilson 95% intervals, and the median time to the first touch over the
successful actions, against the target speed.
"""

from __future__ import annotations

import csv
import sys
from collections import defaultdict
from pathlib import Path

import _common as C
import numpy as np
from _common import plt

import hvs_jax  # noqa: F401  (must precede any jax import)
from hvs_jax import stats

NAME = "moving"
SWEEP = C.SWEEPS / "moving_speed.toml"
SPEED, PLANNING, PREDICTION = "experiment.target_speed_m_s", "planner.planning", "master.prediction"
PLANNING_STYLE = {  # colour per planning mode
    "stop_and_go": ("#d62728", "stop-and-go (the paper's arm)"),
    "parallel": ("#ff7f0e", "parallel (Fig. 3)"),
    "velocity": ("#1f77b4", "velocity law"),
}
PREDICTION_STYLE = {"off": ("--", "last estimate"), "constant_velocity": ("-", "predicted")}


def inputs(runs: Path) -> Path:
    d = runs / f"sweep_{SWEEP.stem}"
    return C.ensure(d / "results.csv", ["sweep", SWEEP, "--out", d])


def table(results: Path) -> dict:
    """{(planning, prediction): {speed: (successes, rollouts, median time to goal s or nan)}} from results.csv."""
    cells = defaultdict(list)
    with open(results, newline="") as f:
        for row in csv.DictReader(f):
            key = (row[PLANNING].strip('"'), row[PREDICTION].strip('"'), float(row[SPEED]))
            cells[key].append((row["success"] == "1", float(row["time_to_goal_s"] or "nan")))
    out = defaultdict(dict)
    for (plan, pred, speed), rs in cells.items():
        ok = [t for s, t in rs if s]
        out[(plan, pred)][speed] = (len(ok), len(rs), float(np.median(ok)) if ok else float("nan"))
    return out


def plot(tab: dict):
    C.style()
    fig, (ax_s, ax_t) = plt.subplots(1, 2, figsize=(12, 4.8))
    for plan, (color, plan_label) in PLANNING_STYLE.items():
        for pred, (ls, pred_label) in PREDICTION_STYLE.items():
            cell = tab.get((plan, pred))
            if not cell:
                continue
            speeds = sorted(cell)
            k, n, t = (np.array([cell[s][i] for s in speeds], float) for i in range(3))
            lo, hi = np.array([stats.wilson(int(a), int(b)) for a, b in zip(k, n)]).T
            x = np.array(speeds) * 100
            label = f"{plan_label}, {pred_label}"
            ax_s.plot(x, k / n, ls=ls, color=color, marker="o", label=label)
            ax_s.fill_between(x, lo, hi, color=color, alpha=0.08 if ls == "-" else 0.04)
            ax_t.plot(x, t, ls=ls, color=color, marker="o", label=label)
    ax_s.set(xlabel="target speed (cm/s)", ylabel="success rate (touch within 5 mm)", ylim=(0, 1.02))
    ax_t.set(xlabel="target speed (cm/s)", ylabel="median time to first touch (s), successes")
    ax_s.legend(fontsize=8, loc="lower left")
    n_per = next(iter(next(iter(tab.values())).values()))[1]
    fig.suptitle(f"Moving target (beyond the paper): Hybrid, {n_per} actions per point, MJX physics")
    return fig


def main(argv=None) -> Path:
    args = C.parser(__doc__.splitlines()[0]).parse_args(argv)
    fig = plot(table(inputs(args.runs)))
    return C.save(fig, args.out, NAME)


if __name__ == "__main__":
    print(main(sys.argv[1:]))
