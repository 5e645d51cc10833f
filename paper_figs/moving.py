"""The moving-target benchmarks (beyond the paper): success and time against the target's speed,
one line per controller, for the moving ball, the hand that never pauses and the drifting head.

    python paper_figs/moving.py [--runs DIR] [--out DIR]

Reads RUNS/sweep_NAME/results.csv for the sweeps of BENCHMARKS (`hvs sweep sweeps/NAME.toml
--out RUNS/sweep_NAME`, run here when missing: ~25 min together on 2 cores) and writes
OUT/moving.png: a row per benchmark, success with Wilson 95% intervals on the left and the
median time to goal of the successes on the right, against the speed. A controller is named by
the keys its sweep's [[cases]] set (`controller`).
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
SPEED = "experiment.target_speed_m_s"
# sweep -> (title, what success is, what the time counts to)
BENCHMARKS = {
    "moving_ball": ("the ball, carried without pause", "touch within 5 mm", "first touch"),
    "moving_hand": ("delivery to a hand that never pauses", "item on the palm", "release"),
    "drifting_head": ("straw to a drifting face", "straw in the mouth", "convergence"),
}
# controller -> (colour, line style, label)
STYLE = {
    "stop_and_go": ("#d62728", "-", "stop-and-go (the paper's arm)"),
    "parallel": ("#ff7f0e", "-", "parallel (Fig. 3)"),
    "velocity": ("#1f77b4", "--", "velocity law"),
    "velocity_still": ("#9467bd", ":", "velocity law, released at rest"),
    "velocity_predicted": ("#1f77b4", "-", "velocity law, predicted"),
    "moving_fast": ("#2ca02c", "-", "configs/moving_fast.toml (led 0.2 s)"),
}


def controller(row: dict) -> str:
    """The STYLE key of a results.csv row's controller, from the keys its case sets."""
    plan = row["planner.planning"].strip('"')
    if plan != "velocity":
        return plan
    if float(row.get("planner.velocity_lead_s") or 0.0) > 0:
        return "moving_fast"
    if row.get("master.prediction", "off").strip('"') != "off":
        return "velocity_predicted"
    return "velocity_still" if row.get("planner.velocity_converged", "").strip('"') == "still" else "velocity"


def table(results: Path) -> dict:
    """{controller: {speed: (successes, rollouts, median time to goal s of the successes or nan)}}."""
    cells = defaultdict(list)
    with open(results, newline="") as f:
        for row in csv.DictReader(f):
            ok = row["success"] == "1" and row.get("failed", "0") != "1"
            cells[(controller(row), float(row[SPEED]))].append((ok, float(row["time_to_goal_s"] or "nan")))
    out = defaultdict(dict)
    for (ctl, speed), rs in cells.items():
        times = [t for ok, t in rs if ok]
        out[ctl][speed] = (len(times), len(rs), float(np.median(times)) if times else float("nan"))
    return dict(out)


def inputs(runs: Path) -> dict:
    """{sweep name: its results.csv}, each run when missing."""
    out = {}
    for name in BENCHMARKS:
        d = runs / f"sweep_{name}"
        out[name] = C.ensure(d / "results.csv", ["sweep", C.SWEEPS / f"{name}.toml", "--out", d])
    return out


def plot(tabs: dict):
    C.style()
    fig, axes = plt.subplots(len(tabs), 2, figsize=(12, 3.6 * len(tabs)), squeeze=False)
    for (name, tab), (ax_s, ax_t) in zip(tabs.items(), axes):
        title, success, until = BENCHMARKS[name]
        for ctl, (color, ls, label) in STYLE.items():
            cell = tab.get(ctl)
            if not cell:
                continue
            speeds = sorted(cell)
            k, n, t = (np.array([cell[s][i] for s in speeds], float) for i in range(3))
            lo, hi = np.array([stats.wilson(int(a), int(b)) for a, b in zip(k, n)]).T
            x = np.array(speeds) * 100
            ax_s.plot(x, k / n, ls=ls, color=color, marker="o", label=label)
            ax_s.fill_between(x, lo, hi, color=color, alpha=0.08)
            ax_t.plot(x, t, ls=ls, color=color, marker="o", label=label)
        n_per = next(iter(next(iter(tab.values())).values()))[1]
        ax_s.set(xlabel="target speed (cm/s)", ylabel=f"success ({success})", ylim=(-0.02, 1.02))
        ax_s.set_title(f"{title}: {n_per} rollouts a point", fontsize=10)
        ax_t.set(xlabel="target speed (cm/s)", ylabel=f"median time to {until} (s), successes", xlim=ax_s.get_xlim())
        ax_s.legend(fontsize=7, loc="lower left")
    fig.suptitle("Moving targets (beyond the paper): Hybrid, MJX physics", y=1.0)
    fig.tight_layout()
    return fig


def main(argv=None) -> Path:
    args = C.parser(__doc__.splitlines()[0]).parse_args(argv)
    fig = plot({name: table(path) for name, path in inputs(args.runs).items()})
    return C.save(fig, args.out, NAME)


if __name__ == "__main__":
    print(main(sys.argv[1:]))
