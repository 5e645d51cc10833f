"""Table 1 (and Sec. 3.4-3.5) beside the paper: ours vs the paper per scenario and mode.

    python paper_figs/table1.py [--runs DIR] [--out DIR]

Reads RUNS/table1/summary.json (`hvs table1 --out RUNS/table1`, run here when missing) and
writes OUT/table1.png: success rates with Wilson 95% intervals, the bulls-eye accuracy, and
the medians of time to goal and iterations, each beside the paper's number where it gives one.
"""

from __future__ import annotations

import sys
from pathlib import Path

import _common as C
import numpy as np
from _common import plt

import hvs_jax  # noqa: F401  (must precede any jax import)

NAME = "table1"
WIDTH = 0.2  # bar width, in scenario slots
MODES = ("hybrid", "kinect_only")
SCENARIO_LABEL = {
    "ball": "ball\n(Sec. 3.2)",
    "bullseye": "bulls-eye\n(Sec. 3.3)",
    "straw": "straw\n(Sec. 3.4)",
    "hand": "hand\n(Sec. 3.5)",
    "free": "free motion\n(ours only)",
}


def inputs(runs: Path) -> Path:
    d = runs / "table1"
    return C.ensure(d / "summary.json", ["table1", "--out", d])


def _bars(ax, rows, scenarios, metric, ci=False, digits=2):
    """Per scenario: ours and the paper's bar for each mode; 'n/r' where the paper reports none."""
    x = np.arange(len(scenarios))
    by = {(r["scenario"], r["mode"]): r for r in rows}
    for k, mode in enumerate(MODES):
        off_ours, off_paper = (2 * k - 1.5) * WIDTH, (2 * k - 0.5) * WIDTH
        ours = [by.get((s, mode), {}).get(metric) for s in scenarios]
        paper = [by.get((s, mode), {}).get(f"paper_{metric}") for s in scenarios]
        vals = np.array([np.nan if v is None else v for v in ours], float)
        kw = {}
        if ci:
            lo = np.array([by[(s, mode)]["success_ci95_lo"] for s in scenarios])
            hi = np.array([by[(s, mode)]["success_ci95_hi"] for s in scenarios])
            kw = dict(yerr=np.stack([vals - lo, hi - vals]), capsize=3, error_kw=dict(lw=1, ecolor="k"))
        color = C.MODE_COLOR[mode]
        ax.bar(x + off_ours, vals, WIDTH, color=color, label=f"{C.MODE_LABEL[mode]}, ours", **kw)
        pv = np.array([np.nan if v is None else v for v in paper], float)
        ax.bar(
            x + off_paper,
            pv,
            WIDTH,
            color="white",
            edgecolor=color,
            hatch="///",
            lw=1.2,
            label=f"{C.MODE_LABEL[mode]}, paper",
        )
        top = ax.get_ylim()[1] if not ci else 1.0
        for xi, v, p in zip(x, vals, pv):
            if np.isfinite(v) and not ci:
                ax.annotate(f"{v:.{digits}f}", (xi + off_ours, v), ha="center", va="bottom", fontsize=7)
            if np.isfinite(p):
                ax.annotate(f"{p:.{digits}f}", (xi + off_paper, p), ha="center", va="bottom", fontsize=7)
            else:
                ax.annotate("n/r", (xi + off_paper, 0.01 * top), ha="center", va="bottom", fontsize=7, color="0.4")
    ax.set_xticks(x, [SCENARIO_LABEL.get(s, s) for s in scenarios])
    ax.grid(axis="x", visible=False)


def plot(summary: dict):
    """The figure from table1's summary.json."""
    rows = summary["rows"]
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    C.style()
    fig, axes = plt.subplots(2, 2, figsize=(12, 8.2))
    ax = axes[0, 0]
    _bars(ax, rows, scenarios, "success_rate", ci=True)
    ax.set_ylim(0, 1.28)
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.set_ylabel("success rate (fraction of rollouts)")
    ax.set_title("Success rate: ours with Wilson 95% interval, paper hatched")
    ax.legend(ncol=4, loc="upper center", fontsize=8, framealpha=0.9, columnspacing=1.0, handlelength=1.5)

    ax = axes[0, 1]
    acc_sc = [s for s in scenarios if s == "bullseye"] or scenarios[:1]
    _bars(ax, rows, acc_sc, "accuracy_mm", digits=1)
    ax.set_ylabel("distance to disc centre at rest (mm)")
    ax.set_title("Bulls-eye accuracy (median over reached discs)")
    ax.set_xlim(-1.0, 1.0)
    ax.margins(y=0.15)

    for ax, metric, unit, title, digits in (
        (axes[1, 0], "time_to_goal_s", "time to goal (s)", "Time to goal (median over successes)", 1),
        (axes[1, 1], "iterations", "iterations (planned segments)", "Iterations (median over successes)", 0),
    ):
        _bars(ax, rows, scenarios, metric, digits=digits)
        ax.set_ylabel(unit)
        ax.set_title(title)
        ax.margins(y=0.12)
    n = ", ".join(f"{s} {next(r['rollouts'] for r in rows if r['scenario'] == s)}" for s in scenarios)
    fig.suptitle(
        f"Table 1 and Sec. 3.4-3.5: simulation (seed {summary.get('seed', '?')}) beside the paper\n"
        f"rollouts per mode: {n}; n/r = not reported by the paper",
        fontsize=12,
    )
    return fig


def main(argv=None) -> Path:
    args = C.parser(__doc__.splitlines()[0]).parse_args(argv)
    return C.save(plot(C.read_json(inputs(args.runs))), args.out, NAME)


if __name__ == "__main__":
    main(sys.argv[1:])
