"""The alpha x hysteresis sweep: success rate of ball touching over the grid (Sec. 2.1, 2.3).

    python paper_figs/heatmap.py [--runs DIR] [--out DIR] [--sweep FILE] [--experiment NAME]

Reads RUNS/sweep_<stem>/summary.json (`hvs sweep FILE --out RUNS/sweep_<stem>`, run here
when missing; FILE defaults to sweeps/alpha_hysteresis.toml) and writes OUT/heatmap.png:
the metric over the two swept parameters with the paper's setting and the best marked, and
the metric against the second parameter at the paper's and the best first parameter, with
95% intervals.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import _common as C
import numpy as np
from _common import plt

import hvs_jax  # noqa: F401  (must precede any jax import)

NAME = "heatmap"
DEFAULT_SWEEP = C.SWEEPS / "alpha_hysteresis.toml"
METRIC_LABEL = {"success_rate": "success rate", "accuracy_mm": "accuracy, median (mm)"}


def inputs(runs: Path, sweep: Path = DEFAULT_SWEEP) -> Path:
    d = runs / f"sweep_{Path(sweep).stem}"
    return C.ensure(d / "summary.json", ["sweep", sweep, "--out", d])


def modes(results: Path) -> tuple:
    """The modes in a sweep's results.csv (its summary does not name them)."""
    if not results.exists():
        return ()
    with open(results, newline="") as f:
        return tuple(dict.fromkeys(row["mode"] for row in csv.DictReader(f)))


def grid(summary: dict, experiment: str | None = None):
    """(experiment, metric, keys, row values, column values, value, lo, hi, rollouts) of a 2-key grid."""
    exps = summary["experiments"]
    name = experiment or next(iter(exps))
    if name not in exps:
        raise SystemExit(f"--experiment {name!r} is not in the sweep (has: {', '.join(exps)})")
    e = exps[name]
    metric, per = e["metric"], e["settings"]
    keys = list(per[0]["params"]) if per else []
    if len(keys) != 2:
        raise SystemExit(f"a heatmap needs a sweep over 2 parameters; this one has {keys}")
    rows = sorted({p["params"][keys[0]] for p in per})
    cols = sorted({p["params"][keys[1]] for p in per})
    val, lo, hi, n = (np.full((len(rows), len(cols)), np.nan) for _ in range(4))
    for p in per:
        i, j = rows.index(p["params"][keys[0]]), cols.index(p["params"][keys[1]])
        v = p[metric]
        val[i, j] = np.nan if v is None else v
        lo[i, j], hi[i, j] = (np.nan if x is None else x for x in p["ci95"])
        n[i, j] = p["rollouts"]
    return name, metric, keys, np.array(rows, float), np.array(cols, float), val, lo, hi, n


def plot(summary: dict, experiment: str | None = None, modes=("hybrid",)):
    name, metric, keys, rows, cols, val, lo, hi, n = grid(summary, experiment)
    (yshort, ylab, yf, _), (_, xlab, xf, xunit) = (C.param_info(k) for k in keys)
    higher_better = metric == "success_rate"
    C.style()
    fig, (ax, ax_l) = plt.subplots(1, 2, figsize=(13, 5.4), gridspec_kw=dict(width_ratios=[1.25, 1]))
    cmap = "viridis" if higher_better else "viridis_r"
    # Success: the colour scale from a round floor below the worst setting to 1, for contrast.
    vmin, vmax = (
        (max(0.0, np.floor(np.nanmin(val) * 10) / 10 - 0.1), 1.0) if higher_better else (np.nanmin(val), np.nanmax(val))
    )
    im = ax.imshow(val, origin="lower", cmap=cmap, vmin=vmin, vmax=vmax, aspect="auto")
    fig.colorbar(im, ax=ax, label=METRIC_LABEL.get(metric, metric))
    for i in range(len(rows)):
        for j in range(len(cols)):
            if np.isfinite(val[i, j]):
                dark = (val[i, j] - vmin) / max(vmax - vmin, 1e-9) < 0.55
                if not higher_better:
                    dark = not dark
                ax.text(j, i, f"{val[i, j]:.2f}", ha="center", va="center", fontsize=8, color="w" if dark else "k")
    ax.set_xticks(range(len(cols)), [f"{c * xf:g}" for c in cols])
    ax.set_yticks(range(len(rows)), [f"{r * yf:g}" for r in rows])
    ax.set_xlabel(xlab)
    ax.set_ylabel(ylab)
    ax.grid(False)
    best = np.nanargmax(val) if higher_better else np.nanargmin(val)
    bi, bj = np.unravel_index(best, val.shape)
    ax.add_patch(plt.Rectangle((bj - 0.5, bi - 0.5), 1, 1, fill=False, ec=C.PAPER, lw=2.5, ls="--"))
    handles = [
        plt.Line2D(
            [],
            [],
            color=C.PAPER,
            lw=2.5,
            ls="--",
            label=f"best: {val[bi, bj]:.2f} [{lo[bi, bj]:.2f}, {hi[bi, bj]:.2f}]",
        )
    ]
    d0, d1 = C.default_value(keys[0]), C.default_value(keys[1])
    pi = next((i for i, r in enumerate(rows) if np.isclose(r, d0)), None)  # the paper's row / column
    pj = next((j for j, c in enumerate(cols) if np.isclose(c, d1)), None)
    if pi is not None and pj is not None:
        ax.add_patch(plt.Rectangle((pj - 0.5, pi - 0.5), 1, 1, fill=False, ec="w", lw=2.5))
        handles.insert(
            0,
            plt.Line2D(
                [],
                [],
                color="w",
                lw=2.5,
                label=f"paper ({d0 * yf:g}, {d1 * xf:g}): {val[pi, pj]:.2f} [{lo[pi, pj]:.2f}, {hi[pi, pj]:.2f}]",
            ),
        )
    leg = ax.legend(
        handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, fontsize=8, facecolor="0.8"
    )
    leg.get_frame().set_edgecolor("0.5")
    ax.set_title(f"{name}: {METRIC_LABEL.get(metric, metric)} per setting ({int(np.nanmedian(n))} rollouts each)")

    lines = [(bi, f"{yshort} = {rows[bi] * yf:g} (best)", C.PAPER)]
    if pi is not None and pi != bi:
        lines.insert(0, (pi, f"{yshort} = {rows[pi] * yf:g} (paper)", C.OURS))
    x = cols * xf
    for i, label, color in lines:
        ax_l.plot(x, val[i], "o-", color=color, lw=2, label=label)
        ax_l.fill_between(x, lo[i], hi[i], color=color, alpha=0.18, label="its 95% interval")
    if pj is not None:
        ax_l.axvline(cols[pj] * xf, color="k", ls=":", lw=1, label=f"paper's {d1 * xf:g} {xunit}".rstrip())
    ax_l.set_xlabel(xlab)
    ax_l.set_ylabel(METRIC_LABEL.get(metric, metric))
    if higher_better:
        ax_l.set_ylim(max(0.0, min(vmin, np.nanmin([lo[i] for i, _, _ in lines]) - 0.05)), 1.02)
    ax_l.set_title(f"{METRIC_LABEL.get(metric, metric)} along {keys[1]}")
    ax_l.legend(fontsize=8, loc="lower left")
    fig.suptitle(
        f"Sweep {keys[0]} x {keys[1]}: {name}, "
        f"{' + '.join(C.MODE_LABEL.get(m, m) for m in modes) or 'unknown'} mode; "
        f"{int(np.nansum(n))} rollouts",
        fontsize=12,
    )
    return fig


def main(argv=None) -> Path:
    p = C.parser(__doc__.splitlines()[0])
    p.add_argument("--sweep", type=Path, default=DEFAULT_SWEEP, help="the sweep file (default: %(default)s)")
    p.add_argument("--experiment", default=None, help="which experiment of the sweep (default: its first)")
    args = p.parse_args(argv)
    summary_path = inputs(args.runs, args.sweep)
    return C.save(
        plot(C.read_json(summary_path), args.experiment, modes(summary_path.parent / "results.csv")), args.out, NAME
    )


if __name__ == "__main__":
    main(sys.argv[1:])
