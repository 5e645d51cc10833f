"""Gradient estimators for tuning: bias and spread per rollout budget, tuning curves, held-out success.

    python paper_figs/estimators.py [--runs DIR] [--out DIR]

Reads RUNS/estimators/NAME/estimators.json for NAME in alpha_hysteresis and weights
(`python -m benchmarks.estimators sweeps/tune_NAME.toml --out RUNS/estimators/NAME`, run here
when missing) and writes OUT/estimators.png, one row per parameter set:

- bias ||E g - grad F_sigma|| (solid) and standard deviation (dashed) of the pathwise, smoothed
  and blended estimators against the rollout budget of one estimate, at the defaults;
- each estimator's tuning curve: its estimate of the objective against the rollouts used, with
  the grid's best (hard objective on the training seeds) and the grid's rollout count;
- held-out hard success of each estimator's tuned setting, the defaults and the grid's best,
  with Wilson 95% intervals (the grid best's interval shaded).

estimators.json (benchmarks/estimators.py): budgets [{budget, pathwise|smoothed|blend: {bias,
std}}], tuning {curves {estimator: [{rollouts, objective}]}, grid {rollouts, best
{hard_objective}}, held_out {setting: {success_rate, ci95_lo, ci95_hi, rollouts}}}.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import _common as C
import numpy as np
from _common import plt

import hvs_jax  # noqa: F401  (must precede any jax import)

NAME = "estimators"
STUDIES = {
    "alpha_hysteresis": ("alpha x hysteresis", C.SWEEPS / "tune_alpha_hysteresis.toml"),
    "weights": ("W1 / W2 / C (Eq. 2)", C.SWEEPS / "tune_weights.toml"),
}
ESTIMATOR = {
    "pathwise": ("pathwise (relaxed loop, its surrogate)", "#9467bd"),
    "smoothed": ("smoothed (hard loop)", C.OURS),
    "blend": ("blend", "#2ca02c"),
    "defaults": ("defaults (paper)", "0.45"),
    "grid_best": ("grid best", C.PAPER),
}


def study_run(args: list) -> None:
    """Make a missing estimators.json by running the study (`python -m benchmarks.estimators`,
    from the checkout's root: benchmarks/ is not on this script's path)."""
    cmd = [sys.executable, "-m", "benchmarks.estimators", *map(str, args)]
    print(f"running: python -m benchmarks.estimators {' '.join(cmd[3:])}", file=sys.stderr, flush=True)
    if subprocess.run(cmd, cwd=C.ROOT).returncode != 0:
        raise SystemExit("benchmarks.estimators failed")


def inputs(runs: Path) -> dict:
    out = {}
    for name, (_, tune_file) in STUDIES.items():
        path = runs / "estimators" / name / "estimators.json"
        if not path.exists():
            study_run([tune_file, "--out", path.parent])
        out[name] = C.read_json(path)
    return out


def _budgets(ax, study: dict) -> None:
    rows = study.get("budgets") or []
    b = np.array([r["budget"] for r in rows])
    for est in ("pathwise", "smoothed", "blend"):
        if not rows or est not in rows[0]:
            continue
        label, color = ESTIMATOR[est]
        ax.plot(b, [r[est]["bias"] for r in rows], "-o", color=color, ms=4, label=f"{label}: bias")
        ax.plot(b, [r[est]["std"] for r in rows], "--", color=color, label="  std")
    ref = study.get("reference") or {}
    if ref.get("stderr"):
        se = float(np.linalg.norm(ref["stderr"]))
        ax.axhline(se, color="0.5", ls=":", label=f"reference's own noise ({ref.get('rollouts', '?')} rollouts)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("rollouts per gradient estimate")
    ax.set_ylabel("|error| of dJ/du (per unit of range)")
    ax.legend(fontsize=7)


def _curves(ax, study: dict) -> None:
    tun = study.get("tuning") or {}
    for est, hist in (tun.get("curves") or {}).items():
        label, color = ESTIMATOR.get(est, (est, "0.3"))
        ax.plot([h["rollouts"] for h in hist], [h["objective"] for h in hist], "-", color=color, lw=1.8, label=label)
    grid = tun.get("grid") or {}
    if grid:
        ax.axhline(grid["best"]["hard_objective"], color=C.PAPER, ls="--", lw=1.5, label="grid best (training)")
        ax.axvline(grid["rollouts"], color=C.PAPER, ls=":", lw=1.5, label=f"grid: {grid['rollouts']} rollouts")
    ax.set_xlabel("rollouts used")
    ax.set_ylabel("objective estimate (lower is better)")
    ax.legend(fontsize=7)


def _held(ax, study: dict) -> None:
    held = (study.get("tuning") or {}).get("held_out") or {}
    names = list(held)
    gb = held.get("grid_best")
    if gb:
        ax.axhspan(gb["ci95_lo"], gb["ci95_hi"], color=C.PAPER, alpha=0.12, lw=0)
    for j, name in enumerate(names):
        h = held[name]
        label, color = ESTIMATOR.get(name, (name, "0.3"))
        v = h["success_rate"]
        ax.bar(j, v, 0.6, color=color, yerr=[[v - h["ci95_lo"]], [h["ci95_hi"] - v]], capsize=4)
        ax.annotate(f"{v:.2f}", (j, h["ci95_hi"]), ha="center", va="bottom", fontsize=8)
    ax.set_xticks(range(len(names)), [ESTIMATOR.get(n, (n,))[0].split(" (")[0] for n in names], fontsize=8)
    ax.set_ylim(0.5, 1.08)
    ax.set_ylabel("held-out success (hard loop)")
    ax.grid(axis="x", visible=False)
    if not names:
        ax.text(0.5, 0.5, "no tuning run", ha="center", transform=ax.transAxes)


def plot(studies: dict):
    C.style()
    fig, axes = plt.subplots(len(studies), 3, figsize=(15, 4.6 * len(studies)), squeeze=False)
    for row, (name, study) in zip(axes, studies.items()):
        title = STUDIES.get(name, (name,))[0]
        _budgets(row[0], study)
        row[0].set_title(f"{title}: estimator error at the defaults")
        _curves(row[1], study)
        row[1].set_title(f"{title}: tuning curves")
        _held(row[2], study)
        n = next(iter((study.get("tuning") or {}).get("held_out", {}).values()), {}).get("rollouts", "?")
        row[2].set_title(f"{title}: held out (n = {n}), 95% CI")
    fig.suptitle(
        "Gradient estimators for tuning: pathwise (relaxed), smoothed (hard loop) and their blend", fontsize=12
    )
    return fig


def main(argv=None) -> Path:
    args = C.parser(__doc__.splitlines()[0]).parse_args(argv)
    return C.save(plot(inputs(args.runs)), args.out, NAME)


if __name__ == "__main__":
    main(sys.argv[1:])
