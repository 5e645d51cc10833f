"""Time `sweep.summarise` on a large synthetic sweep: its export runs after every sweep and resume.

    python -m benchmarks.sweep_summary [--settings 4096] [--cases 22]

A ball sweep of SETTINGS settings x CASES rows each (4,096 x 22 = 90,112 rows, the size issue 37
measured at 88.6 s per export with a per-setting filter over all rows), success drawn at random
with a fixed seed. Prints one JSON line: the rows, the seconds `summarise` took, and its best
setting. `tests/test_sweep.py` checks the summary against a per-setting reference.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import hvs_jax  # noqa: F401  (the XLA:CPU setting, before jax)
from hvs_jax import config as C
from hvs_jax import sweep


def synthetic(settings: int, cases: int, seed: int = 0) -> tuple[sweep.SweepSpec, list[dict]]:
    """A ball SweepSpec with `settings` settings of goal.alpha and its rows (as read from the store)."""
    rng = np.random.default_rng(seed)
    alphas = np.linspace(0.5, 1.0, settings)
    spec = sweep.SweepSpec(
        experiments=("ball",),
        modes=("hybrid",),
        seeds=(0,),
        settings=tuple({"goal.alpha": float(a)} for a in alphas),
        chunk=256,
        base=C.Config(),
    )
    rows = []
    for si in range(settings):
        p = 0.7 + 0.3 * rng.random()
        for c in range(cases):
            ok = bool(rng.random() < p)
            rows.append(
                {
                    "experiment": "ball",
                    "setting": si,
                    "mode": "hybrid",
                    "seed": 0,
                    "case": c,
                    "success": int(ok),
                    "failed": 0,
                    "time_to_goal_s": float(8.0 + rng.random()) if ok else None,
                    "accuracy_mm": float(30.0 + 10.0 * rng.random()) if ok else None,
                }
            )
    return spec, rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--settings", type=int, default=4096)
    ap.add_argument("--cases", type=int, default=22)
    args = ap.parse_args(argv)
    spec, rows = synthetic(args.settings, args.cases)
    t0 = time.perf_counter()
    out = sweep.summarise(spec, rows)
    dt = time.perf_counter() - t0
    best = out["experiments"]["ball"]["best"]
    print(
        json.dumps({"settings": args.settings, "rows": len(rows), "summarise_s": round(dt, 3), "best": best["setting"]})
    )


if __name__ == "__main__":
    main()
