"""Every figure in turn, each making its hvs inputs when missing; prints the PNGs' paths.

    python paper_figs/make_all.py [--runs DIR] [--out DIR] [--only NAME ...]

A figure whose input cannot be made (say, a command that does not exist yet) is reported
and skipped; the exit status is 1 if any failed. From empty runs/, the inputs take about
8 minutes on 2 cores with a warm compile cache (table1 ~3 min, the sweep ~3 min, the tune
~1.5 min, tracking, one traced rollout) and about 22 more for the estimators figure's two
studies (benchmarks/estimators.py) and ~30 for the three moving-target sweeps; longer cold.
"""

from __future__ import annotations

import importlib
import sys
import time

import _common as C

import hvs_jax  # noqa: F401  (must precede any jax import)

FIGURES = ("workcell", "tracking", "table1", "timeline", "heatmap", "tuning", "estimators", "moving")


def main(argv=None) -> list:
    p = C.parser(__doc__.splitlines()[0])
    p.add_argument("--only", nargs="+", choices=FIGURES, default=list(FIGURES), help="make only these figures")
    args = p.parse_args(argv)
    made, failed = [], []
    for name in args.only:
        t0 = time.perf_counter()
        print(f"== {name}", file=sys.stderr, flush=True)
        try:
            made.append(importlib.import_module(name).main(["--runs", str(args.runs), "--out", str(args.out)]))
        except (Exception, SystemExit) as e:  # noqa: BLE001  (one figure's failure must not stop the rest)
            failed.append(name)
            print(f"{name}: failed: {e}", file=sys.stderr, flush=True)
        print(f"   {name}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    print("\n".join(str(x) for x in made))
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
        raise SystemExit(1)
    return made


if __name__ == "__main__":
    main(sys.argv[1:])
