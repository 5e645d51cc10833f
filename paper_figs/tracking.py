"""Sec. 3.1 tracking accuracy: EtoH and EinH error distributions beside the paper's medians.

    python paper_figs/tracking.py [--runs DIR] [--out DIR]

Reads RUNS/tracking/tracking_errors.csv and summary.json (`hvs tracking --out RUNS/tracking`,
run here when missing) and writes OUT/tracking.png: histograms and cumulative distributions
of the per-detection error, with the paper's medians (EtoH 38 mm, EinH 18 mm) and ours.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import _common as C
import numpy as np
from _common import plt

import hvs_jax  # noqa: F401  (must precede any jax import)

NAME = "tracking"
SENSORS = {
    "etoh": ("EtoH", "4 Kinects, ball on the moving tooltip", C.ETOH),
    "einh": ("EinH", "stereo, static bulls-eye", C.EINH),
}


def inputs(runs: Path) -> tuple[Path, Path]:
    d = runs / "tracking"
    csv_path = C.ensure(d / "tracking_errors.csv", ["tracking", "--out", d])
    return csv_path, C.ensure(d / "summary.json", ["tracking", "--out", d])


def read_errors(path: Path) -> dict:
    """sensor -> (errors of the detected samples [mm], detection rate)."""
    err, n = {}, {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            s = row["sensor"]
            n[s] = n.get(s, 0) + 1
            if int(row["detected"]):
                err.setdefault(s, []).append(float(row["error_mm"]))
    return {s: (np.asarray(err.get(s, []), float), len(err.get(s, [])) / n[s]) for s in n}


def plot(errors: dict, summary: dict):
    C.style()
    fig, (ax_h, ax_c) = plt.subplots(1, 2, figsize=(12, 4.6))
    hi = max(np.percentile(e, 99) for e, _ in errors.values() if e.size)
    bins = np.linspace(0, hi, 60)
    top = 0.0
    for s, (name, what, color) in SENSORS.items():
        if s not in errors:
            continue
        e, rate = errors[s]
        ours = float(np.median(e)) if e.size else np.nan
        paper = summary.get(f"paper_{s}_median_mm")
        h, _, _ = ax_h.hist(
            e,
            bins=bins,
            density=True,
            color=color,
            alpha=0.45,
            label=f"{name} ({what}): {e.size} detections, {rate:.0%} detected",
        )
        top = max(top, h.max())
        ax_h.axvline(ours, color=color, lw=2, label=f"{name} median, ours: {ours:.1f} mm")
        if paper is not None:
            ax_h.axvline(paper, color=color, lw=2, ls="--", label=f"{name} median, paper: {paper:.0f} mm")
        xs = np.sort(e)
        ax_c.plot(xs, np.arange(1, xs.size + 1) / max(xs.size, 1), color=color, lw=2, label=f"{name}, ours")
        ax_c.plot([ours], [0.5], "o", color=color, ms=7)
        note = f"ours {ours:.1f} mm" + ("" if paper is None else f"\npaper {paper:.0f} mm")
        ax_c.annotate(note, (ours, 0.5), xytext=(8, -28), textcoords="offset points", color=color)
        if paper is not None:
            ax_c.plot(
                [paper],
                [0.5],
                marker="D",
                color=C.PAPER,
                ms=8,
                mfc="none",
                mew=2,
                ls="none",
                label=f"{name} median, paper ({paper:.0f} mm)",
            )
    ax_h.set_xlabel("error |estimate - true target centre| (mm)")
    ax_h.set_ylabel("probability density (1/mm)")
    ax_h.set_title("Per-detection error: solid = our median, dashed = paper's")
    ax_h.set_xlim(0, hi)
    ax_h.set_ylim(0, 1.75 * top)  # room for the legend above the histograms
    ax_h.legend(fontsize=8, loc="upper right", framealpha=1.0)
    ax_c.axhline(0.5, color="0.5", lw=1, ls=":")
    ax_c.set_xlim(0, hi)
    ax_c.set_ylim(0, 1)
    ax_c.set_xlabel("error (mm)")
    ax_c.set_ylabel("fraction of detections with error <= x")
    ax_c.set_title("Cumulative distribution; medians at 0.5")
    ax_c.legend(loc="lower right", fontsize=8)
    fig.suptitle(
        f"Sec. 3.1 tracking accuracy: {summary.get('rollouts', '?')} rollouts (each with its own "
        f"calibration errors), seed {summary.get('seed', '?')}",
        fontsize=12,
    )
    return fig


def main(argv=None) -> Path:
    args = C.parser(__doc__.splitlines()[0]).parse_args(argv)
    csv_path, summary_path = inputs(args.runs)
    return C.save(plot(read_errors(csv_path), C.read_json(summary_path)), args.out, NAME)


if __name__ == "__main__":
    main(sys.argv[1:])
