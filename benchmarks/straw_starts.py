"""Sensitivity of the straw docking (Sec. 3.4) to its assumed start poses.

    python -m benchmarks.straw_starts [--scales 0.5,1,1.5,2] [--seed 0] [--set SECTION.KEY=VALUE ...]

Paper Sec. 3.4: "Similar to the previous experiment the success was evaluated on a set of 24
combinations of start and target poses." The paper gives neither the faces' placements nor
the straw's starts; the model assumes 4 faces (`experiments/straw.py:FACES_M`) and 6 starts
20-35 cm from the mouth (`STARTS_M`). This script reruns the straw rows of Table 1 with every
start offset scaled (the same directions, nearer or farther from the mouth), both modes, and
prints one JSON line per (scale, mode): success, time to goal, iterations, and the start
distances. A scale whose starts the arm cannot reach prints that instead. A sensitivity to an
assumption, not a fit: no scale is chosen from it (docs/fidelity.md F-3.4-protocol).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

import hvs_jax  # noqa: F401  (the XLA:CPU setting, before jax)
from hvs_jax import config as C
from hvs_jax.experiments import servo, straw, table1


def rows_at(cfg, scale: float, seed: int) -> list[dict]:
    """Table 1's straw rows with STARTS_M scaled by `scale` (restored afterwards)."""
    base = straw.STARTS_M
    straw.STARTS_M = (base * np.float32(scale)).astype(np.float32)
    servo.build.cache_clear()  # its cache keys on the arguments, not on STARTS_M
    try:
        return table1.run(cfg, seed=seed, experiments=("straw",))
    finally:
        straw.STARTS_M = base
        servo.build.cache_clear()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scales", default="0.5,1,1.5,2")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args(argv)
    cfg = C.with_sets(C.Config(), args.set)
    for scale in (float(x) for x in args.scales.split(",")):
        dist = np.linalg.norm(straw.STARTS_M * scale, axis=1)
        head = {"scale": scale, "start_mm": [round(float(d) * 1e3) for d in (dist.min(), dist.max())]}
        try:
            rows = rows_at(cfg, scale, args.seed)
        except RuntimeError as e:  # a start the IK cannot reach (experiments.common)
            print(json.dumps({**head, "unreachable": str(e)}), flush=True)
            continue
        for r in rows:
            keep = ("mode", "rollouts", "success_rate", "success_ci95_lo", "success_ci95_hi", "time_to_goal_s")
            print(json.dumps({**head, **{k: r[k] for k in keep}, "iterations": r["iterations"]}), flush=True)


if __name__ == "__main__":
    main()
